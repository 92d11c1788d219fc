"""Closed-form rotation fits used by the hand IK and its calibration, batched over leading dims.

All inputs are float64-able arrays; directions need not be unit length (they are normalised here).
"""

from __future__ import annotations

import numpy as np

from handvla.geometry import axis_angle_to_matrix, matrix_to_axis_angle


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def kabsch_rotation(rest: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimising ``sum_k |R rest_k - observed_k|^2`` (no centring: both sets of
    vectors are taken from the same pivot). ``rest (K, 3)`` or ``(..., K, 3)``, ``observed (..., K, 3)``
    -> ``(..., 3, 3)`` proper rotations."""
    rest = np.asarray(rest, dtype=np.float64)
    observed = np.asarray(observed, dtype=np.float64)
    cov = np.einsum("...ki,...kj->...ij", observed, np.broadcast_to(rest, observed.shape))  # sum b a^T
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones((*d.shape, 3))
    fix[..., 2] = d
    return (u * fix[..., None, :]) @ vt


def swing_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``: ``(..., 3)`` -> ``(..., 3, 3)``.

    Opposite directions get a half turn about an axis perpendicular to ``a``."""
    a, b = np.broadcast_arrays(_unit(np.asarray(a, dtype=np.float64)), _unit(np.asarray(b, dtype=np.float64)))
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis, axis=-1)
    cos = np.sum(a * b, axis=-1)
    angle = np.arctan2(sin, cos)
    # perpendicular fallback for (anti)parallel pairs
    helper = np.where(np.abs(a[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    fallback = _unit(np.cross(a, helper))
    safe = sin > 1e-12
    axis = np.where(safe[..., None], axis / np.where(safe, sin, 1.0)[..., None], fallback)
    return axis_angle_to_matrix(axis * angle[..., None])


def closest_rotation_with_direction(a: np.ndarray, b: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """Of all rotations ``R`` with ``R a ∥ b`` (same direction), the one closest to ``prior``.

    Those rotations are ``Rot(b, θ) S`` with ``S`` the swing from ``a`` to ``b``; the geodesic distance
    to ``prior`` is smallest where ``tr(priorᵀ Rot(b, θ) S)`` is largest, which is
    ``θ = atan2(b · w, tr A - bᵀ A b)`` with ``A = S priorᵀ`` and ``w = (A23 - A32, A31 - A13, A12 - A21)``.
    ``a``, ``b`` ``(..., 3)``, ``prior`` ``(..., 3, 3)`` -> ``(..., 3, 3)``.
    """
    swing = swing_rotation(a, b)
    b = _unit(np.asarray(b, dtype=np.float64))
    prior = np.asarray(prior, dtype=np.float64)
    m = swing @ np.swapaxes(prior, -1, -2)
    w = np.stack([m[..., 1, 2] - m[..., 2, 1], m[..., 2, 0] - m[..., 0, 2], m[..., 0, 1] - m[..., 1, 0]], -1)
    along = np.einsum("...i,...ij,...j->...", b, m, b)
    theta = np.arctan2(np.sum(b * w, axis=-1), np.trace(m, axis1=-2, axis2=-1) - along)
    return axis_angle_to_matrix(b * theta[..., None]) @ swing


def hinge_rotation(
    a: np.ndarray, b: np.ndarray, axis: np.ndarray, center: np.ndarray | None = None
) -> np.ndarray:
    """The rotation ``center · Rot(axis, φ)`` (a hinge about ``axis`` after ``center``) that best turns
    direction ``a`` toward ``b``: ``φ`` is the signed angle between ``a`` and ``centerᵀ b`` projected on
    the plane normal to ``axis``. ``a``, ``b``, ``axis`` ``(..., 3)``, ``center`` ``(..., 3, 3)`` or
    None (identity) -> ``(..., 3, 3)``."""
    axis = _unit(np.asarray(axis, dtype=np.float64))
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if center is not None:
        b = np.einsum("...ji,...j->...i", np.asarray(center, dtype=np.float64), b)
    a, b, axis = np.broadcast_arrays(a, b, axis)
    pa = a - np.sum(a * axis, axis=-1, keepdims=True) * axis
    pb = b - np.sum(b * axis, axis=-1, keepdims=True) * axis
    phi = np.arctan2(np.sum(axis * np.cross(pa, pb), axis=-1), np.sum(pa * pb, axis=-1))
    hinge = axis_angle_to_matrix(axis * phi[..., None])
    return hinge if center is None else np.asarray(center, dtype=np.float64) @ hinge


def project_to_rotation(m: np.ndarray) -> np.ndarray:
    """The nearest rotation (Frobenius) to each matrix ``(..., 3, 3)``."""
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones((*d.shape, 3))
    fix[..., 2] = np.where(d == 0, 1.0, d)
    return (u * fix[..., None, :]) @ vt


def chordal_mean(rotations: np.ndarray, axis: int = 0) -> np.ndarray:
    """The chordal L2 mean of rotations ``(..., 3, 3)`` along ``axis`` (SVD projection of the mean)."""
    return project_to_rotation(np.mean(np.asarray(rotations, dtype=np.float64), axis=axis))


def principal_rotation_axis(rotations: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
    """The hinge axis that best explains rotations ``(T, ..., 3, 3)`` (after ``center (..., 3, 3)``):
    the top eigenvector of ``sum_t ω_t ω_tᵀ`` with ``ω_t`` the axis-angle of ``centerᵀ R_t``, signed so
    that the mean angle about it is positive. Returns unit axes ``(..., 3)``."""
    rotations = np.asarray(rotations, dtype=np.float64)
    if center is not None:
        rotations = np.swapaxes(np.asarray(center, dtype=np.float64), -1, -2) @ rotations
    omega = matrix_to_axis_angle(rotations)  # (T, ..., 3)
    scatter = np.einsum("t...i,t...j->...ij", omega, omega)
    _, vecs = np.linalg.eigh(scatter)
    axis = vecs[..., :, -1]
    sign = np.sign(np.einsum("t...i,...i->...", omega, axis))
    return axis * np.where(sign == 0, 1.0, sign)[..., None]


def rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """``Rot(axis, angle)``: axes ``(..., 3)`` (normalised here), angles ``(...)`` rad -> ``(..., 3, 3)``."""
    return axis_angle_to_matrix(_unit(np.asarray(axis, dtype=np.float64)) * np.asarray(angle)[..., None])


__all__ = [
    "chordal_mean",
    "closest_rotation_with_direction",
    "hinge_rotation",
    "kabsch_rotation",
    "principal_rotation_axis",
    "project_to_rotation",
    "rotation_about",
    "swing_rotation",
]
