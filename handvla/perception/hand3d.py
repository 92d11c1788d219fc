"""Metric camera-space hand joints from 2D landmarks, and MANO rotations through the IK.

**Depth ("palm lift", the best variant of ``cpu_motion_feasibility.md`` §2).** Each landmark is
back-projected along its pixel ray with MediaPipe's relative depth ``z`` (pixels):
``P_i = Z·q_i`` with ``q_i = (1 + z_i/f)·K⁻¹(u_i, v_i, 1)``. The single wrist depth ``Z`` is chosen in
closed form so that the palm bones (wrist to the five finger bases, and between neighbouring finger
bases) are ``hand_scale`` times as long as in MediaPipe's metric world landmarks. MediaPipe's hands
are smaller than MANO's; ``DEFAULT_HAND_SCALE = 1.08`` (measured palm ratio 1.08-1.15 on the VITRA
example; 1.08 removes most of the depth bias). ``log Z`` is then smoothed over time with a Gaussian
(``sigma`` frames, default 2) within runs of detected frames, moving each joint only along its ray, so
the 2D fit is kept. Measured on the example: 2.0 cm median wrist error (raw: 4.3 cm).

**Rotations.** `solve_ik` (prior "mean", i.e. swing-only with the default skeleton) gives
``global_orient`` and ``hand_pose``; the episode joints are the skeleton's forward kinematics from them
at the lifted wrist, so every written field is MANO-consistent. Skeleton: `HandSkeleton.from_mano` of
the configured MANO model at ``beta = 0`` when there is one, else `default_skeleton` (the rest bone
lengths measured on the VITRA example, in MANO's canonical layout). ``beta`` is always zeros (the mean
MANO shape): a monocular CPU estimate of the shape is not better than the mean.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from handvla.hands import MANO_PARENTS, MANO_TIP_PARENTS, HandSkeleton, solve_ik
from handvla.hands.synthetic import synthetic_rest_skeleton

DEFAULT_HAND_SCALE = 1.08
PALM_BONES = ((0, 1), (0, 5), (0, 9), (0, 13), (0, 17), (5, 9), (9, 13), (13, 17))


def default_skeleton() -> HandSkeleton:
    """A MANO-layout skeleton with the VITRA example's rest bone lengths and a flat-hand prior."""
    rest, tips = synthetic_rest_skeleton()
    offsets = np.concatenate([rest[1:] - rest[list(MANO_PARENTS[1:])], tips - rest[list(MANO_TIP_PARENTS)]])
    return HandSkeleton(offsets=offsets, mean_pose=np.broadcast_to(np.eye(3), (15, 3, 3)).copy())


def lift_rays(keypoints_2d: np.ndarray, keypoints_z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``q`` ``(..., 21, 3)``: the joints at unit wrist depth (see the module docstring)."""
    K = np.asarray(K, dtype=np.float64)
    uv = np.asarray(keypoints_2d, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    factor = 1.0 + np.asarray(keypoints_z, dtype=np.float64) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=-1) * factor[..., None]


def palm_depth(q: np.ndarray, world: np.ndarray, hand_scale: float = DEFAULT_HAND_SCALE) -> np.ndarray:
    """Wrist depth ``Z`` ``(...)`` making the palm bones of ``Z·q`` match ``hand_scale · world``."""
    a, b = np.array(PALM_BONES).T
    unit = np.linalg.norm(q[..., a, :] - q[..., b, :], axis=-1).sum(-1)
    metric = hand_scale * np.linalg.norm(world[..., a, :] - world[..., b, :], axis=-1).sum(-1)
    return metric / np.maximum(unit, 1e-9)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[cuts + 1]])
    ends = np.concatenate([idx[cuts], [idx[-1]]]) + 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def smooth_in_runs(values: np.ndarray, valid: np.ndarray, sigma: float, max_gap: int = 0) -> np.ndarray:
    """Gaussian smoothing along axis 0 within runs of ``valid`` frames (runs separated by at most
    ``max_gap`` missing frames are smoothed together, using only valid samples); invalid rows unchanged."""
    out = np.array(values, dtype=np.float64, copy=True)
    if sigma <= 0:
        return out
    valid = np.asarray(valid, dtype=bool)
    merged = valid.copy()
    for s, e in _runs(~valid):
        if 0 < s and e < len(valid) and e - s <= max_gap:
            merged[s:e] = True
    flat = out.reshape(len(out), -1)
    for s, e in _runs(merged):
        w = valid[s:e].astype(np.float64)
        seg = np.where(valid[s:e, None], flat[s:e], 0.0)
        num = gaussian_filter1d(seg * w[:, None], sigma, axis=0, mode="nearest")
        den = gaussian_filter1d(w, sigma, mode="nearest")[:, None]
        smoothed = num / np.maximum(den, 1e-9)
        flat[s:e][valid[s:e]] = smoothed[valid[s:e]]
    return flat.reshape(out.shape)


def lift_track(
    keypoints_2d: np.ndarray,
    keypoints_z: np.ndarray,
    world: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    hand_scale: float = DEFAULT_HAND_SCALE,
    sigma: float = 2.0,
) -> np.ndarray:
    """Metric camera-space joints ``(T, 21, 3)`` of one hand (zeros where not ``valid``)."""
    valid = np.asarray(valid, dtype=bool)
    q = lift_rays(keypoints_2d, keypoints_z, K)
    depth = np.ones(len(q))
    if valid.any():
        depth[valid] = palm_depth(q[valid], np.asarray(world)[valid], hand_scale)
    log_z = smooth_in_runs(np.log(np.maximum(depth, 1e-6)), valid, sigma)
    joints = q * np.exp(log_z)[:, None, None]
    joints[~valid] = 0.0
    return joints


def fit_rotations(
    joints: np.ndarray, valid: np.ndarray, side: str, skeleton: HandSkeleton | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IK on the valid frames: ``global_orient (T,3,3)``, ``hand_pose (T,15,3,3)`` (identity elsewhere)
    and the skeleton's FK joints ``(T, 21, 3)`` at the observed wrist (observed joints elsewhere)."""
    skeleton = skeleton or default_skeleton()
    T = len(joints)
    glob = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
    pose = np.broadcast_to(np.eye(3), (T, 15, 3, 3)).copy()
    fk = np.array(joints, dtype=np.float64, copy=True)
    valid = np.asarray(valid, dtype=bool)
    if valid.any():
        res = solve_ik(joints[valid], skeleton, side=side, prior="mean")
        glob[valid], pose[valid] = res.global_orient, res.hand_pose
        fk[valid] = skeleton.forward(res.global_orient, res.hand_pose, res.wrist, side=side)
    return glob, pose, fk
