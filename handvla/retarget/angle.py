"""The paper's angle-matching retargeting (VITRA appendix "Hand Pose Retargeting"): its robot-hand maps,
and the human joint angles it reads off keypoint triplets.

Angle matching drives every robot joint but the thumb's and the index finger's lateral swing
(abduction / adduction) straight from human joint angles; those lateral joints are optimised so that
two vectors match, the thumb tip - wrist vector and the index tip - index root vector, with the
objective of DexPilot / vector retargeting (`handvla.retarget.robot`). A human angle comes from
three keypoints ``A, B, C`` (two connected bones ``B - A`` and ``C - B``): ``arccos`` of the two bone
directions' dot product, i.e. 0 for a straight joint, signed by the cross product ``(B - A) × (C - B)``
against a reference axis of the hand frame (`handvla.retarget.human`: x out of the palm, y across,
z along the fingers). With ``project`` both bones are first projected onto the plane normal to the
axis, so the angle is the rotation about that axis only (lateral joints, whose bones also flex).
The angle is mapped linearly from its empirical human range ``human_range = [at robot lower, at robot
upper]`` (in that order, so a reversed joint is a reversed range) onto the robot range (default the
URDF limits; ``robot_range`` narrows it, e.g. to leave out hyperextension) and clipped.

A map is YAML (next to ``retargeting:`` in the dex-retargeting config file, key ``angle_matching``)::

    angle_matching:
      lateral_joints: [thumb_yaw, index_abduction]     # optimised
      vectors:                                          # robot links and human keypoints
        - {origin: base, task: thumb_tip, human: [0, 4]}
        - {origin: index_root, task: index_tip, human: [5, 8]}
      angles:
        - {joint: index_flex, triplet: [5, 6, 7], human_range: [0.0, 1.6]}
        - {joint: middle_spread, triplet: [0, 9, 10], human_range: [-0.3, 0.3], axis: [1, 0, 0],
           project: true}

``axis`` defaults to ``[0, 1, 0]``, the flexion axis of every finger (curling towards the palm
turns the bones about +y for both sides' frames). Joints in neither list follow their mimic source
when the URDF has one, and otherwise hold 0 (clipped to their limits). `BUILTIN_MAPS` holds maps for
the four hands of dex-retargeting's configs (Inspire, Allegro, LEAP, Ability), keyed by the URDF's
file name without the side (``inspire_hand``); their human ranges are the flexion ranges of an adult
hand (MCP about 90°, PIP about 100°, DIP about 80°, thumb joints less) and their robot ranges the same
(one to one, within the URDF limits: hands that bend further than a human's would otherwise over-curl).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

FLEXION_AXIS = (0.0, 1.0, 0.0)
PALM_NORMAL = (1.0, 0.0, 0.0)
#: empirical human flexion ranges (rad, 0 = straight) used by the built-in maps
MCP, PIP, DIP = (0.0, 1.6), (0.0, 1.75), (0.0, 1.4)
THUMB_MCP, THUMB_IP = (0.0, 1.0), (0.0, 1.3)
SPREAD = (-0.35, 0.35)


@dataclass(frozen=True)
class AngleJoint:
    """A robot joint driven by the human angle at keypoint triplet ``(A, B, C)``."""

    joint: str
    triplet: tuple[int, int, int]
    human_range: tuple[float, float]
    axis: tuple[float, float, float] = FLEXION_AXIS
    project: bool = False
    robot_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class MatchVector:
    """A vector optimised for the lateral joints: robot link ``origin`` -> ``task`` against human
    keypoint ``human[0]`` -> ``human[1]``."""

    origin: str
    task: str
    human: tuple[int, int]


@dataclass(frozen=True)
class AngleMap:
    lateral_joints: tuple[str, ...]
    vectors: tuple[MatchVector, ...]
    angles: tuple[AngleJoint, ...]


def human_angles(keypoints: np.ndarray, joints: tuple[AngleJoint, ...]) -> np.ndarray:
    """``(..., J)`` signed human angles (rad) of ``keypoints (..., 21, 3)`` in the hand frame."""
    k = np.asarray(keypoints, dtype=np.float64)
    out = np.empty((*k.shape[:-2], len(joints)))
    for j, spec in enumerate(joints):
        a, b, c = spec.triplet
        axis = np.asarray(spec.axis, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        u, v = k[..., b, :] - k[..., a, :], k[..., c, :] - k[..., b, :]
        if spec.project:
            u = u - np.sum(u * axis, axis=-1, keepdims=True) * axis
            v = v - np.sum(v * axis, axis=-1, keepdims=True) * axis
        nu, nv = np.linalg.norm(u, axis=-1), np.linalg.norm(v, axis=-1)
        cos = np.sum(u * v, axis=-1) / np.maximum(nu * nv, 1e-12)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        sign = np.where(np.sum(np.cross(u, v) * axis, axis=-1) < 0, -1.0, 1.0)
        out[..., j] = sign * angle
    return out


def map_to_robot(angles: np.ndarray, joints: tuple[AngleJoint, ...], limits: np.ndarray) -> np.ndarray:
    """``(..., J)`` robot joint values: each human angle mapped linearly from its human range onto the
    robot range (``limits (J, 2)`` URDF limits, narrowed by ``robot_range``) and clipped to it."""
    out = np.empty_like(np.asarray(angles, dtype=np.float64))
    for j, spec in enumerate(joints):
        lo, hi = (float(limits[j, 0]), float(limits[j, 1]))
        if spec.robot_range is not None:
            lo, hi = max(lo, spec.robot_range[0]), min(hi, spec.robot_range[1])
        h0, h1 = spec.human_range
        t = (angles[..., j] - h0) / (h1 - h0)
        out[..., j] = np.clip(lo + t * (hi - lo), lo, hi)
    return out


def _pairs(raw: Any, where: str, length: int, kind: type) -> tuple:
    if not isinstance(raw, list | tuple) or len(raw) != length:
        raise ValueError(f"{where} must be a list of {length} numbers, got {raw!r}")
    try:
        return tuple(kind(x) for x in raw)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a list of {length} numbers, got {raw!r}") from None


def parse_angle_map(raw: Any, source: str) -> AngleMap:
    """An `AngleMap` from its YAML form (module docstring); errors name ``source`` and the entry."""
    if not isinstance(raw, dict):
        raise ValueError(f"{source}: angle_matching must be a mapping, got {type(raw).__name__}")
    unknown = set(raw) - {"lateral_joints", "vectors", "angles"}
    if unknown:
        raise ValueError(f"{source}: angle_matching has unknown keys {sorted(unknown)}")
    lateral = raw.get("lateral_joints", [])
    if not isinstance(lateral, list) or not all(isinstance(j, str) for j in lateral):
        raise ValueError(f"{source}: angle_matching.lateral_joints must be a list of joint names")
    vectors = []
    for i, v in enumerate(raw.get("vectors", [])):
        where = f"{source}: angle_matching.vectors[{i}]"
        if not isinstance(v, dict) or not {"origin", "task", "human"} <= set(v):
            raise ValueError(f"{where} needs origin, task and human")
        vectors.append(
            MatchVector(str(v["origin"]), str(v["task"]), _pairs(v["human"], f"{where}.human", 2, int))
        )
    if lateral and not vectors:
        raise ValueError(f"{source}: angle_matching.lateral_joints are optimised against vectors; none given")
    angles = []
    for i, a in enumerate(raw.get("angles", [])):
        where = f"{source}: angle_matching.angles[{i}]"
        if not isinstance(a, dict) or not {"joint", "triplet", "human_range"} <= set(a):
            raise ValueError(f"{where} needs joint, triplet and human_range")
        extra = set(a) - {"joint", "triplet", "human_range", "axis", "project", "robot_range"}
        if extra:
            raise ValueError(f"{where} has unknown keys {sorted(extra)}")
        triplet = _pairs(a["triplet"], f"{where}.triplet", 3, int)
        if not all(0 <= t < 21 for t in triplet):
            raise ValueError(f"{where}.triplet indexes 21 keypoints (0..20), got {list(triplet)}")
        human_range = _pairs(a["human_range"], f"{where}.human_range", 2, float)
        if human_range[0] == human_range[1]:
            raise ValueError(f"{where}.human_range is empty: {list(human_range)}")
        axis = _pairs(a.get("axis", list(FLEXION_AXIS)), f"{where}.axis", 3, float)
        if np.linalg.norm(axis) == 0:
            raise ValueError(f"{where}.axis is zero")
        robot_range = a.get("robot_range")
        angles.append(
            AngleJoint(
                str(a["joint"]), triplet, human_range, axis, bool(a.get("project", False)),
                None if robot_range is None else _pairs(robot_range, f"{where}.robot_range", 2, float),
            )
        )  # fmt: skip
    names = [a.joint for a in angles]
    twice = sorted({n for n in names + list(lateral) if (names + list(lateral)).count(n) > 1})
    if twice:
        raise ValueError(f"{source}: angle_matching drives joints more than once: {twice}")
    return AngleMap(tuple(lateral), tuple(vectors), tuple(angles))


def _flex(joint: str, triplet: tuple[int, int, int], human: tuple[float, float]) -> dict:
    """A flexion entry matching the human angle one to one (robot range = the human range, within the
    URDF limits): robots whose joints bend further than a human's would otherwise over-curl."""
    return {"joint": joint, "triplet": list(triplet), "human_range": list(human), "robot_range": list(human)}


def _finger(joints: tuple[str, ...], root: int) -> list[dict]:
    """MCP, PIP, DIP flexion entries of a finger whose keypoints start at ``root`` (its MCP)."""
    triplets = [(0, root, root + 1), (root, root + 1, root + 2), (root + 1, root + 2, root + 3)]
    return [_flex(j, t, r) for j, t, r in zip(joints, triplets, (MCP, PIP, DIP), strict=False)]


def _spread(joint: str, root: int) -> dict:
    return {"joint": joint, "triplet": [0, root, root + 1], "human_range": list(SPREAD),
            "robot_range": list(SPREAD), "axis": list(PALM_NORMAL), "project": True}  # fmt: skip


def _thumb(joints: tuple[str, ...]) -> list[dict]:
    """Thumb MCP and IP flexion entries."""
    return [
        _flex(j, t, r) for j, t, r in zip(joints, ((1, 2, 3), (2, 3, 4)), (THUMB_MCP, THUMB_IP), strict=False)
    ]


def _four_fingers(name: str) -> dict:
    """Allegro and LEAP: index, middle, ring and thumb of 4 joints each."""
    if name == "allegro_hand":
        j = lambda k: f"joint_{k}.0"  # noqa: E731
        # per finger: spread, MCP, PIP, DIP; thumb: opposition, rotation, MCP, IP
        index, middle, ring, thumb = ([j(k) for k in range(f, f + 4)] for f in (0, 4, 8, 12))
        spread = {"index": index[0], "middle": middle[0], "ring": ring[0]}
        flex = {"index": index[1:], "middle": middle[1:], "ring": ring[1:]}
        thumb_lateral, thumb_flex = thumb[:2], thumb[2:]
        links = ("wrist", "link_15.0_tip", "link_1.0", "link_3.0_tip")
    else:
        # LEAP: per finger MCP flexion '1', spread '0', PIP '2', DIP '3' (kinematic order)
        spread = {"index": "0", "middle": "4", "ring": "8"}
        flex = {"index": ("1", "2", "3"), "middle": ("5", "6", "7"), "ring": ("9", "10", "11")}
        thumb_lateral, thumb_flex = ("12", "13"), ("14", "15")
        links = ("base", "thumb_tip_head", "pip", "index_tip_head")
    wrist, thumb_tip, index_root, index_tip = links
    return {
        "lateral_joints": [*thumb_lateral, spread["index"]],
        "vectors": [
            {"origin": wrist, "task": thumb_tip, "human": [0, 4]},
            {"origin": index_root, "task": index_tip, "human": [5, 8]},
        ],
        "angles": [
            *_finger(tuple(flex["index"]), 5),
            *_finger(tuple(flex["middle"]), 9),
            *_finger(tuple(flex["ring"]), 13),
            _spread(spread["middle"], 9),
            _spread(spread["ring"], 13),
            *_thumb(tuple(thumb_flex)),
        ],
    }


BUILTIN_MAPS: dict[str, dict] = {
    # Inspire: one flexion joint per finger (the next follows as a mimic joint), thumb yaw and pitch; no
    # index spread, so only the thumb's yaw is optimised (against the thumb vector)
    "inspire_hand": {
        "lateral_joints": ["thumb_proximal_yaw_joint"],
        "vectors": [{"origin": "base", "task": "thumb_tip", "human": [0, 4]}],
        "angles": [
            *(
                _flex(f"{f}_proximal_joint", (r, r + 1, r + 2), PIP)
                for f, r in (("index", 5), ("middle", 9), ("ring", 13), ("pinky", 17))
            ),
            _flex("thumb_proximal_pitch_joint", (1, 2, 3), THUMB_MCP),
        ],
    },
    # Ability: q1 per finger (q2 mimics it), thumb rotator q1 (optimised) and flexor q2
    "ability_hand": {
        "lateral_joints": ["thumb_q1"],
        "vectors": [{"origin": "base_link", "task": "thumb_tip", "human": [0, 4]}],
        "angles": [
            *(
                _flex(f"{f}_q1", (r, r + 1, r + 2), PIP)
                for f, r in (("index", 5), ("middle", 9), ("ring", 13), ("pinky", 17))
            ),
            _flex("thumb_q2", (1, 2, 3), THUMB_MCP),
        ],
    },
    "allegro_hand": _four_fingers("allegro_hand"),
    "leap_hand": _four_fingers("leap_hand"),
}


def builtin_map_name(urdf_path: str) -> str:
    """The key of `BUILTIN_MAPS` for a URDF path: its file name without ``.urdf`` and the side."""
    stem = urdf_path.replace("\\", "/").rsplit("/", 1)[-1].removesuffix(".urdf")
    for suffix in ("_right", "_left"):
        stem = stem.removesuffix(suffix)
    return stem
