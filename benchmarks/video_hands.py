"""Hands of `handvla motion` on held-out in-the-wild videos: drawn hands kept, sides, false readings,
speed; and whether `handvla process` finishes on each video (no episodes from a video without hands).

    .venv/bin/python benchmarks/video_hands.py [--videos benchmarks/wild_videos/videos] [--only NAME]
        [--split both|tuning|test] [--no-process] [--per-frame] [--hands SPEC]

The videos of ``benchmarks/wild_videos/annotations.json`` are short clips from public GitHub
repositories, none of them a dev clip of ``../shared/data``, in two splits by source (each entry's
``split``). The **tuning** split (egocentric hand-object clips, third-person sign language, a highway
without any hands) is where the video proposals' variants were tried; the **test** split (a phone
over a keyboard, a selfie, a blurred top-down hand, a pool cleaner, a webcam, a chef, a kitchen and
a robot hand without human hands; then a fingerspelling hand, a hand turning before black, a phone's
holder waving and a hand flat on a cloth; then both hands turning a teddy bear in a lap, a webcam
gesture, a rock-paper-scissors clip and bare arms dancing) was added after and no setting was chosen
on it. Each entry names the repository, commit, licence and path of one video (not committed:
``benchmarks/wild_videos/fetch_videos.py`` materialises them under ``--videos``) and its annotated
frames, sampled every few frames: per visible hand a tight box (wrist to fingertips) in the video's
pixels and its side as the image shows it (``null`` when it cannot be told); a frame whose hands
are too small, blurred or cut to box is ``"skip": true`` and not scored; a frame with ``"hands": []``
shows none.

Per video, `handvla.labeling.label_motion` runs with the defaults of ``handvla motion`` (CPU:
MediaPipe hands, flow motion, COLMAP poses). A **reading** is one side of one frame where the episode
keeps that hand (``episode.kept(side)``): its 2D keypoints are the frame's detection
(``result.detections``, at the working resolution, scaled back to the video's pixels), or, on a frame
the cleaning filled in without a detection, the episode's camera-space joints projected with its
intrinsics. A drawn hand is **kept** when a reading's wrist and four knuckles (keypoints 0, 5, 9, 13,
17, OpenPose order) all lie inside its box grown by a quarter of the box's longer side on every edge;
readings and drawn hands are paired one to one (Hungarian on the distance of the wrist-and-knuckles
mean to the box centre, among the pairs that pass). Of the kept hands with a drawn side: **side**
correct. A reading paired with no drawn hand is **false**, counted per 40 scored frames. **raw** is the
same recall from the detections alone (before the episode's cleaning) and **fps** the frames per
second of `label_motion` (decode, hands, motion, poses, lift, world) over the whole video.

Then ``handvla process VIDEO --out TMP`` (its defaults: no VLM endpoint, captions from the motion)
runs in a temporary folder per video; its manifest record gives the status and the episode count.
The issue's bar (#30): kept >= 90 %, sides >= 95 %, false <= 2 per 40 frames, every video ``done``,
no episode from a video without hands. One line per source (``--only`` keeps the sources or videos
whose name contains NAME), then the pooled line of each split, then ``all``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from handvla.geometry import project
from handvla.hands.joints import OPENPOSE_PALM
from handvla.labeling import MotionResult, label_motion
from handvla.labeling.motion_options import motion_options

ANNOTATIONS = Path(__file__).resolve().parent / "wild_videos" / "annotations.json"
VIDEOS = ANNOTATIONS.parent / "videos"  # what wild_videos/fetch_videos.py writes
GROWTH = 0.25  # of the drawn box's longer side, on every edge
FALSE_PER = 40  # false readings are counted per this many scored frames
SIDES = ("left", "right")


@dataclass
class Reading:
    """One hand the labeling keeps on one frame: ``keypoints (21, 2)`` in the video's pixels."""

    side: str
    keypoints: np.ndarray
    detected: bool  # from the frame's detection (else the episode's projected joints)


@dataclass
class VideoScore:
    """The counts of one video (summed over its scored frames)."""

    source: str
    name: str
    frames: int = 0  # scored (annotated, not skipped) frames
    skipped: int = 0
    hands: int = 0
    kept: int = 0
    raw: int = 0
    sided: int = 0
    side_ok: int = 0
    false: int = 0
    num_frames: int = 0
    seconds: float = 0.0
    process: str = "-"
    episodes: int | None = None
    lines: list[str] = field(default_factory=list)  # per-frame details (--per-frame)


def grown(box: np.ndarray) -> np.ndarray:
    """``box`` (x0, y0, x1, y1) grown by `GROWTH` of its longer side on every edge."""
    margin = GROWTH * max(box[2] - box[0], box[3] - box[1])
    return box + np.array([-margin, -margin, margin, margin])


def passes(reading: Reading, box: np.ndarray) -> bool:
    """Whether ``reading``'s wrist and four knuckles all lie inside `grown` ``box``."""
    big = grown(box)
    pts = reading.keypoints[list(OPENPOSE_PALM)]
    return bool(np.all((pts >= big[:2]) & (pts <= big[2:])))


def pair(readings: list[Reading], boxes: list[np.ndarray]) -> list[tuple[int, int]]:
    """One-to-one (reading, box) pairs among those that `passes`, by least distance of the reading's
    wrist-and-knuckles mean to the box centre."""
    if not readings or not boxes:
        return []
    cost = np.full((len(readings), len(boxes)), 1e9)
    for i, reading in enumerate(readings):
        palm = reading.keypoints[list(OPENPOSE_PALM)].mean(axis=0)
        for j, box in enumerate(boxes):
            if passes(reading, box):
                cost[i, j] = float(np.linalg.norm(palm - (box[:2] + box[2:]) / 2))
    rows, cols = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if cost[i, j] < 1e9]


def frame_readings(result: MotionResult, t: int, video_size: tuple[int, int]) -> tuple[list, list]:
    """``(kept, raw)`` readings of frame ``t``: the hands the episode keeps there, and the frame's
    detections alone; keypoints in the video's pixels (``video_size`` = height, width)."""
    work_h, work_w = result.detections.image_size
    scale = np.array([video_size[1] / work_w, video_size[0] / work_h])
    seen = result.detections.frames[t]
    raw = [Reading(side, obs.keypoints_2d * scale, True) for side, obs in seen.items()]
    episode = result.episode
    kept = []
    for side in SIDES:
        if not episode.kept(side)[t]:
            continue
        if side in seen:
            kept.append(Reading(side, seen[side].keypoints_2d * scale, True))
        else:
            joints = getattr(episode, side).joints_camspace[t].astype(np.float64)
            kept.append(Reading(side, project(joints, episode.intrinsics), False))
    return kept, raw


def score_frames(score: VideoScore, entry: dict, result: MotionResult) -> None:
    """Add the annotated frames of ``entry`` to ``score`` (see the module docstring)."""
    size = (entry["height"], entry["width"])
    for frame in entry["frames"]:
        t = frame["frame"]
        if frame.get("skip"):
            score.skipped += 1
            continue
        drawn = frame["hands"]
        boxes = [np.asarray(hand["box"], dtype=np.float64) for hand in drawn]
        kept, raw = frame_readings(result, t, size)
        pairs = pair(kept, boxes)
        score.frames += 1
        score.hands += len(drawn)
        score.kept += len(pairs)
        score.raw += len(pair(raw, boxes))
        score.false += len(kept) - len(pairs)
        for i, j in pairs:
            if drawn[j]["side"] is not None:
                score.sided += 1
                score.side_ok += kept[i].side == drawn[j]["side"]
        found = {j: kept[i].side for i, j in pairs}
        score.lines.append(
            f"  {score.name}#{t}: drawn {[h['side'] for h in drawn]}, kept {[r.side for r in kept]} "
            f"(from detections {[r.detected for r in kept]}), paired {found}, raw {[r.side for r in raw]}"
        )


def run_process(video: Path, hands: str | None = None) -> tuple[str, int | None]:
    """``handvla process VIDEO [--hands SPEC]`` into a temporary dataset: its manifest's status and
    episode count (``"exit N"`` and None when it left no record)."""
    cli = Path(sys.executable).with_name("handvla")
    command = [str(cli) if cli.is_file() else "handvla", "process", str(video)]
    command += ["--hands", hands] if hands else []
    with tempfile.TemporaryDirectory(prefix="video_hands_") as tmp:
        out = Path(tmp) / "dataset"
        done = subprocess.run([*command, "--out", str(out)], capture_output=True, text=True, env=os.environ)
        manifest = out / "manifest.jsonl"
        lines = manifest.read_text().splitlines() if manifest.is_file() else []
    records = [json.loads(line) for line in lines if line.strip()]  # one video: its record is the last
    if not records:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or [""]
        return f"exit {done.returncode} ({tail[0]})", None
    record = records[-1]
    status = str(record.get("status"))
    if status != "done" and record.get("error"):
        status += f" ({record['error']})"
    return status, int(record.get("episodes") or 0)


def score_video(entry: dict, path: Path, with_process: bool, hands: str | None = None) -> VideoScore:
    """Label ``path`` with the defaults of ``handvla motion`` (``hands``: its ``--hands`` spec), score
    ``entry``'s frames, and run ``handvla process`` on it (same hands) unless not ``with_process``."""
    score = VideoScore(entry["source"], Path(entry["path"]).name)
    specs = dict.fromkeys(("intrinsics", "motion", "poses", "hands", "mano"))
    options = motion_options({**specs, "hands": hands})
    start = time.perf_counter()
    result = label_motion(path, options)
    score.seconds = time.perf_counter() - start
    score.num_frames = result.episode.num_frames
    score_frames(score, entry, result)
    if with_process:
        score.process, score.episodes = run_process(path, hands)
    return score


def _pct(n: int, d: int) -> str:
    return f"{100 * n / d:5.1f} %" if d else "   n/a "


def summary_line(name: str, scores: list[VideoScore]) -> str:
    """The figures of ``scores`` pooled (see the module docstring)."""
    total = {k: sum(getattr(s, k) for s in scores) for k in ("frames", "hands", "kept", "raw", "sided")}
    side_ok = sum(s.side_ok for s in scores)
    false = sum(s.false for s in scores)
    frames = sum(s.num_frames for s in scores)
    seconds = sum(s.seconds for s in scores)
    done = sum(s.process == "done" for s in scores)
    episodes = sum(s.episodes or 0 for s in scores)
    per = FALSE_PER * false / total["frames"] if total["frames"] else 0.0
    return (
        f"{name:16s} {len(scores):2d} vid {total['frames']:3d} fr  "
        f"kept {total['kept']:2d}/{total['hands']:2d} ({_pct(total['kept'], total['hands'])})  "
        f"raw {total['raw']:2d}/{total['hands']:2d} ({_pct(total['raw'], total['hands'])})  "
        f"side {side_ok:2d}/{total['sided']:2d} ({_pct(side_ok, total['sided'])})  "
        f"false {false:2d} ({per:4.1f}/{FALSE_PER} fr)  "
        f"{frames / max(seconds, 1e-9):5.1f} fps  process done {done}/{len(scores)}, {episodes} episodes"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--videos", type=Path, default=VIDEOS, help="where fetch_videos.py put them")
    parser.add_argument("--annotations", type=Path, default=ANNOTATIONS)
    parser.add_argument("--only", help="keep the sources or videos whose name contains this")
    parser.add_argument("--no-process", action="store_true", help="skip the `handvla process` runs")
    parser.add_argument("--per-frame", action="store_true", help="also print one line per scored frame")
    parser.add_argument("--hands", help="the hands estimator spec, as `handvla motion --hands` takes it")
    parser.add_argument("--split", choices=("both", "tuning", "test"), default="both")
    args = parser.parse_args()
    entries = json.loads(args.annotations.read_text())
    if args.split != "both":
        entries = [e for e in entries if e["split"] == args.split]
    if args.only:
        entries = [e for e in entries if args.only in e["source"] or args.only in e["path"]]
    scores: list[VideoScore] = []
    for entry in entries:
        path = args.videos / entry["source"] / entry["path"]
        if not path.is_file():
            print(f"{entry['source']}/{entry['path']}: missing under {args.videos} "
                  "(benchmarks/wild_videos/fetch_videos.py fetches it); left out")  # fmt: skip
            continue
        score = score_video(entry, path, not args.no_process, args.hands)
        scores.append(score)
        print(f"  {score.source}/{score.name}: {score.frames} scored frames ({score.skipped} skipped), "
              f"{score.hands} hands, kept {score.kept}, false {score.false}, {score.num_frames} frames "
              f"in {score.seconds:.1f} s, process {score.process}, episodes {score.episodes}")  # fmt: skip
        if args.per_frame:
            print("\n".join(score.lines))
    if not scores:
        raise SystemExit(f"no annotated video under {args.videos}")
    print(f"--hands {args.hands or 'mediapipe'}, other settings handvla motion's defaults; box grown by "
          f"{GROWTH:g} of its longer side on every edge")  # fmt: skip
    for source in dict.fromkeys(s.source for s in scores):
        print(summary_line(source, [s for s in scores if s.source == source]))
    splits = {e["source"]: e["split"] for e in entries}
    for split in dict.fromkeys(splits.values()):
        print(summary_line(split, [s for s in scores if splits[s.source] == split]))
    print(summary_line("all", scores))


if __name__ == "__main__":
    main()
