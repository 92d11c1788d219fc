import numpy as np
import pytest

from handvla import geometry as g


def test_fov_focal_round_trip():
    fov = np.deg2rad([30.0, 60.0, 95.42, 150.0])
    np.testing.assert_allclose(g.fov_from_focal(g.focal_from_fov(fov, 480), 480), fov)


def test_fov_from_official_example_intrinsics():
    # the official example: f = 654.966 px at 1440x1080 -> (95.42°, 79.01°) (spec §3.4)
    K = g.intrinsics_matrix(654.966, 654.966, 720.0, 540.0)
    np.testing.assert_allclose(np.rad2deg(g.fov_from_intrinsics(K)), [95.42, 79.01], atol=0.01)
    np.testing.assert_allclose(g.fov_from_intrinsics(K, (1080, 1440)), g.fov_from_intrinsics(K))


def test_intrinsics_from_fov():
    K = g.intrinsics_from_fov(np.deg2rad(90.0), (368, 480))
    np.testing.assert_allclose(K, [[240.0, 0, 240], [0, 240, 184], [0, 0, 1]])


def test_resize_keeps_fov_and_matches_official_rule():
    K = g.intrinsics_matrix(654.966, 654.966, 720.0, 540.0)
    K_small = g.resize_intrinsics(K, (368, 480))
    np.testing.assert_allclose(K_small[0], [654.966 / 3, 0, 240])
    np.testing.assert_allclose(K_small[1, 1], 654.966 * 368 / 1080)
    np.testing.assert_allclose(K_small[1, 2], 184.0)
    np.testing.assert_allclose(g.fov_from_intrinsics(K_small), g.fov_from_intrinsics(K), atol=1e-12)


def test_projection_consistent_under_resize_and_crop():
    rng = np.random.default_rng(0)
    K = g.intrinsics_matrix(500.0, 480.0, 320.0, 240.0)
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (20, 2)), rng.uniform(0.5, 3.0, (20, 1))], axis=1)
    uv = g.project(pts, K)
    np.testing.assert_allclose(g.project(pts, g.scale_intrinsics(K, 0.5, 0.25)), uv * [0.5, 0.25])
    np.testing.assert_allclose(g.project(pts, g.crop_intrinsics(K, 10.0, 20.0)), uv - [10.0, 20.0])
    np.testing.assert_allclose(g.unproject(uv, pts[:, 2], K), pts, atol=1e-12)


def test_center_crop_intrinsics_egoexo_rule():
    K = g.intrinsics_matrix(412.5, 412.5, 704.0, 704.0)
    crop = 256 / 448 * 1408
    K2 = g.center_crop_intrinsics(K, 1408, crop, 256)
    np.testing.assert_allclose(K2[0, 2], 128.0)
    np.testing.assert_allclose(K2[0, 0], 412.5 * 256 / crop)


def test_project_min_depth_clips():
    K = np.eye(3)
    np.testing.assert_allclose(g.project(np.array([1.0, 1.0, 0.01]), K, min_depth=0.05), [20.0, 20.0])


@pytest.fixture
def fisheye() -> g.UnifiedCamera:
    return g.UnifiedCamera(
        K=np.array([[300.0, 0.5, 320.0], [0.0, 305.0, 240.0], [0, 0, 1]]),
        D=np.array([-0.05, 0.01, 0.001, -0.0005]),
        xi=0.9,
    )


def test_unified_model_round_trip(fisheye):
    rng = np.random.default_rng(1)
    rays = rng.standard_normal((200, 3))
    rays[:, 2] = np.abs(rays[:, 2]) + 0.3
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    np.testing.assert_allclose(fisheye.unproject(fisheye.project(rays)), rays, atol=1e-9)


def test_unified_model_without_xi_and_distortion_is_pinhole():
    K = g.intrinsics_matrix(300.0, 300.0, 320.0, 240.0)
    cam = g.UnifiedCamera(K=K, D=np.zeros(4), xi=0.0)
    pts = np.array([[0.1, -0.2, 1.0], [0.4, 0.3, 2.0]])
    np.testing.assert_allclose(cam.project(pts), g.project(pts, K))


def test_undistort_map_points_to_the_source_pixel(fisheye):
    K_new = g.intrinsics_matrix(200.0, 200.0, 160.0, 120.0)
    map_x, map_y = g.undistort_map(fisheye, K_new, (240, 320))
    assert map_x.shape == (240, 320) and map_x.dtype == np.float32
    # a 3D point seen at target pixel (u, v) is at map[v, u] in the fisheye image
    pt = np.array([0.3, -0.1, 1.0])
    u, v = np.round(g.project(pt, K_new)).astype(int)
    ray = g.unproject(np.array([u, v], float), np.array(1.0), K_new)
    np.testing.assert_allclose([map_x[v, u], map_y[v, u]], fisheye.project(ray), atol=1e-3)
