"""Run in the lerobot side venv: open a LeRobot dataset with lerobot's own classes and dump what they see.

usage: python lerobot_read_export.py ROOT OUT_DIR
Writes OUT_DIR/meta.json (totals, fps, tasks by index, episode metadata, feature names) and
OUT_DIR/frames.npz (every non-video column of `LeRobotDataset(...).hf_dataset`, in row order).
"""

import json
import logging
import sys
import warnings
from pathlib import Path

import lerobot_shim  # noqa: F401  (declares torchvision's op schemas before torchvision is imported)
import numpy as np

logging.disable(logging.WARNING)
warnings.filterwarnings("ignore")

from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata  # noqa: E402


def main() -> None:
    root, out = Path(sys.argv[1]), Path(sys.argv[2])
    meta = LeRobotDatasetMetadata("handvla/check", root=root)
    tasks = [None] * len(meta.tasks)
    for text, row in meta.tasks.iterrows():
        tasks[int(row["task_index"])] = str(text)
    episodes = []
    for row in meta.episodes:
        episodes.append({k: v for k, v in row.items() if not k.startswith("stats/")})
    dataset = LeRobotDataset("handvla/check", root=root)
    hf = dataset.hf_dataset.with_format("numpy")
    frames = {}
    for name in hf.column_names:
        values = hf[name]
        frames[name] = np.array([str(v) for v in values]) if name == "caption_status" else np.asarray(values)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "frames.npz", **frames)
    summary = {
        "total_episodes": meta.total_episodes,
        "total_frames": meta.total_frames,
        "num_frames": dataset.num_frames,
        "num_episodes": dataset.num_episodes,
        "fps": meta.fps,
        "tasks": tasks,
        "episodes": episodes,
        "video_keys": meta.video_keys,
        "names": {k: v for k, v in meta.names.items()},
        "stats_keys": sorted(meta.stats) if meta.stats is not None else None,
    }
    (out / "meta.json").write_text(json.dumps(summary, default=lambda x: np.asarray(x).tolist()))


if __name__ == "__main__":
    main()
