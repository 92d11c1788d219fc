"""Training throughput of the tiny config: samples/s and the share of step time spent waiting for data.

    .venv/bin/python benchmarks/train_step.py [--steps 30] [--workers 0 2] [--threads 2] [--frames 320x240]

Data: a generated dataset directory (2 episodes × 48 frames, videos of the given size, decoded per
sample as in real training). Each setting runs a fresh ``handvla train`` run (tiny config: batch 4,
2 repeated diffusion steps, no augmentation) and reports the mean over the steps after the first 5
(warm-up: worker start, first decode) of the step time, the time blocked on the DataLoader, and
samples/s. Numbers depend on the machine and its load; the table says which torch threads were used.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from handvla.data.demo_videos import make_video_dataset
from handvla.train.config import load_config
from handvla.train.data import DataSpec
from handvla.train.trainer import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", default="320x240", help="video WIDTHxHEIGHT")
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.frames.split("x"))
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"{args.threads} torch threads, batch {args.batch}, videos {width}x{height}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        make_video_dataset(data, num_episodes=2, num_frames=48, image_size=(height, width))
        print(f"{'workers':>8} {'step ms':>9} {'data wait ms':>13} {'wait share':>11} {'samples/s':>10}")
        for workers in args.workers:
            cfg = load_config(
                "tiny",
                [
                    f"max_steps={args.steps}",
                    "save_steps=100000",
                    f"data.num_workers={workers}",
                    f"batch_size={args.batch}",
                    f"total_batch_size={args.batch}",
                ],
            )
            t0 = time.perf_counter()
            run = train(cfg, [DataSpec(data)], Path(tmp) / f"run{workers}", progress=False)
            total = time.perf_counter() - t0
            rows = [json.loads(line) for line in (run.run_dir / "metrics.jsonl").read_text().splitlines()][5:]
            step = np.mean([r["step_time_s"] for r in rows])
            wait = np.mean([r["data_wait_s"] for r in rows])
            sps = np.mean([r["samples_per_s"] for r in rows])
            print(
                f"{workers:>8} {1000 * step:>9.1f} {1000 * wait:>13.1f} {wait / step:>10.0%} {sps:>10.1f}"
                f"   (run incl. setup {total:.1f} s)"
            )


if __name__ == "__main__":
    main()
