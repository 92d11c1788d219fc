import numpy as np
import pytest
import torch

from handvla.geometry import axis_angle_to_matrix, intrinsics_from_fov, project
from handvla.hands import ManoLayer, make_synthetic_mano
from handvla.viz.mesh import Mesh, draw_meshes, rasterize

SIZE = (240, 320)
K = intrinsics_from_fov(np.radians(60.0), SIZE)
RED, BLUE = (230, 40, 40), (40, 40, 230)


@pytest.fixture(scope="module")
def model():
    return make_synthetic_mano(np.random.default_rng(0))


def _hand(model, side, wrist, turn=(np.pi / 2, 0.0, 0.0)):
    """A flat hand, palm toward the camera (x-rotation of 90 deg), wrist at ``wrist`` (camera frame)."""
    layer = ManoLayer(model, side=side, dtype=torch.float64)
    rot = torch.as_tensor(axis_angle_to_matrix(np.asarray(turn))[None])
    out = layer(None, rot, None, torch.as_tensor(np.asarray(wrist, dtype=np.float64)[None]))
    return out.vertices[0].numpy(), layer.faces.numpy()


def _box(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])


@pytest.mark.parametrize("side", ["right", "left"])
def test_silhouette_matches_the_projected_vertices(model, side):
    vertices, faces = _hand(model, side, [0.0, 0.05, 0.5])
    rgb, coverage = rasterize([Mesh(vertices, faces, RED)], K, SIZE)
    assert coverage.sum() > 500
    uv = project(vertices, K)
    expected = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    np.testing.assert_allclose(_box(coverage), expected, atol=2.0)
    shades = rgb[coverage]
    assert np.all(shades[:, 0] > shades[:, 2]) and not rgb[~coverage].any()
    assert len(np.unique(shades[:, 0])) > 5  # Lambert shading, not a flat fill
    assert shades[:, 0].max() <= RED[0]


def test_hand_behind_the_camera_draws_nothing(model):
    vertices, faces = _hand(model, "right", [0.0, 0.05, -0.5])
    _, coverage = rasterize([Mesh(vertices, faces, RED)], K, SIZE)
    assert not coverage.any()
    straddling, _ = _hand(model, "right", [0.0, 0.0, 0.05], turn=(0.0, 0.0, 0.0))
    _, coverage = rasterize([Mesh(straddling, faces, RED)], K, SIZE)  # no crash at the near plane
    assert coverage.sum() < coverage.size


def test_nearer_faces_cover_farther_ones(model):
    near, faces_r = _hand(model, "right", [0.0, 0.05, 0.4])
    far, faces_l = _hand(model, "left", [-0.12, 0.05, 0.6])  # fingers toward +x, across the right hand
    near_mask = rasterize([Mesh(near, faces_r, RED)], K, SIZE)[1]
    far_mask = rasterize([Mesh(far, faces_l, BLUE)], K, SIZE)[1]
    both = near_mask & far_mask
    assert both.sum() > 200
    for meshes in ([Mesh(near, faces_r, RED), Mesh(far, faces_l, BLUE)],
                   [Mesh(far, faces_l, BLUE), Mesh(near, faces_r, RED)]):  # fmt: skip
        rgb, coverage = rasterize(meshes, K, SIZE)
        assert np.array_equal(coverage, near_mask | far_mask)
        overlap = rgb[both].astype(int)
        assert np.mean(overlap[:, 0] > overlap[:, 2]) > 0.98  # the near (red) hand is in front


def test_draw_meshes_blends_only_the_silhouette(model):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (*SIZE, 3), dtype=np.uint8)
    vertices, faces = _hand(model, "right", [0.0, 0.05, 0.5])
    mesh = Mesh(vertices, faces, RED)
    out = draw_meshes(image, [mesh], K, alpha=0.5)
    rgb, coverage = rasterize([mesh], K, SIZE)
    assert np.array_equal(out[~coverage], image[~coverage])
    expected = 0.5 * image[coverage].astype(float) + 0.5 * rgb[coverage]
    np.testing.assert_allclose(out[coverage], expected, atol=1.0)
    assert np.array_equal(draw_meshes(image, [], K), image)
