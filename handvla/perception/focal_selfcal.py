"""The focal length of a video's camera from the fundamental matrices of many frame pairs.

Why not COLMAP's bundle-adjusted focal: on a short clip the focal is weakly constrained (a turning
camera trades focal against rotation), so the bundle adjustment's focal depends on which initial pair
and which registration order the incremental mapper takes, and those flip on perturbations of the
feature positions far below a pixel — the size of the differences that other BLAS / SIMD kernels,
thread splits or MediaPipe builds cause. One such flip sent a whole reconstruction to another focal and
half of the frames. The criterion here is a smooth average over all verified pairs, so a tiny
perturbation of the tracks moves it by a tiny amount.

Criterion (Mendonça and Cipolla's self-calibration): with the principal point at the image centre and
square pixels, the true focal ``f`` makes every essential matrix ``E = Kᵀ F K`` have two equal
singular values. The cost of a pair is ``(σ₁ - σ₂) / (σ₁ + σ₂)`` in [0, 1] (bounded, so a wrong
fundamental matrix cannot dominate); the focal minimises the mean cost over the pairs. Pairs without
translation are uninformative (a pure translation gives cost 0 at every focal; a pure rotation has no
meaningful F and adds noise), so the estimate is accepted only when the mean cost is clearly lowest
inside the searched range: the minimum is not at the range's end, and the cost rises by at least
``MIN_RISE`` of its minimum at half and at twice the focal.

Search: a log-spaced grid of ``GRID_SIZE`` focals between ``FOCAL_RANGE`` x the image width (horizontal
FoV from 145° down to 19°), refined by a bounded scalar minimisation between the grid neighbours of the
best grid focal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

FOCAL_RANGE = (0.16, 3.0)  # x image width
GRID_SIZE = 160
MIN_PAIRS = 8
MIN_RISE = 0.1  # relative rise of the mean cost at half and twice the focal


@dataclass(frozen=True)
class FocalEstimate:
    """The self-calibrated focal (px) and the evidence for it."""

    focal: float
    cost: float  # mean pair cost at ``focal``
    rise: float  # the smaller relative rise of the cost at focal / 2 and 2 x focal
    pairs: int


def essential_cost(
    fundamentals: np.ndarray, focal: float, principal_point: tuple[float, float]
) -> np.ndarray:
    """Per pair ``(σ₁ - σ₂) / (σ₁ + σ₂)`` of ``Kᵀ F K`` for fundamental matrices ``(P, 3, 3)`` (pixel
    coordinates with the same convention as ``principal_point``); shape ``(P,)``."""
    K = np.array([[focal, 0.0, principal_point[0]], [0.0, focal, principal_point[1]], [0.0, 0.0, 1.0]])
    s = np.linalg.svd(K.T[None] @ fundamentals @ K[None], compute_uv=False)
    return (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], np.finfo(np.float64).tiny)


def focal_from_fundamentals(
    fundamentals: np.ndarray, principal_point: tuple[float, float], image_width: int
) -> FocalEstimate | None:
    """The focal (px) that best explains ``fundamentals`` ``(P, 3, 3)``, or None when the pairs do not
    determine it (fewer than ``MIN_PAIRS``, minimum at the range's end, or too flat a cost)."""
    F = np.asarray(fundamentals, dtype=np.float64).reshape(-1, 3, 3)
    F = F[np.isfinite(F).all(axis=(1, 2))]
    if len(F) < MIN_PAIRS:
        return None
    F = F / np.linalg.norm(F, axis=(1, 2), keepdims=True)

    def mean_cost(focal: float) -> float:
        return float(essential_cost(F, focal, principal_point).mean())

    lo, hi = FOCAL_RANGE[0] * image_width, FOCAL_RANGE[1] * image_width
    grid = np.geomspace(lo, hi, GRID_SIZE)
    costs = np.array([mean_cost(f) for f in grid])
    best = int(np.argmin(costs))
    if best in (0, GRID_SIZE - 1):
        return None
    res = minimize_scalar(
        lambda u: mean_cost(float(np.exp(u))),
        bounds=(np.log(grid[best - 1]), np.log(grid[best + 1])),
        method="bounded",
        options={"xatol": 1e-6},
    )
    focal = float(np.exp(res.x))
    cost = mean_cost(focal)
    rise = min(mean_cost(focal / 2), mean_cost(2 * focal)) / max(cost, 1e-12) - 1.0
    if rise < MIN_RISE:
        return None
    return FocalEstimate(focal=focal, cost=cost, rise=rise, pairs=len(F))
