"""Cutting an episode out of a longer one (a segment of a whole-video motion episode)."""

from __future__ import annotations

from dataclasses import replace

from handvla.episodes.motion import hand_motion_maxima
from handvla.episodes.records import HAND_KEYS, SIDES, Episode, HandTrack

PER_FRAME_HAND_FIELDS = tuple(k for k in HAND_KEYS if k != "beta" and not k.startswith("max_"))


def slice_track(track: HandTrack, start: int, end: int) -> HandTrack:
    """Frames ``[start, end)`` of a hand track; the movement maxima are recomputed."""
    sliced = {
        name: getattr(track, name)[start:end].copy()
        for name in PER_FRAME_HAND_FIELDS
        if getattr(track, name) is not None
    }
    out = replace(track, **sliced, extra={})
    maxima = hand_motion_maxima(out)
    return replace(
        out,
        max_translation_movement=maxima.translation,
        max_wrist_rotation_movement=maxima.wrist_rotation,
        max_finger_joint_angle_movement=maxima.finger_rotation,
    )


def slice_episode(episode: Episode, start: int, end: int, anno_type: str) -> Episode:
    """Frames ``[start, end)`` of ``episode`` as a new episode whose main hand is ``anno_type``.

    Per-frame fields (extrinsics, ``video_decode_frame``, both hands) are cut; the summary statistics
    (``avg_speed``, ``total_rotvec_degree``, ``total_transl_dist``) are recomputed for the new range;
    captions are not carried over (empty, ``caption_status="pending"``: captioning fills them).
    """
    T = episode.num_frames
    if not 0 <= start < end <= T:
        raise ValueError(f"slice [{start}, {end}) is outside the episode of {T} frames")
    if anno_type not in SIDES:
        raise ValueError(f"anno_type must be 'left' or 'right', got {anno_type!r}")
    clip = None if episode.video_clip_id_segment is None else episode.video_clip_id_segment[start:end].copy()
    return replace(
        episode,
        extrinsics=episode.extrinsics[start:end].copy(),
        video_decode_frame=episode.video_decode_frame[start:end].copy(),
        video_clip_id_segment=clip,
        anno_type=anno_type,
        left=slice_track(episode.left, start, end),
        right=slice_track(episode.right, start, end),
        text={"left": [], "right": []},
        text_rephrase={"left": [], "right": []},
        caption_status="pending",
        avg_speed=None,
        total_rotvec_degree=None,
        total_transl_dist=None,
        extra={},
    )
