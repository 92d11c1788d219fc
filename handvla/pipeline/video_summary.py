"""The per-video figures the manifest records for the report and for scripts: frames and frame rate,
the camera and hand facts of the motion stage, each side's kept share, the caption status counts, the
quality flags of the video and a short summary (with flags) of each of its episodes.

They are computed once, when a video is processed, so that the dataset page is drawn from the
manifest alone, without opening an episode file.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from handvla.actions.layout import SIDES
from handvla.episodes.records import Episode
from handvla.pipeline.motion_facts import MotionFacts
from handvla.pipeline.quality import episode_flags, video_flags, wrist_kinematics

CAPTIONED = "captioned"  # the caption-count key of a captioned episode (its caption_status is None)


@dataclass
class VideoSummary:
    """What `summarize_video` gives; the fields of the same names in the manifest record."""

    frames: int
    fps: float
    camera: dict[str, Any] | None  # `CameraFacts` as JSON; None: not recorded (an older motion cache)
    hands: dict[str, dict[str, Any]]  # side -> kept_frames, kept_share (of all frames), detected_frames,
    #                                    mean_score (None where not recorded)
    captions: dict[str, int]  # caption status ("captioned", "pending", "na", "none") -> episodes
    flags: list[dict[str, Any]]  # the video's `Flag` s as JSON
    episode_summaries: list[dict[str, Any]] = field(default_factory=list)  # id, side, start (video
    #   frame), frames, caption_status, peak_speed (m/s of the main wrist, None without two kept
    #   frames), flags


def summarize_video(
    motion: Episode,
    facts: MotionFacts | None,
    fps: float,
    episodes: list[tuple[str, Episode]],
    caption_tried: bool,
) -> VideoSummary:
    """The summary of a video from its whole-video ``motion`` episode, its facts and its written
    ``episodes`` as ``(episode id, episode)``; ``caption_tried`` as in `episode_flags`."""
    T = motion.num_frames
    hands = {}
    for side in SIDES:
        kept = int(motion.kept(side).sum())
        hand = facts.hands[side] if facts is not None else None
        hands[side] = {
            "kept_frames": kept,
            "kept_share": kept / T if T else 0.0,
            "detected_frames": hand.detected_frames if hand is not None else None,
            "mean_score": hand.mean_score if hand is not None else None,
        }
    kinematics = {side: wrist_kinematics(motion.hand(side), fps) for side in SIDES}
    captions: dict[str, int] = {}
    summaries = []
    for episode_id, episode in episodes:
        status = episode.caption_status or CAPTIONED
        captions[status] = captions.get(status, 0) + 1
        frames = episode.video_decode_frame
        speed, accel = (k[frames] for k in kinematics[episode.anno_type])
        peak = float(np.nanmax(speed)) if np.isfinite(speed).any() else None
        flags = episode_flags(episode, speed, accel, fps, caption_tried)
        summaries.append(
            {
                "id": episode_id,
                "side": episode.anno_type,
                "start": int(frames[0]),
                "frames": episode.num_frames,
                "caption_status": status,
                "peak_speed": peak,
                "flags": [f.to_json() for f in flags],
            }
        )
    return VideoSummary(
        frames=T,
        fps=fps,
        camera=asdict(facts.camera) if facts is not None else None,
        hands=hands,
        captions=captions,
        flags=[f.to_json() for f in video_flags(motion, facts, fps)],
        episode_summaries=summaries,
    )
