"""The virtual camera's search (FoV scale and roll bisections) on plain floats: its two checks agree
with straightforward numpy versions, and seeded draws equal those of the numpy implementation."""

import numpy as np
import pytest

from handvla.data.virtual_camera import (
    _axis_angle_matrix,
    _box_overlap,
    _target_normalized_K,
    _view_inside,
    normalized_intrinsics,
    sample_virtual_camera,
)
from handvla.geometry import axis_angle_to_matrix, intrinsics_matrix, project

K_SRC = intrinsics_matrix(218.3, 223.2, 240.0, 184.0)  # the example clip at 480x368
SIZE = (368, 480)
VIEW_POINTS = np.array(
    [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.0], [0.5, 1.0], [0.0, 0.5], [1.0, 0.5]]
)


def _homogeneous(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, np.ones((len(points), 1))], axis=1)


def _reference_view_inside(K_t: np.ndarray, R: np.ndarray, K_s: np.ndarray) -> bool:
    """Every corner / edge midpoint of the target image sees the source image ``[0, 1]²``."""
    rays = _homogeneous(VIEW_POINTS) @ np.linalg.inv(K_t).T
    src = project(rays @ R, K_s)  # R.T @ ray: virtual -> source camera
    return bool(np.all((src >= -1e-9) & (src <= 1.0 + 1e-9)))


def _reference_overlap(box: np.ndarray, K_s: np.ndarray, R: np.ndarray, K_t: np.ndarray) -> float:
    """Fraction of the target-image box of the source box's projected corners inside ``[0, 1]²``."""
    corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[0], box[3]], [box[2], box[3]]])
    uv = project((_homogeneous(corners) @ np.linalg.inv(K_s).T) @ R.T, K_t, min_depth=1e-6)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    inside = np.prod(np.maximum(np.minimum(hi, 1.0) - np.maximum(lo, 0.0), 0.0))
    return float(inside / np.prod(np.maximum(hi - lo, 1e-12)))


def test_the_float_checks_agree_with_numpy_on_random_views():
    rng = np.random.default_rng(0)
    K_s = normalized_intrinsics(K_SRC, SIZE)
    outcomes = set()
    for _ in range(400):
        R_trans = axis_angle_to_matrix(np.append(rng.normal(0.0, 0.3, 2), 0.0))
        K_t = _target_normalized_K(np.radians(rng.uniform(20.0, 110.0)), rng.uniform(1.0, 2.0))
        roll = rng.uniform(-0.6, 0.6)
        R = axis_angle_to_matrix(np.array([0.0, 0.0, roll])) @ R_trans
        c, s = np.cos(roll), np.sin(roll)
        view_rays = (_homogeneous(VIEW_POINTS) @ np.linalg.inv(K_t).T).tolist()
        inside = _view_inside(view_rays, c, s, R_trans.tolist(), K_s[:2].tolist())
        assert inside == _reference_view_inside(K_t, R, K_s)
        outcomes.add(inside)

        u, v = np.sort(rng.uniform(-0.2, 1.2, (2, 2)), axis=1)  # boxes partly outside the image too
        box = np.clip([u[0], v[0], u[1], v[1]], 0.0, 1.0)
        corners = box[[0, 1, 2, 1, 0, 3, 2, 3]].reshape(4, 2)
        box_rays = _homogeneous(corners) @ np.linalg.inv(K_s).T @ R_trans.T
        box_rays[:, 2] = np.maximum(box_rays[:, 2], 1e-6)
        overlap = _box_overlap(box_rays.tolist(), c, s, K_t[:2].tolist())
        assert overlap == pytest.approx(_reference_overlap(box, K_s, R, K_t), abs=1e-12)
    assert outcomes == {True, False}


def test_the_float_rotation_equals_axis_angle_to_matrix():
    rng = np.random.default_rng(1)
    small = rng.normal(0.0, 1e-4, (50, 3))  # below 1e-3 rad the quaternion takes its series
    vectors = np.concatenate([rng.normal(0.0, 0.5, (200, 3)), small, np.zeros((1, 3))])
    vectors[::3, :2] = 0.0  # pure rolls, as the search draws them
    for v in vectors:
        expected = axis_angle_to_matrix(v)
        np.testing.assert_allclose(_axis_angle_matrix(*v.tolist()), expected, rtol=0, atol=1e-15)


def _trajectory(seed: int, spread: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.5])
    return start + np.cumsum(rng.normal(0, spread, (20, 3)), axis=0) * [1, 1, 0.2]


# Produced by `sample_virtual_camera` as it was before the search ran on plain floats (numpy checks
# on `axis_angle_to_matrix` rolls; the commit that added this test), for the trajectory `_trajectory(
# seed, spread)` and `np.random.default_rng(seed + 50)`: flipped, size, K (fx, fy, cx, cy), R_final
# (row-major), and the generator's next uniform (the search draws exactly as many numbers). Seeds 1-3
# draw a roll; seed 4's box is wider than the view (no roll passes, none is drawn).
PINNED = [
    (
        1,
        0.01,
        True,
        (224, 430),
        [368.76679039443206, 369.1768291693543, 215.0, 112.0],
        [
            -0.9449720593192045,
            0.2973962411451951,
            -0.1363205151792314,
            0.2895000305182571,
            0.9542388608023085,
            0.0749528442731879,
            -0.15237302725860083,
            -0.031363550300013976,
            0.9878252822623179,
        ],
        0.8057265038110999,
    ),
    (
        2,
        0.01,
        False,
        (224, 343),
        [227.78049756342668, 227.94682907605807, 171.5, 112.0],
        [
            0.9999691834647005,
            0.004657789956846775,
            -0.006319581762937342,
            -0.003095346523601551,
            0.9736887404499454,
            0.22786104439087027,
            0.007214634491045318,
            -0.22783446120751186,
            0.973673152210455,
        ],
        0.39805969640135064,
    ),
    (
        3,
        0.003,
        False,
        (224, 225),
        [167.09641901614702, 167.6417563217057, 112.5, 112.0],
        [
            0.9921718874316107,
            0.104284252183921,
            0.06870036780713437,
            -0.09870120697718127,
            0.9918809538300053,
            -0.08018880950934709,
            -0.0765050163822138,
            0.07278027325944235,
            0.9944093796282485,
        ],
        0.8192539268062028,
    ),
    (
        4,
        0.3,
        True,
        (224, 261),
        [144.71276398179646, 144.90352052120488, 130.5, 112.0],
        [
            -0.9977711078239151,
            0.0,
            -0.06672942673091978,
            0.0,
            1.0,
            0.0,
            -0.06672942673091978,
            0.0,
            0.9977711078239151,
        ],
        0.45528947739260484,
    ),
]


@pytest.mark.parametrize(("seed", "spread", "flipped", "size", "K", "R", "next_uniform"), PINNED)
def test_seeded_draws_equal_the_numpy_search(seed, spread, flipped, size, K, R, next_uniform):
    rng = np.random.default_rng(seed + 50)
    cam = sample_virtual_camera(K_SRC, SIZE, _trajectory(seed, spread), rng)
    assert (cam.flipped, cam.size) == (flipped, size)
    # Rounding differs between machines by a few ulps; one bisection step decided otherwise moves the
    # scale or the roll by at least 2^-20 of its range, far beyond this tolerance.
    np.testing.assert_allclose(cam.K[[0, 1, 0, 1], [0, 1, 2, 2]], K, rtol=1e-12)
    np.testing.assert_allclose(cam.R_final.ravel(), R, rtol=0, atol=1e-12)
    assert rng.uniform() == next_uniform
