"""Hand sides and the mirror that maps a left hand onto the right-hand MANO model (VITRA convention).

Only the right MANO model is used. A left hand is the right model mirrored in x: positions are
x-negated (``M p`` with ``M = diag(-1, 1, 1)``), orientations are conjugated (``M R M``), ``hand_pose``
is shared by both sides, and mesh faces are re-wound ``(0, 2, 1)``.
"""

from __future__ import annotations

import numpy as np

from handvla.actions.layout import Side
from handvla.geometry.rotations import MIRROR_X

__all__ = ["MIRROR_X", "Side", "check_side", "mirror_points", "mirror_rotations"]


def check_side(side: str) -> Side:
    """``side`` if it is ``'right'`` or ``'left'``; ``ValueError`` otherwise."""
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    return side  # type: ignore[return-value]


def mirror_points(points: np.ndarray) -> np.ndarray:
    """Positions ``(..., 3)`` mirrored in x (float64 copy)."""
    out = np.array(points, dtype=np.float64)
    out[..., 0] *= -1.0
    return out


def mirror_rotations(rotations: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` conjugated by the mirror: ``M R M`` (float64)."""
    return MIRROR_X @ np.asarray(rotations, dtype=np.float64) @ MIRROR_X
