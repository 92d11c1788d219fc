"""Where the video of an episode frame lives: the official VITRA video naming rules.

Episode files are named ``{DatasetPrefix}_{video_name}_ep_{NNNNNN}.npy``; the prefix (the text before
the first ``_``) selects the video file name:

* ``Ego4D`` → ``{video_name}.mp4``, ``EgoExo4D`` → ``{video_name}.mp4``,
* ``epic`` → ``{video_name}.MP4``, ``somethingsomethingv2`` → ``{video_name}.webm``.

The folder the video file is looked up in is not chosen by the prefix but by the dataset name
(`handvla.official_layout.OFFICIAL_DATASET_VIDEO_DIRS`).

With ``clip_len`` set (videos split into parts of at most ``clip_len`` frames) every dataset uses
``{video_name}_part{k}.mp4`` with ``k = frame // clip_len + 1``, and the frame to decode in that file
is ``frame % clip_len``.

Our own datasets may instead give the rule as a format string with ``{video_name}`` (and, for split
videos, ``{part}``), e.g. ``"{video_name}.mp4"`` or ``"clips/{video_name}_part{part}.mkv"``.
"""

from __future__ import annotations

from pathlib import Path
from string import Formatter

from handvla.video.errors import VideoError

OFFICIAL_VIDEO_RULES: dict[str, str] = {
    "Ego4D": "{video_name}.mp4",
    "EgoExo4D": "{video_name}.mp4",
    "epic": "{video_name}.MP4",
    "somethingsomethingv2": "{video_name}.webm",
}
"""Dataset prefix → video file name format (official ``_resolve_video_path``)."""

OFFICIAL_CLIP_RULE = "{video_name}_part{part}.mp4"
"""The file name format of every dataset when videos are split into ``clip_len``-frame parts."""

_FIELDS = {"video_name", "part"}


def dataset_prefix(episode_name: str | Path) -> str:
    """Dataset prefix of an episode file name or path: the text of its stem before the first ``_``.

    ``"Ego4D_03cc49c3-..._ep_example.npy"`` → ``"Ego4D"``.
    """
    stem = Path(episode_name).name
    if stem.endswith(".npy"):
        stem = stem[: -len(".npy")]
    prefix, sep, _ = stem.partition("_")
    if not sep or not prefix:
        raise ValueError(f"episode name {str(episode_name)!r} has no '{{prefix}}_' dataset prefix")
    return prefix


def _rule_fields(rule: str) -> set[str]:
    try:
        fields = {name for _, name, _, _ in Formatter().parse(rule) if name is not None}
    except ValueError as err:
        raise ValueError(f"bad video naming rule {rule!r}: {err}") from None
    unknown = fields - _FIELDS
    if unknown or "video_name" not in fields:
        raise ValueError(
            f"video naming rule {rule!r} must use {{video_name}} (and optionally {{part}}); "
            f"unknown fields: {sorted(unknown)}"
        )
    return fields


def video_file_name(
    prefix_or_rule: str, video_name: str, frame: int, clip_len: int | None = None
) -> tuple[str, int]:
    """``(file name relative to the video root, frame index inside that file)`` for a video frame.

    ``prefix_or_rule`` is an official dataset prefix (a key of `OFFICIAL_VIDEO_RULES`) or a format
    string containing ``{video_name}`` (our own datasets). ``frame`` is the 0-based frame index in
    the full video (``video_decode_frame[f]``). With ``clip_len`` the file is part
    ``k = frame // clip_len + 1`` and the frame inside it ``frame % clip_len``; a format-string rule
    must then contain ``{part}``.
    """
    if int(frame) != frame or frame < 0:
        raise ValueError(f"frame must be a non-negative integer, got {frame!r}")
    frame = int(frame)
    if "{" in prefix_or_rule:
        rule = prefix_or_rule
        fields = _rule_fields(rule)
        if clip_len is not None and "part" not in fields:
            raise ValueError(f"video naming rule {rule!r} has no {{part}} field but clip_len={clip_len}")
        if clip_len is None and "part" in fields:
            raise ValueError(f"video naming rule {rule!r} uses {{part}}, which needs clip_len")
    elif prefix_or_rule in OFFICIAL_VIDEO_RULES:
        rule = OFFICIAL_CLIP_RULE if clip_len is not None else OFFICIAL_VIDEO_RULES[prefix_or_rule]
    else:
        raise ValueError(
            f"unknown dataset prefix {prefix_or_rule!r}: expected one of {sorted(OFFICIAL_VIDEO_RULES)} "
            "or a format string such as '{video_name}.mp4'"
        )
    if clip_len is None:
        return rule.format(video_name=video_name), frame
    if int(clip_len) != clip_len or clip_len <= 0:
        raise ValueError(f"clip_len must be a positive integer, got {clip_len!r}")
    clip_len = int(clip_len)
    return rule.format(video_name=video_name, part=frame // clip_len + 1), frame % clip_len


def resolve_video_frame(
    video_root: str | Path,
    prefix_or_rule: str,
    video_name: str,
    frame: int,
    clip_len: int | None = None,
    *,
    must_exist: bool = True,
) -> tuple[Path, int]:
    """``(video path, frame index inside that file)`` of frame ``frame`` of video ``video_name``.

    See `video_file_name` for the rules. With ``must_exist`` a missing file raises `VideoError`
    naming the expected path and the rule that produced it.
    """
    name, frame_in_file = video_file_name(prefix_or_rule, video_name, frame, clip_len)
    path = Path(video_root) / name
    if must_exist and not path.is_file():
        how = f"rule {prefix_or_rule!r}" + (
            f", clip_len={clip_len}: frame {frame} is frame {frame_in_file} of part {frame // clip_len + 1}"
            if clip_len
            else ""
        )
        raise VideoError(path, f"video file not found (expected from video {video_name!r}, {how})")
    return path, frame_in_file
