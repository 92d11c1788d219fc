"""Focal self-calibration from fundamental matrices, on generated two-view geometries."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from handvla.perception.focal_selfcal import essential_cost, focal_from_fundamentals

W, H = 480, 360
PP = (W / 2 - 0.5, H / 2 - 0.5)


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _fundamentals(focal: float, n: int, seed: int, translate: bool = True, rotate: bool = True) -> np.ndarray:
    """Fundamental matrices ``(n, 3, 3)`` of random relative poses for a camera of ``focal`` px."""
    rng = np.random.default_rng(seed)
    K = np.array([[focal, 0, PP[0]], [0, focal, PP[1]], [0, 0, 1.0]])
    Ki = np.linalg.inv(K)
    out = []
    for _ in range(n):
        R = cv2.Rodrigues(rng.normal(0, 0.15, 3) if rotate else np.zeros(3))[0]
        t = rng.normal(0, 1.0, 3) if translate else np.array([0.0, 0.0, 1.0])
        out.append(Ki.T @ _skew(t / np.linalg.norm(t)) @ R @ Ki)
    return np.array(out)


@pytest.mark.parametrize("focal", [150.0, 400.0, 900.0])
def test_exact_fundamentals_give_the_focal(focal):
    F = _fundamentals(focal, 30, seed=1)
    assert essential_cost(F, focal, PP).max() < 1e-9  # the true K makes E a true essential matrix
    est = focal_from_fundamentals(F, PP, W)
    assert est is not None and est.pairs == 30
    assert est.focal == pytest.approx(focal, rel=1e-4)


def test_estimated_fundamentals_give_the_focal_and_move_little_with_the_points():
    """F from noisy correspondences (0.5 px) by OpenCV, then the same with the points moved by 1e-3 px:
    the focal follows the data smoothly."""
    rng = np.random.default_rng(4)
    focal = 300.0
    K = np.array([[focal, 0, PP[0]], [0, focal, PP[1]], [0, 0, 1.0]])
    X = rng.uniform([-3, -2, 4], [3, 2, 9], (300, 3))

    def project(R, t):
        cam = X @ R.T + t
        return (cam[:, :2] / cam[:, 2:]) * focal + K[:2, 2]

    views = [(cv2.Rodrigues(rng.normal(0, 0.1, 3))[0], rng.normal(0, 0.4, 3)) for _ in range(12)]
    xy = [project(R, t) + rng.normal(0, 0.5, (len(X), 2)) for R, t in views]

    def estimate(shift: float) -> float:
        jitter = np.random.default_rng(9)
        pts = [p + jitter.normal(0, shift, p.shape) for p in xy]
        F = [
            cv2.findFundamentalMat(pts[a], pts[b], cv2.FM_8POINT)[0]
            for a in range(12)
            for b in range(a + 1, 12)
        ]
        est = focal_from_fundamentals(np.array(F), PP, W)
        assert est is not None
        return est.focal

    f0 = estimate(0.0)
    assert f0 == pytest.approx(focal, rel=0.03)
    assert estimate(1e-3) == pytest.approx(f0, rel=1e-3)


def test_uninformative_pairs_give_no_focal():
    # pure translations: every focal makes an essential matrix (cost 0 everywhere)
    assert focal_from_fundamentals(_fundamentals(300.0, 30, seed=2, rotate=False), PP, W) is None
    assert focal_from_fundamentals(_fundamentals(300.0, 5, seed=2), PP, W) is None  # too few pairs
    # a focal far outside the searched range: the minimum sits at the range's end
    assert focal_from_fundamentals(_fundamentals(40.0, 30, seed=3), PP, W) is None
    assert focal_from_fundamentals(np.full((20, 3, 3), np.nan), PP, W) is None
