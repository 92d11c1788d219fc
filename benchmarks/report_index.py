"""Time of the audit report's dataset page (`handvla.pipeline.report_index.write_index`) for a synthetic
dataset of many videos: manifest records as `handvla process` writes them (summaries, flags and
episode summaries computed by `summarize_video` from synthetic motion), a tenth of them failed.

Usage: ``.venv/bin/python benchmarks/report_index.py [--videos 100] [--frames 900] [--runs 5]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from handvla.episodes.dataset_dir import DatasetDir, DatasetInfo, VideoSource
from handvla.episodes.slicing import slice_episode
from handvla.episodes.synthetic import make_synthetic_episode
from handvla.labeling.segment import SegmentConfig, segment_hand
from handvla.pipeline.report_index import write_index
from handvla.pipeline.video_job import VideoRecord
from handvla.pipeline.video_summary import summarize_video

FPS = 30.0
DISTINCT = 5  # distinct synthetic videos whose summaries the records cycle through


def _record(name: str, seed: int, frames: int) -> dict:
    if seed % 10 == 9:
        return asdict(
            VideoRecord(name, f"/videos/{name}.mp4", "failed", error="VideoError: cannot be opened")
        )
    motion = make_synthetic_episode(frames, seed=seed % DISTINCT, both_hands=True, caption_status="pending")
    segments = []
    for side in ("left", "right"):
        hand = motion.hand(side)
        segments += segment_hand(hand.transl_worldspace, hand.kept, FPS, side, SegmentConfig())
    episodes = [
        (f"bench_{name}_ep_{k:06d}", slice_episode(motion, s.start, s.end, s.side))
        for k, s in enumerate(sorted(segments, key=lambda s: (s.start, s.side)))
    ]
    summary = summarize_video(motion, None, FPS, episodes, caption_tried=False)
    record = VideoRecord(
        name, f"/videos/{name}.mp4", "done", episodes=len(episodes), timings={"motion": 60.0}
    )
    return {**asdict(record), **asdict(summary)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos", type=int, default=100)
    parser.add_argument("--frames", type=int, default=900)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        dataset = DatasetDir.create(
            Path(tmp) / "ds", DatasetInfo("bench", VideoSource("videos", "{video_name}.mp4"))
        )
        cache: dict[int, dict] = {}
        for k in range(args.videos):
            key = k % 10 if k % 10 == 9 else k % DISTINCT
            if key not in cache:
                cache[key] = _record("v", k, args.frames)
            record = {**cache[key], "video": f"video{k:04d}"}
            for e in record["episode_summaries"]:
                e["id"] = e["id"].replace("_v_", f"_video{k:04d}_")
            dataset.append_manifest(record)
        times = []
        for _ in range(args.runs):
            start = time.perf_counter()
            path = write_index(dataset)
            times.append(time.perf_counter() - start)
        episodes = sum(len(r.get("episode_summaries", [])) for r in dataset.read_manifest())
        print(
            f"{args.videos} videos, {episodes} episodes: dataset page {float(np.median(times)):.3f} s "
            f"(median of {args.runs}; min {min(times):.3f} s), {path.stat().st_size / 1e6:.2f} MB"
        )


if __name__ == "__main__":
    main()
