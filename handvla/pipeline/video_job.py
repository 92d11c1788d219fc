"""The work on one video: motion labeling -> segmentation -> captioning -> episodes.

Every stage writes its result atomically under ``DATASET_DIR/work/{video}/`` and is skipped when that
result exists, so a rerun after a crash redoes only what was not finished (the motion stage also
records its settings and is redone, with the stages after it, when they changed). The episodes of a video
are written last; a ``done.json`` marker written after them is what makes the video finished
(episodes of an unfinished video are removed and rewritten on the next run).
"""

from __future__ import annotations

import json
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from handvla.episodes.atomic import atomic_write_text
from handvla.episodes.dataset_dir import DatasetDir
from handvla.episodes.npy_io import read_episode, write_episode
from handvla.episodes.slicing import slice_episode
from handvla.labeling.segment import Segment, SegmentConfig, segment_hand

WORK_DIR = "work"
DONE_FILE = "done.json"
MOTION_SETTINGS_FILE = "motion-settings.json"


@dataclass
class ProcessSettings:
    """Everything a video's work depends on (picklable: sent to worker processes / Ray tasks)."""

    intrinsics: str | None = None  # a K (.json / .npy) or an official Ego4D intrinsics .npy
    fov_deg: float | None = None  # horizontal FoV when no intrinsics are given
    clip_seconds: float = 20.0  # motion labeling clip length (`handvla.labeling.motion_clips`)
    overlap_seconds: float = 2.0  # frames shared by consecutive motion clips
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    vlm: dict[str, str | None] | None = None  # base_url, model, api_key; None: captions pending
    caption_cache: str | None = None  # where VLM replies are cached (default: DATASET_DIR/work/vlm-cache)


@dataclass
class VideoRecord:
    """One line of ``manifest.jsonl``."""

    video: str
    source: str
    status: str  # "done" or "failed"
    episodes: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    notes: list[str] = field(default_factory=list)


def _stage_dir(dataset: DatasetDir, video_name: str) -> Path:
    return dataset.root / WORK_DIR / video_name


def is_done(dataset: DatasetDir, video_name: str) -> bool:
    return (_stage_dir(dataset, video_name) / DONE_FILE).is_file()


def _motion_key(settings: ProcessSettings) -> dict[str, Any]:
    """The settings the motion stage depends on (recorded next to its cached result)."""
    return {
        "intrinsics": settings.intrinsics,
        "fov_deg": settings.fov_deg,
        "clip_seconds": settings.clip_seconds,
        "overlap_seconds": settings.overlap_seconds,
    }


def _motion(video: Path, work: Path, settings: ProcessSettings, timings: dict, notes: list) -> Any:
    """The cached motion episode, unless it was made with other motion settings (then it is redone
    and the later stages' caches are dropped); a cache without recorded settings is kept."""
    path, key_path = work / "motion.npy", work / MOTION_SETTINGS_FILE
    key = _motion_key(settings)
    if path.is_file():
        if not key_path.is_file() or json.loads(key_path.read_text()) == key:
            return read_episode(path)
        notes.append("motion settings changed since the cached motion: relabelled")
        for stale in (path, work / "segments.json", work / "captions.json"):
            stale.unlink(missing_ok=True)
    from handvla.labeling.motion import MotionOptions, label_motion

    options = MotionOptions(
        intrinsics=settings.intrinsics,
        fov_deg=settings.fov_deg,
        clip_seconds=settings.clip_seconds,
        overlap_seconds=settings.overlap_seconds,
    )
    result = label_motion(video, options)
    for name, seconds in result.timings.items():
        timings[f"motion.{name}"] = seconds
    notes.extend(result.notes)
    write_episode(path, result.episode)
    atomic_write_text(key_path, json.dumps(key))
    return result.episode


def _segments(motion: Any, fps: float, work: Path, config: SegmentConfig) -> list[Segment]:
    path = work / "segments.json"
    if path.is_file():
        return [Segment(**s) for s in json.loads(path.read_text())]
    segments = []
    for side in ("left", "right"):
        hand = motion.hand(side)
        segments += segment_hand(hand.transl_worldspace, hand.kept, fps, side, config)
    atomic_write_text(path, json.dumps([asdict(s) for s in segments]))
    return segments


def _captions(
    video: Path, motion: Any, segments: list[Segment], work: Path, settings: ProcessSettings
) -> list:
    from handvla.labeling.caption.captioner import SegmentCaption, caption_segments
    from handvla.labeling.caption.render import CaptionMotion
    from handvla.labeling.caption.settings import VLMSettings
    from handvla.video.reader import VideoReader

    path = work / "captions.json"
    if path.is_file():
        return [SegmentCaption(**c) for c in json.loads(path.read_text())]
    cache = settings.caption_cache or str(work.parent / "vlm-cache")
    client = VLMSettings(**settings.vlm).client(cache_dir=cache)
    failures: list = []
    with VideoReader(video) as frames:
        captions = caption_segments(
            segments, frames, CaptionMotion.from_episode(motion), client, failures=failures
        )
    if failures:
        raise RuntimeError(f"captioning failed for {len(failures)} segment(s): {failures[0]}")
    atomic_write_text(path, json.dumps([asdict(c) for c in captions]))
    return captions


def _fps(video: Path) -> float:
    from handvla.video.reader import VideoReader

    with VideoReader(video) as reader:
        return float(reader.fps)


def process_video(video: str | Path, dataset_root: str | Path, settings: ProcessSettings) -> VideoRecord:
    """Run (or resume) the work on one video; never raises: a failure is recorded in the result."""
    video = Path(video)
    dataset = DatasetDir.open(dataset_root)
    name = video.stem
    record = VideoRecord(video=name, source=str(video.resolve()), status="failed")
    work = _stage_dir(dataset, name)
    work.mkdir(parents=True, exist_ok=True)
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        record.timings[stage] = round(now - clock, 4)
        clock = now

    try:
        motion = _motion(video, work, settings, record.timings, record.notes)
        lap("motion")
        fps = _fps(video)
        segments = _segments(motion, fps, work, settings.segment)
        lap("segment")
        captions = _captions(video, motion, segments, work, settings) if settings.vlm else None
        lap("caption")
        for stale in dataset.episodes_dir.glob(f"{dataset.name}_{name}_ep_*.npy"):
            stale.unlink()
        number = 0
        for segment in sorted(segments, key=lambda s: (s.start, s.side)):
            episode = slice_episode(motion, segment.start, segment.end, segment.side)
            if captions is not None:
                from handvla.labeling.caption.captioner import fill_episode_captions

                episode = fill_episode_captions(episode, captions)
                if episode.caption_status == "none":  # N/A: no meaningful manipulation
                    continue
            dataset.write_episode(episode.replace(video_name=name), number)
            number += 1
        lap("episodes")
        from handvla.pipeline.report import write_video_report

        write_video_report(dataset, name, video, fps)
        lap("report")
        record.episodes = number
        record.status = "done"
        if not segments:
            record.notes.append("no hand segments (no hands detected, or too short)")
        atomic_write_text(work / DONE_FILE, json.dumps(asdict(record)))
    except Exception as exc:  # one bad video never stops a batch
        record.error = f"{type(exc).__name__}: {exc}"
        record.notes.append(traceback.format_exc(limit=3))
    return record
