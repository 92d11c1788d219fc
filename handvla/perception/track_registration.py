"""Frames and tracks the SfM left out, placed against a reconstruction with fixed intrinsics.

`register_frame`: the world→camera pose of one frame by PnP (OpenCV RANSAC, 2 px, from the
interpolated guess, then Levenberg-Marquardt on the inliers) between its track observations and the
3D points of those tracks. On the VITRA example this places the 16 non-keyframes with a per-pair
rotation error of 0.05-0.07° median (0.67° when they were interpolated at stride 2) in 0.05 s.

`triangulate_tracks`: 3D points of the tracks the reconstruction has no point for, from all the
registered frames (linear triangulation; kept when every view reprojects within ``max_error`` px, in
front of every camera, with at least ``min_angle_deg`` between the first and last ray). They only add
scene points for the metric scale (`handvla.perception.scale`, whose rule was tuned on the denser
SIFT points); poses and focal are unchanged. On the example about 250 extra points (650 in all; SIFT
had 1300) gave camera paths of -9.3 % and -8.5 % of the reference across two hand-lift versions and two
verification settings (SIFT: -12.5 % and -9.4 %), against -13.4 % and -1.8 % without them: they make
the scale follow the SIFT pipeline's, not always closer to the reference.

Both take positions in COLMAP's pixel convention (pixel centres at +0.5).
"""

from __future__ import annotations

import cv2
import numpy as np

from handvla.geometry import invert_se3


def register_frame(
    xy: np.ndarray, ids: np.ndarray, track_xyz: dict[int, np.ndarray], K: np.ndarray, guess: np.ndarray,
    min_points: int = 12,
) -> np.ndarray | None:  # fmt: skip
    """World→camera 4x4 pose from the observations ``xy`` (N, 2) of tracks ``ids`` (N,), or None when
    fewer than ``min_points`` of them have a 3D point or remain PnP inliers."""
    sel = [(k, track_xyz[i]) for k, i in enumerate(ids.tolist()) if i in track_xyz]
    if len(sel) < min_points:
        return None
    X = np.array([x for _, x in sel], dtype=np.float64)
    x = np.ascontiguousarray(xy[[k for k, _ in sel]], dtype=np.float64)
    rvec = cv2.Rodrigues(guess[:3, :3])[0]
    tvec = guess[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X, x, K, None, rvec, tvec, True, 100, 2.0, 0.999, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok or inl is None or len(inl) < min_points:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(X[inl[:, 0]], x[inl[:, 0]], K, None, rvec, tvec)
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec[:, 0]
    return pose


def triangulate_tracks(
    observations: dict[int, list[tuple[int, np.ndarray]]], extrinsics: np.ndarray, K: np.ndarray,
    min_views: int = 3, max_error: float = 2.0, min_angle_deg: float = 1.5,
) -> np.ndarray:  # fmt: skip
    """(N, 3) points from ``observations`` (track id → [(frame, xy)] in frames with a pose in
    ``extrinsics``; see the module docstring)."""
    P = K @ extrinsics[:, :3, :]
    centres = invert_se3(extrinsics)[:, :3, 3]
    out = []
    for views in observations.values():
        if len(views) < min_views:
            continue
        ts = np.array([t for t, _ in views])
        xy = np.array([x for _, x in views])
        A = np.concatenate([xy[:, :1] * P[ts, 2] - P[ts, 0], xy[:, 1:] * P[ts, 2] - P[ts, 1]])
        X = np.linalg.svd(A)[2][-1]
        if abs(X[3]) < 1e-12:
            continue
        X = X[:3] / X[3]
        proj = np.einsum("nij,j->ni", P[ts], np.append(X, 1.0))
        if (proj[:, 2] <= 0).any() or np.linalg.norm(
            proj[:, :2] / proj[:, 2:] - xy, axis=1
        ).max() > max_error:
            continue
        rays = X - centres[ts]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        if np.degrees(np.arccos(np.clip(rays[0] @ rays[-1], -1.0, 1.0))) < min_angle_deg:
            continue
        out.append(X)
    return np.array(out, dtype=np.float64).reshape(-1, 3)
