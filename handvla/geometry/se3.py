"""Rigid transforms as ``(..., 4, 4)`` homogeneous matrices (metres).

Extrinsics in episodes are world-to-camera (``T_w2c``): ``x_cam = R_w2c @ x_world + t_w2c``.
"""

from __future__ import annotations

import numpy as np


def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` and translations ``(..., 3)`` -> transforms ``(..., 4, 4)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*lead, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)`` (uses ``Rᵀ``, not a general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_se3(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def compose_se3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` for transforms ``(..., 4, 4)`` (apply ``B`` first)."""
    return np.asarray(A, dtype=np.float64) @ np.asarray(B, dtype=np.float64)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply transforms ``(..., 4, 4)`` to points ``(..., N, 3)`` -> ``(..., N, 3)``."""
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], points) + T[..., None, :3, 3]


def world_to_camera(points_world: np.ndarray, T_w2c: np.ndarray) -> np.ndarray:
    """World points ``(..., N, 3)`` -> camera points ``(..., N, 3)`` with extrinsics ``(..., 4, 4)``."""
    return transform_points(T_w2c, points_world)


def camera_to_world(points_cam: np.ndarray, T_w2c: np.ndarray) -> np.ndarray:
    """Camera points ``(..., N, 3)`` -> world points ``(..., N, 3)`` with extrinsics ``(..., 4, 4)``."""
    return transform_points(invert_se3(T_w2c), points_cam)


def rotate_to_camera(R_world: np.ndarray, T_w2c: np.ndarray) -> np.ndarray:
    """World-frame orientations ``(..., 3, 3)`` -> camera frame: ``R_w2c @ R_world``."""
    return np.asarray(T_w2c, dtype=np.float64)[..., :3, :3] @ np.asarray(R_world, dtype=np.float64)


def camera_centers(T_w2c: np.ndarray) -> np.ndarray:
    """Camera centres in world coordinates ``(..., 3)`` of extrinsics ``(..., 4, 4)``."""
    return invert_se3(T_w2c)[..., :3, 3]
