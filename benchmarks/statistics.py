"""What the normalisation statistics cost at scale (`handvla.data.statistics`), and the subsample error.

For each ``--episodes N``, a plain folder of N synthetic episodes of ``--frames`` frames (``--distinct``
generated files, the rest symbolic links to them cyclically, so a large dataset costs little disk)
and its frame index is made under ``--work``; then a fresh process computes the statistics with each
``--workers W`` and reports wall time, time per sample frame, the peak RSS of the parent and of the
largest worker, and the projection ``26 M frames × (s per frame per worker) / 16 workers``. Memory is
flat when the peaks do not grow with N.

The scaling runs leave the virtual camera out unless ``--virtual-camera`` (it costs far more per
frame than the labels). The camera is measured on its own: on ``--camera-episodes`` distinct
episodes (and on the example clip), the statistics with and without it, their time per frame, and
their difference per quantity (max over dims and hands of ``|Δmean| / std`` and ``|std_without /
std_with − 1|``, with the camera as the reference).

Also printed: the per-frame cost of the former computation (every sample and its explicit flip) next
to the streamed one (the flip as a sign change of the sums), both in this process on the same
episodes; the error of ``--subsample`` fractions over 3 seeds on the largest dataset (max over dims of
``|Δmean| / std`` and ``|std_sub / std − 1|``); and the figures on the official example clip when
``../shared/data`` holds it.

Usage: ``.venv/bin/python benchmarks/statistics.py [--episodes 1000 10000] [--workers 1 2]
[--subsample 0.01 0.1] [--virtual-camera] [--camera-episodes 200] [--work DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from handvla.actions.normalization import Statistics, StatisticsAccumulator
from handvla.data.human_sample import human_sample
from handvla.data.label_transform import flip_sample
from handvla.data.sources import open_sources
from handvla.data.statistics import add_sample, human_episode_sums, source_statistics
from handvla.episodes import make_synthetic_episode, write_episode
from handvla.episodes.frame_index import FrameIndex, write_frame_index
from handvla.episodes.npy_io import read_episode

FRAME_INDEX = "episode_frame_index.npz"
VITRA_FRAMES = 26_000_000
PROJECTION_WORKERS = 16
EXAMPLE_DIR = Path(__file__).resolve().parents[2] / "shared/data/vitra_example"


def make_dataset(root: Path, episodes: int, frames: int, distinct: int) -> None:
    """``episodes`` episode files (``distinct`` generated, the rest links) and their frame index."""
    root.mkdir(parents=True, exist_ok=True)
    originals = []
    for k in range(min(distinct, episodes)):
        path = root / f"Ego4D_gen{k:06d}_ep_000000.npy"
        if not path.exists():
            write_episode(path, make_synthetic_episode(frames, seed=k, both_hands=k % 2 == 0))
        originals.append(path)
    for n in range(len(originals), episodes):
        link = root / f"Ego4D_gen{n:06d}_ep_000000.npy"
        if not link.exists():
            link.symlink_to(originals[n % len(originals)].name)
    # drop_prob 0: the main hand is kept everywhere, so frames 0 .. T-2 are samples
    pairs = np.stack(
        [np.repeat(np.arange(episodes), frames - 1), np.tile(np.arange(frames - 1), episodes)], axis=1
    )
    ids = np.array([f"Ego4D_gen{n:06d}_ep_000000" for n in range(episodes)])
    write_frame_index(root / FRAME_INDEX, FrameIndex(pairs, ids))


def child(root: Path, workers: int, fraction: float, seed: int, camera: bool) -> None:
    """Print one JSON line: the statistics run on ``root`` with its time and peak memory."""
    start = time.perf_counter()
    (source,) = open_sources(root)
    stats = source_statistics(source, fraction=fraction, seed=seed, workers=workers, virtual_camera=camera)
    wall = time.perf_counter() - start
    print(
        json.dumps(
            {
                "wall_s": wall,
                "samples": len(source),
                "peak_parent_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "peak_worker_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
                "stats": stats.to_json(),
            }
        )
    )


def run_child(root: Path, workers: int, fraction: float = 1.0, seed: int = 0, camera: bool = False) -> dict:
    argv = [sys.executable, __file__, "--child", str(root), "--workers", str(workers)]
    argv += ["--fraction", str(fraction), "--seed", str(seed)]
    argv += ["--virtual-camera"] if camera else []
    out = subprocess.run(argv, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def per_frame_costs(root: Path, count: int) -> tuple[float, float]:
    """(former, streamed) seconds per sample frame on the first ``count`` episode files of ``root``."""
    episodes = [read_episode(p) for p in sorted(root.glob("*.npy"))[:count]]
    frames = sum(e.num_frames - 1 for e in episodes)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    acc = StatisticsAccumulator()
    for episode in episodes:
        for frame in range(episode.num_frames - 1):
            sample = human_sample(episode, frame, rng, chunk=1)
            add_sample(acc, sample)
            add_sample(acc, flip_sample(sample))
    former = (time.perf_counter() - start) / frames
    start = time.perf_counter()
    for position, episode in enumerate(episodes):
        human_episode_sums(episode, np.arange(episode.num_frames - 1), 0, position)
    return former, (time.perf_counter() - start) / frames


def errors(sub: Statistics, full: Statistics) -> tuple[float, float]:
    """Max over dims of ``|Δmean| / std`` and ``|std_sub / std − 1|`` (dims with std > 1e-9)."""
    out_mean, out_std = 0.0, 0.0
    for mean, std in (("state_mean", "state_std"), ("action_mean", "action_std")):
        ok = getattr(full, std) > 1e-9
        d_mean = np.abs(getattr(sub, mean) - getattr(full, mean))[ok] / getattr(full, std)[ok]
        d_std = np.abs(getattr(sub, std)[ok] / getattr(full, std)[ok] - 1.0)
        out_mean, out_std = max(out_mean, float(d_mean.max())), max(out_std, float(d_std.max()))
    return out_mean, out_std


QUANTITIES = {"t": slice(0, 3), "R": slice(3, 6), "fingers": slice(6, 51)}


def camera_difference(without: Statistics, with_camera: Statistics) -> dict[str, tuple[float, float]]:
    """Per quantity (state / action × translation, wrist rotation, fingers): max over dims and hands
    of ``|Δmean| / std`` and ``|std ratio − 1|``, the camera statistics as the reference."""
    out = {}
    for key, hand in (("state", 61), ("action", 51)):
        mean_a, mean_b = getattr(without, f"{key}_mean"), getattr(with_camera, f"{key}_mean")
        std_a, std_b = getattr(without, f"{key}_std"), getattr(with_camera, f"{key}_std")
        for name, block in QUANTITIES.items():
            dims = np.concatenate([np.arange(hand)[block], hand + np.arange(hand)[block]])
            dims = dims[std_b[dims] > 1e-9]
            d_mean = float((np.abs(mean_a[dims] - mean_b[dims]) / std_b[dims]).max())
            d_std = float(np.abs(std_a[dims] / std_b[dims] - 1.0).max())
            out[f"{key} {name}"] = (d_mean, d_std)
    return out


def report_camera(label: str, root: Path, workers: int) -> None:
    """The statistics of ``root`` without and with the virtual camera: time per frame, difference."""
    off, on = run_child(root, workers), run_child(root, workers, camera=True)
    diff = camera_difference(Statistics.from_json(off["stats"]), Statistics.from_json(on["stats"]))
    print(
        f"\nvirtual camera on {label} ({on['samples']} samples, {workers} workers): "
        f"{1e3 * off['wall_s'] / off['samples']:.3f} ms per frame without, "
        f"{1e3 * on['wall_s'] / on['samples']:.3f} ms with; 26 M frames on {PROJECTION_WORKERS} workers "
        f"with it: {VITRA_FRAMES * on['wall_s'] / on['samples'] * workers / PROJECTION_WORKERS / 3600:.1f} h"
    )
    print("  without vs with, max |Δmean|/std and max |std ratio − 1|:")
    for name, (d_mean, d_std) in diff.items():
        print(f"    {name:16s} {d_mean:.4f}  {d_std:.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--frames", type=int, default=23, help="per episode (VITRA-1M: ~22 samples each)")
    parser.add_argument("--distinct", type=int, default=2000)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--subsample", type=float, nargs="*", default=[0.01, 0.1])
    parser.add_argument("--virtual-camera", action="store_true", help="in the scaling runs too")
    parser.add_argument("--camera-episodes", type=int, default=200)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--fraction", type=float, default=1.0, help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.workers[0], args.fraction, args.seed, args.virtual_camera)
        return
    work = args.work or Path(tempfile.mkdtemp(prefix="handvla-stats-bench-"))
    print(f"cpus available: {len(os.sched_getaffinity(0))}, load average: {os.getloadavg()[0]:.1f}")
    largest, full = None, None
    for n in args.episodes:
        root = work / f"n{n}"
        start = time.perf_counter()
        make_dataset(root, n, args.frames, args.distinct)
        print(
            f"\n{n} episodes ({n * (args.frames - 1)} samples), made in {time.perf_counter() - start:.0f} s; "
            f"virtual camera {'on' if args.virtual_camera else 'off'}"
        )
        for w in args.workers:
            r = run_child(root, w, camera=args.virtual_camera)
            per_frame = r["wall_s"] / r["samples"]
            hours = VITRA_FRAMES * per_frame * w / PROJECTION_WORKERS / 3600
            print(
                f"  workers {w}: {r['wall_s']:.1f} s, {1e3 * per_frame:.3f} ms per frame, peak RSS parent "
                f"{r['peak_parent_mib']:.0f} MiB, largest worker {r['peak_worker_mib']:.0f} MiB; "
                f"26 M frames on {PROJECTION_WORKERS} workers: {hours:.2f} h"
            )
        largest, full = root, Statistics.from_json(r["stats"])
    former, streamed = per_frame_costs(largest, 100)
    print(
        f"\nper frame, one process: former (sample + explicit flip) {1e3 * former:.3f} ms, "
        f"streamed (flip as signs) {1e3 * streamed:.3f} ms"
    )
    for fraction in args.subsample:
        worst_mean, worst_std = 0.0, 0.0
        for seed in range(3):
            sub = run_child(largest, max(args.workers), fraction, seed, camera=args.virtual_camera)
            sub = Statistics.from_json(sub["stats"])
            m, s = errors(sub, full)
            worst_mean, worst_std = max(worst_mean, m), max(worst_std, s)
        print(
            f"subsample {fraction:g} of {largest.name[1:]} episodes (3 seeds): max |Δmean|/std "
            f"{worst_mean:.4f}, max |std ratio − 1| {worst_std:.4f}"
        )
    if args.camera_episodes:
        camera_root = work / f"camera{args.camera_episodes}"
        make_dataset(camera_root, args.camera_episodes, args.frames, args.camera_episodes)
        report_camera(f"{args.camera_episodes} distinct generated episodes", camera_root, max(args.workers))
    if EXAMPLE_DIR.is_dir():
        r = run_child(EXAMPLE_DIR, 1)
        print(
            f"\nofficial example clip: {r['samples']} samples in {r['wall_s']:.2f} s (process start excluded)"
        )
        report_camera("the official example clip", EXAMPLE_DIR, 1)


if __name__ == "__main__":
    main()
