"""World-space hand tracks: robust outlier removal, gap filling, smoothing, then MANO rotations.

Applied to each hand's world-space joints ``(T, 21, 3)`` (camera-space joints composed with the
camera-to-world poses) and its detection mask, in this order:

1. **Outliers (speed-based, robust):** a frame is dropped when its wrist lies farther than
   ``max(outlier_mads · MAD, min_outlier_m)`` from the running median of the wrist over
   ``median_window`` kept frames (MAD over the clip's deviations), or when reaching it from both
   kept neighbours needs more than ``max_speed`` m/s.
2. **Islands:** runs of fewer than ``min_run`` kept frames are dropped (isolated false detections).
3. **Gaps** of at most ``max_gap`` frames between kept runs are filled by linear interpolation of the
   joints and become kept; longer gaps stay unkept.
4. **Smoothing:** Gaussian of ``sigma`` frames along time within each kept run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter

from handvla.perception.hand3d import _runs, smooth_in_runs


@dataclass(frozen=True)
class CleaningOptions:
    """Parameters of `clean_world_track` (see the module docstring)."""

    outlier_mads: float = 5.0
    min_outlier_m: float = 0.08
    median_window: int = 5
    max_speed: float = 4.0  # m/s
    min_run: int = 3
    max_gap: int = 8
    sigma: float = 1.0


def clean_world_track(
    joints: np.ndarray, kept: np.ndarray, fps: float, options: CleaningOptions | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(joints, kept)`` after the four steps of the module docstring (joints zero where not kept)."""
    opt = options or CleaningOptions()
    joints = np.array(joints, dtype=np.float64, copy=True)
    kept = np.asarray(kept, dtype=bool).copy()
    idx = np.flatnonzero(kept)
    if idx.size >= 3:
        wrist = joints[idx, 0]
        med = median_filter(wrist, size=(min(opt.median_window, idx.size), 1), mode="nearest")
        dev = np.linalg.norm(wrist - med, axis=1)
        mad = np.median(np.abs(dev - np.median(dev))) * 1.4826
        bad = dev > max(opt.outlier_mads * mad, opt.min_outlier_m)
        dt = np.diff(idx) / max(fps, 1e-6)
        step = np.linalg.norm(np.diff(wrist, axis=0), axis=1) / dt
        fast = np.zeros(idx.size, dtype=bool)
        fast[1:-1] = (step[:-1] > opt.max_speed) & (step[1:] > opt.max_speed)
        kept[idx[bad | fast]] = False
    for s, e in _runs(kept):
        if e - s < opt.min_run:
            kept[s:e] = False
    filled = kept.copy()
    for s, e in _runs(~kept):
        if s > 0 and e < len(kept) and e - s <= opt.max_gap:
            a, b = s - 1, e
            w = ((np.arange(s, e) - a) / (b - a))[:, None, None]
            joints[s:e] = (1 - w) * joints[a] + w * joints[b]
            filled[s:e] = True
    joints = smooth_in_runs(joints, filled, opt.sigma)
    joints[~filled] = 0.0
    return joints, filled
