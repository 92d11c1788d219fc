"""Rotation conversions, batched over any leading dimensions.

The one place for rotation conventions in handvla:

* Euler angles are SciPy's lowercase ``'xyz'`` (extrinsic x, then y, then z; ``R = Rz @ Ry @ Rx``),
  in radians, exactly as the official VITRA data (wrist and every finger joint).
* Quaternions are scalar-last ``(x, y, z, w)``, SciPy's order.
* Axis-angle vectors are ``axis * angle`` in radians.
* 6D rotations come in two layouts, named in every function: ``rows`` (the first two rows of the
  matrix, concatenated, as VITRA's interpolation code) and ``cols`` (the first two columns, as
  HaMeR / HaWoR). They are never mixed.

Matrix <-> Euler / axis-angle / quaternion go through ``scipy.spatial.transform.Rotation`` so that
results agree bit for bit with the official code, which uses SciPy.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

EULER_ORDER = "xyz"
#: The mirror ``M = diag(-1, 1, 1)`` in x: between a left hand and the right-hand model, and of a
#: horizontally flipped camera.
MIRROR_X = np.diag([-1.0, 1.0, 1.0])


def _batched(fn_in, x: np.ndarray, tail: tuple[int, ...]) -> tuple[Rotation, tuple[int, ...]]:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[x.ndim - len(tail) :] != tail:
        raise ValueError(f"expected an array of shape (..., {', '.join(map(str, tail))}), got {x.shape}")
    lead = x.shape[: x.ndim - len(tail)]
    return fn_in(x.reshape((-1, *tail))), lead


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> SciPy ``'xyz'`` Euler angles ``(..., 3)`` in radians."""
    rot, lead = _batched(Rotation.from_matrix, R, (3, 3))
    return rot.as_euler(EULER_ORDER).reshape((*lead, 3))


def euler_xyz_to_matrix(euler: np.ndarray) -> np.ndarray:
    """SciPy ``'xyz'`` Euler angles ``(..., 3)`` in radians -> rotation matrices ``(..., 3, 3)``."""
    rot, lead = _batched(lambda e: Rotation.from_euler(EULER_ORDER, e), euler, (3,))
    return rot.as_matrix().reshape((*lead, 3, 3))


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> axis-angle vectors ``(..., 3)`` (radians)."""
    rot, lead = _batched(Rotation.from_matrix, R, (3, 3))
    return rot.as_rotvec().reshape((*lead, 3))


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` (radians) -> rotation matrices ``(..., 3, 3)``."""
    rot, lead = _batched(Rotation.from_rotvec, rotvec, (3,))
    return rot.as_matrix().reshape((*lead, 3, 3))


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)``, scalar last."""
    rot, lead = _batched(Rotation.from_matrix, R, (3, 3))
    return rot.as_quat().reshape((*lead, 4))


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)``, scalar last (normalised here) -> rotation matrices ``(..., 3, 3)``."""
    rot, lead = _batched(Rotation.from_quat, q, (4,))
    return rot.as_matrix().reshape((*lead, 3, 3))


def _gram_schmidt(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(e1 * b, axis=-1, keepdims=True) * e1
    e2 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return e1, e2, np.cross(e1, e2)


def matrix_to_6d_rows(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> 6D ``(..., 6)`` = ``[row 0, row 1]``."""
    R = np.asarray(R, dtype=np.float64)
    return R[..., :2, :].reshape((*R.shape[:-2], 6))


def rotation_6d_rows_to_matrix(d6: np.ndarray) -> np.ndarray:
    """6D ``(..., 6)`` in the rows layout -> rotation matrices ``(..., 3, 3)`` (Gram-Schmidt)."""
    d6 = np.asarray(d6, dtype=np.float64)
    r0, r1, r2 = _gram_schmidt(d6[..., :3], d6[..., 3:])
    return np.stack([r0, r1, r2], axis=-2)


def matrix_to_6d_cols(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> 6D ``(..., 6)`` = ``[column 0, column 1]``."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rotation_6d_cols_to_matrix(d6: np.ndarray) -> np.ndarray:
    """6D ``(..., 6)`` in the columns layout -> rotation matrices ``(..., 3, 3)`` (Gram-Schmidt)."""
    d6 = np.asarray(d6, dtype=np.float64)
    c0, c1, c2 = _gram_schmidt(d6[..., :3], d6[..., 3:])
    return np.stack([c0, c1, c2], axis=-1)


def geodesic_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle in radians of ``R1ᵀ R2``, broadcast over leading dims: ``(..., 3, 3)`` -> ``(...)``."""
    R = np.swapaxes(np.asarray(R1, dtype=np.float64), -1, -2) @ np.asarray(R2, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    return np.arctan2(np.linalg.norm(skew, axis=-1) / 2.0, cos)  # accurate for tiny and large angles


def orthonormality_error(R: np.ndarray) -> np.ndarray:
    """Max abs entry of ``Rᵀ R − I`` and ``|det R − 1|`` per matrix: ``(..., 3, 3)`` -> ``(...)``."""
    R = np.asarray(R, dtype=np.float64)
    gram = np.einsum("...ki,...kj->...ij", R, R) - np.eye(3)
    return np.maximum(np.abs(gram).max(axis=(-2, -1)), np.abs(np.linalg.det(R) - 1.0))


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rotation matrices ``(n, 3, 3)``, uniform on SO(3), drawn from ``rng``."""
    q = rng.standard_normal((n, 4))
    return quat_xyzw_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))
