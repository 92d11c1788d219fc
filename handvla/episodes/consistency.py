"""Cross-field consistency of an episode (beyond the per-field checks of `Episode` itself).

The relations hold in the official files (checked on the example) and in everything we write:
``transl_worldspace = joints_worldspace[:, 0]`` (the wrist joint), ``joints_camspace = R_w2c ·
joints_worldspace + t_w2c`` and ``global_orient_camspace = R_w2c · global_orient_worldspace``, each
at the frames where the hand is kept (elsewhere values are placeholders).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handvla.episodes.records import SIDES, Episode
from handvla.geometry import rotate_to_camera, world_to_camera


@dataclass(frozen=True)
class ConsistencyTolerances:
    """Largest differences accepted (metres; rotation-matrix entries)."""

    wrist_m: float = 1e-5  # transl_worldspace vs joints_worldspace[:, 0] (example: 3e-8)
    camspace_m: float = 1e-4  # joints_camspace (float32) vs the transformed world joints
    rotation: float = (
        1e-5  # largest matrix entry of global_orient_camspace − R_w2c · global_orient_worldspace
    )


def consistency_problems(episode: Episode, tolerances: ConsistencyTolerances | None = None) -> list[str]:
    """One line per relation that fails, naming the field, the largest difference and its frame."""
    tol = tolerances or ConsistencyTolerances()
    problems = []
    E = episode.extrinsics
    for side in SIDES:
        hand = episode.hand(side)
        frames = np.flatnonzero(hand.kept)
        if frames.size == 0:
            continue
        checks = (
            (
                "transl_worldspace",
                "joints_worldspace[:, 0]",
                np.linalg.norm(hand.transl_worldspace[frames] - hand.joints_worldspace[frames, 0], axis=-1),
                tol.wrist_m,
                "m",
            ),
            (
                "joints_camspace",
                "R_w2c · joints_worldspace + t_w2c",
                np.linalg.norm(
                    hand.joints_camspace[frames].astype(np.float64)
                    - world_to_camera(hand.joints_worldspace[frames], E[frames]),
                    axis=-1,
                ).max(axis=-1),
                tol.camspace_m,
                "m",
            ),
            (
                "global_orient_camspace",
                "R_w2c · global_orient_worldspace",
                np.abs(
                    hand.global_orient_camspace[frames]
                    - rotate_to_camera(hand.global_orient_worldspace[frames], E[frames])
                ).max(axis=(-2, -1)),
                tol.rotation,
                "(matrix entry)",
            ),
        )
        for name, relation, error, limit, unit in checks:
            worst = int(np.argmax(error))
            if error[worst] > limit:
                problems.append(
                    f"{side}.{name}: differs from {relation} by {error[worst]:.3g} {unit} "
                    f"at frame {int(frames[worst])} (tolerance {limit:g})"
                )
    return problems
