import numpy as np

from handvla import geometry as g


def _transforms(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return g.make_se3(g.random_rotations(n, rng), rng.standard_normal((n, 3)))


def test_invert_and_compose():
    T = _transforms(10, 0)
    np.testing.assert_allclose(
        g.compose_se3(T, g.invert_se3(T)), np.broadcast_to(np.eye(4), T.shape), atol=1e-12
    )
    np.testing.assert_allclose(g.invert_se3(T), np.linalg.inv(T), atol=1e-12)


def test_world_camera_round_trip_and_centres():
    T = _transforms(5, 1)
    pts = np.random.default_rng(2).standard_normal((5, 7, 3))
    cam = g.world_to_camera(pts, T)
    np.testing.assert_allclose(cam, np.einsum("bij,bnj->bni", T[:, :3, :3], pts) + T[:, None, :3, 3])
    np.testing.assert_allclose(g.camera_to_world(cam, T), pts, atol=1e-12)
    # the camera centre maps to the camera origin
    centres = g.camera_centers(T)
    np.testing.assert_allclose(g.world_to_camera(centres[:, None], T)[:, 0], 0.0, atol=1e-12)


def test_rotate_to_camera():
    T = _transforms(3, 3)
    R = g.random_rotations(3, np.random.default_rng(4))
    np.testing.assert_allclose(g.rotate_to_camera(R, T), T[:, :3, :3] @ R)
