"""Synthetic episodes with every field consistent, for tests and the demo.

A camera moves and turns smoothly (a few mm and about a degree per frame, like a head camera); a
hand moves in front of it. The 21 joints come from a toy skeleton (hand-sized bones, fingers curled
by the ``hand_pose`` rotations of their MANO joints), not from MANO: they are plausible, not exact.
Left hands mirror the right-hand skeleton in x, as MANO does. All relations of
`handvla.episodes.consistency` hold exactly (up to float32 rounding of ``joints_camspace``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from handvla.episodes.records import (
    NUM_BETAS,
    NUM_JOINTS,
    NUM_POSE_JOINTS,
    Episode,
    HandTrack,
    Side,
    other_side,
)
from handvla.geometry import (
    axis_angle_to_matrix,
    euler_xyz_to_matrix,
    intrinsics_from_fov,
    invert_se3,
    make_se3,
    random_rotations,
)

# Toy right hand in its canonical frame (metres): fingers along +x, palm normal -y, thumb towards +z.
# Per OpenPose finger (thumb, index, middle, ring, pinky): base joint (CMC for the thumb, MCP for the
# others) relative to the wrist, bone direction, three bone lengths, and its MANO pose joints.
_FINGERS: tuple[
    tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, ...], int], ...
] = (
    ((0.025, -0.005, 0.025), (0.6, 0.0, 0.8), (0.035, 0.032, 0.028), 12),  # thumb: MANO thumb1-3
    ((0.088, 0.0, 0.022), (1.0, 0.0, 0.0), (0.040, 0.024, 0.021), 0),  # index1-3
    ((0.092, 0.0, 0.002), (1.0, 0.0, 0.0), (0.044, 0.028, 0.023), 3),  # middle1-3
    ((0.086, 0.0, -0.017), (1.0, 0.0, 0.0), (0.041, 0.027, 0.022), 9),  # ring1-3
    ((0.076, 0.0, -0.034), (1.0, 0.0, 0.0), (0.032, 0.020, 0.019), 6),  # pinky1-3
)
CANONICAL_WRIST = np.array([0.0957, 0.0064, 0.0062])  # a typical MANO J0 (deprecated ``wrist`` field)

_VERBS = {
    "Pick up": ("Grasp", "Lift", "Take", "Grab"),
    "Put down": ("Place", "Set down", "Lay down", "Release"),
    "Open": ("Pull open", "Unclose", "Swing open", "Open up"),
    "Push": ("Shove", "Press", "Slide", "Move"),
    "Wipe": ("Clean", "Rub", "Scrub", "Swipe"),
    "Rotate": ("Turn", "Twist", "Spin", "Revolve"),
}
_OBJECTS = (
    "the cup",
    "the spray bottle",
    "the lid",
    "a sponge",
    "the drawer",
    "the bowl",
    "a towel",
    "the kettle",
)


def toy_hand_joints(hand_pose: np.ndarray, side: Side = "right") -> np.ndarray:
    """Joints ``(..., 21, 3)`` (m, OpenPose order) of the toy skeleton in its canonical frame, wrist at
    the origin, for local joint rotations ``hand_pose`` ``(..., 15, 3, 3)`` (MANO joint order)."""
    hand_pose = np.asarray(hand_pose, dtype=np.float64)
    lead = hand_pose.shape[:-3]
    joints = np.zeros((*lead, NUM_JOINTS, 3))
    for finger, (base, direction, lengths, first) in enumerate(_FINGERS):
        j = 1 + 4 * finger
        joints[..., j, :] = base
        chain = np.broadcast_to(np.eye(3), (*lead, 3, 3))
        bone = np.asarray(direction) / np.linalg.norm(direction)
        for k, length in enumerate(lengths):
            chain = chain @ hand_pose[..., first + k, :, :]
            joints[..., j + k + 1, :] = joints[..., j + k, :] + length * (chain @ bone)
    if side == "left":
        joints[..., 0] *= -1.0
    return joints


def _smooth(rng: np.random.Generator, num_frames: int, dims: int, speed: float) -> np.ndarray:
    """A smooth random curve ``(T, dims)`` starting at 0 whose steps are about ``speed`` per frame:
    a sum of three low-frequency sines with random amplitudes and phases."""
    t = np.arange(num_frames, dtype=np.float64)[:, None] / max(num_frames - 1, 1)
    out = np.zeros((num_frames, dims))
    for k in (1, 2, 3):
        # d/dt of a sin(pi k t) is at most a pi k / (T - 1) per frame.
        amp = (
            rng.normal(0.0, 1.0, size=dims) * speed * max(num_frames - 1, 1) / (np.pi * k * np.sqrt(3 * dims))
        )
        phase = rng.uniform(0, 2 * np.pi, size=dims)
        out += amp * (np.sin(np.pi * k * t + phase) - np.sin(phase))
    return out


def synthetic_camera(num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """World→camera extrinsics ``(T, 4, 4)`` of a smoothly moving and turning camera; the world frame
    is the first camera's."""
    path = _smooth(rng, num_frames, 3, 0.008)  # ~8 mm per frame
    turn = _smooth(rng, num_frames, 3, np.radians(1.5))  # ~1.5 degree per frame
    c2w = make_se3(axis_angle_to_matrix(turn), path)
    return invert_se3(c2w)


def _finger_poses(num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Local joint rotations ``(T, 15, 3, 3)``: fingers curling and opening smoothly."""
    curl = 0.5 + 0.4 * np.sin(np.linspace(0, np.pi, num_frames) + rng.uniform(0, np.pi))  # (T,) rad
    euler = np.zeros((num_frames, NUM_POSE_JOINTS, 3))
    flex = curl[:, None] * np.array([0.6, 1.0, 0.7])  # per phalanx
    for first in (0, 3, 6, 9):  # index, middle, pinky, ring flex about the canonical -z axis
        euler[:, first : first + 3, 2] = -flex
    euler[:, 12:15, 1] = 0.4 * flex  # thumb flexes about y
    euler += rng.normal(0.0, 0.02, size=euler.shape)
    return euler_xyz_to_matrix(euler)


def _hand_world(extrinsics: np.ndarray, side: Side, kept: np.ndarray, rng: np.random.Generator) -> HandTrack:
    """A hand in front of the first camera, moving ~2 cm per frame, turning smoothly."""
    T = extrinsics.shape[0]
    x = 0.15 if side == "right" else -0.15
    start_cam = np.array([x, 0.2, 0.45]) + rng.normal(0.0, 0.03, size=3)
    wrist = (invert_se3(extrinsics[0]) @ np.append(start_cam, 1.0))[:3] + _smooth(rng, T, 3, 0.02)
    base = random_rotations(1, rng)[0]
    orient = base @ axis_angle_to_matrix(_smooth(rng, T, 3, np.radians(3.0)))
    hand_pose = _finger_poses(T, rng)
    joints = np.einsum("tij,tkj->tki", orient, toy_hand_joints(hand_pose, side)) + wrist[:, None, :]
    j0 = CANONICAL_WRIST * (np.array([-1.0, 1.0, 1.0]) if side == "left" else 1.0)
    return HandTrack.from_world(
        extrinsics,
        beta=rng.normal(0.0, 0.8, size=NUM_BETAS),
        global_orient_worldspace=orient,
        hand_pose=hand_pose,
        joints_worldspace=joints,
        kept_frames=kept,
        canonical_wrist=j0,
    )


def _caption(rng: np.random.Generator) -> tuple[str, list[str]]:
    verb = list(_VERBS)[int(rng.integers(len(_VERBS)))]
    obj = _OBJECTS[int(rng.integers(len(_OBJECTS)))]
    caption = f"{verb} {obj}."
    # The official rephrasings: the caption without its period, then alternatives with a leading space.
    return caption, [f"{verb} {obj}"] + [f" {alt} {obj}" for alt in _VERBS[verb]]


def make_synthetic_episode(
    num_frames: int = 32,
    seed: int = 0,
    *,
    anno_type: Side = "right",
    video_name: str | None = None,
    first_frame: int = 0,
    both_hands: bool = False,
    unkept_frames: Sequence[int] = (),
    drop_prob: float = 0.0,
    caption_status: str | None = None,
    image_size: tuple[int, int] = (1080, 1440),
    fov_x_deg: float = 95.0,
) -> Episode:
    """A consistent synthetic episode of ``num_frames`` frames, deterministic in ``seed``.

    The main hand (``anno_type``) is kept everywhere except ``unkept_frames`` and frames dropped with
    probability ``drop_prob``; with ``both_hands`` the other hand is kept on a sub-range and has a
    caption there, otherwise it is absent (never kept, an empty-range caption, as the official
    example's left hand). ``caption_status`` ``"pending"`` / ``"none"`` leaves the text empty.
    ``video_decode_frame`` counts from ``first_frame``; intrinsics are a centred pinhole of
    ``image_size`` = (height, width) px and ``fov_x_deg``.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    rng = np.random.default_rng(seed)
    T = num_frames
    extrinsics = synthetic_camera(T, rng)
    main_kept = np.ones(T, dtype=np.int64)
    main_kept[rng.random(T) < drop_prob] = 0
    for f in unkept_frames:
        main_kept[f] = 0
    sub = other_side(anno_type)
    hands = {anno_type: _hand_world(extrinsics, anno_type, main_kept, rng)}
    main_caption, main_rephrase = _caption(rng)
    sub_caption, sub_rephrase = _caption(rng)
    if both_hands:
        start = int(rng.integers(0, max(1, T // 3)))
        end = int(rng.integers(start + 1, T + 1))
        sub_kept = np.zeros(T, dtype=np.int64)
        sub_kept[start:end] = 1
        hands[sub] = _hand_world(extrinsics, sub, sub_kept, rng)
        sub_range = (np.int64(start), np.int64(end))
    else:
        hands[sub] = HandTrack.absent(extrinsics)
        sub_range = (np.int64(0), np.int64(0))
    if caption_status is None:
        main_range = (0, np.int64(T))  # mixed int / np.int64, as the official example
        text = {anno_type: [(main_caption, main_range)], sub: [(sub_caption, sub_range)]}
        rephrase = {anno_type: [(main_rephrase, main_range)], sub: [(sub_rephrase, sub_range)]}
    else:
        text = {"left": [], "right": []}
        rephrase = {"left": [], "right": []}
    return Episode(
        extrinsics=extrinsics,
        intrinsics=intrinsics_from_fov(np.radians(fov_x_deg), image_size),
        video_decode_frame=np.arange(first_frame, first_frame + T, dtype=np.int64),
        video_name=video_name or f"synthetic-{seed:04d}",
        anno_type=anno_type,
        text={"right": text["right"], "left": text["left"]},
        text_rephrase={"right": rephrase["right"], "left": rephrase["left"]},
        left=hands["left"],
        right=hands["right"],
        video_clip_id_segment=np.full(T, seed, dtype=np.int64),
        caption_status=caption_status,
    )
