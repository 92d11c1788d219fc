"""Stable left/right identities over a video: detections linked into tracks, one side per track.

MediaPipe labels each detection's handedness per frame; a label that flips for a few frames (fast
motion, occlusion, a hand entering the view) would otherwise swap the left and right tracks. Here
the detections of consecutive frames are linked by palm-centre distance (Hungarian assignment; a link
must be shorter than ``gate`` × the larger hand's box diagonal, and a track may skip up to
``max_gap`` frames), and every track takes one side: the sign of its summed label log-odds
(``log(s / (1 - s))`` per detection, negative for "left"). Per frame at most one hand per side is
kept, the more confident one when two tracks claim the same side.

Measured: unchanged on the VITRA example and the static bimanual clip (no label flips there); on the
HaWoR kitchen clip 21 of 121 frames change — frames 35-49 and 105-108, where MediaPipe called both
hands "Right" and the left one was dropped (or kept as the right hand), now have both (checked by eye
on frame 40: the left hand, with the wristwatch, is on the left); frame 119 (the watch hand, alone and
labelled "Left") joins the right hand's track and is turned right, wrongly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from handvla.perception.handedness import log_odds_right
from handvla.perception.protocols import HandObservation

PALM = (0, 5, 9, 13, 17)


@dataclass
class _Track:
    members: list[tuple[int, int]] = field(default_factory=list)  # (frame, index in that frame)
    last: HandObservation | None = None
    last_frame: int = -1


def _centre(obs: HandObservation) -> np.ndarray:
    return obs.keypoints_2d[list(PALM)].mean(axis=0)


def _diagonal(obs: HandObservation) -> float:
    return float(np.linalg.norm(obs.keypoints_2d.max(axis=0) - obs.keypoints_2d.min(axis=0)))


def link_tracks(
    frames: Sequence[Sequence[HandObservation]], gate: float = 1.0, max_gap: int = 5
) -> list[list[tuple[int, int]]]:
    """Tracks as lists of ``(frame, index)`` into ``frames`` (see the module docstring)."""
    tracks: list[_Track] = []
    for t, hands in enumerate(frames):
        alive = [k for k, tr in enumerate(tracks) if t - tr.last_frame <= max_gap + 1]
        matched: set[int] = set()
        if alive and hands:
            cost = np.full((len(alive), len(hands)), np.inf)
            for a, k in enumerate(alive):
                prev = tracks[k].last
                for b, obs in enumerate(hands):
                    dist = float(np.linalg.norm(_centre(prev) - _centre(obs)))
                    if dist <= gate * max(_diagonal(prev), _diagonal(obs)):
                        cost[a, b] = dist
            finite = np.where(np.isfinite(cost), cost, 1e12)
            for a, b in zip(*linear_sum_assignment(finite), strict=True):
                if np.isfinite(cost[a, b]):
                    track = tracks[alive[a]]
                    track.members.append((t, int(b)))
                    track.last, track.last_frame = hands[b], t
                    matched.add(int(b))
        for b, obs in enumerate(hands):
            if b not in matched:
                tracks.append(_Track([(t, b)], obs, t))
    return [tr.members for tr in tracks]


def stable_sides(
    frames: Sequence[Sequence[HandObservation]], gate: float = 1.0, max_gap: int = 5
) -> list[dict[str, HandObservation]]:
    """Per frame, at most one hand per side, each side decided per track (module docstring)."""
    out: list[dict[str, HandObservation]] = [{} for _ in frames]
    for members in link_tracks(frames, gate, max_gap):
        evidence = sum(log_odds_right(frames[t][i]) for t, i in members)
        side = "right" if evidence >= 0 else "left"
        for t, i in members:
            obs = dataclasses.replace(frames[t][i], side=side)
            if side not in out[t] or obs.score > out[t][side].score:
                out[t][side] = obs
    return out
