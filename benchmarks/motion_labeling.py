"""Speed of `handvla.labeling.label_motion`: per-stage seconds and end-to-end fps.

Run: ``.venv/bin/python benchmarks/motion_labeling.py [VIDEO ...]`` (default: the three shared clips).
Limit the cores with e.g. ``taskset -c 0,1``. For a moving camera the SfM's counts follow (keyframes,
frames registered by PnP, points; `handvla.perception.colmap_poses`).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from handvla.labeling import label_motion

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT = [
    DATA / "vitra_example" / "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4",
    DATA / "static_bimanual" / "human-web.mp4",
    DATA / "hawor_kitchen" / "video_0.mp4",
]


def main(videos: list[Path]) -> None:
    print(f"cores available: {len(os.sched_getaffinity(0))}")
    for video in videos:
        if not video.exists():
            print(f"{video}: absent, skipped")
            continue
        t0 = time.perf_counter()
        res = label_motion(video)
        total = time.perf_counter() - t0
        T = res.episode.num_frames
        stages = ", ".join(f"{k} {v:.2f}" for k, v in res.timings.items())
        print(f"{video.name}: {T} frames at {res.work_size[1]}x{res.work_size[0]}, "
              f"{'moving' if res.motion.moving else 'static'}; {total:.2f} s = {T / total:.1f} fps; "
              f"stages (s): {stages}")  # fmt: skip
        if res.poses.info:
            print("  poses:", ", ".join(f"{k} {v:g}" for k, v in res.poses.info.items()))


if __name__ == "__main__":
    main([Path(a) for a in sys.argv[1:]] or DEFAULT)
