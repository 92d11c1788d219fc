"""Random frame access speed: `VideoReader` (keyframe seeking) vs decoding from the start each time.

    .venv/bin/python benchmarks/frame_access.py [--video PATH] [-n 20] [--seed 0]

The default video is the HaWoR kitchen clip of ../shared/data when present, else a generated one
(300 frames 640x480, a keyframe every 30 frames). ``n`` frame indices are drawn uniformly with a fixed
seed; every method returns RGB uint8 arrays, checked identical to the baseline's. Methods:

* naive: open the file and decode from the first frame up to the wanted one, for every index;
* reader.frame: one `VideoReader` (cache off), ``frame(i)`` for each index in the drawn order;
* reader.frames: one `VideoReader`, ``frames(indices)`` (sorted, each GOP decoded once).

Both reader timings include building the frame index (demuxing the file once).
"""

from __future__ import annotations

import argparse
import hashlib
import platform
import tempfile
import time
from pathlib import Path

import av
import numpy as np

from handvla.video import VideoReader, counter_frame, write_video

DEFAULT_VIDEO = (
    Path(__file__).resolve().parents[1].parent / "shared" / "data" / "hawor_kitchen" / "video_0.mp4"
)


def _digest(frame: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).hexdigest()


def naive_frame(path: Path, index: int) -> np.ndarray:
    """Frame ``index`` by decoding from the start of a freshly opened file (the baseline)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.codec_context.thread_type = "AUTO"  # same decoder settings as VideoReader
        for k, frame in enumerate(container.decode(stream)):
            if k == index:
                return np.ascontiguousarray(frame.to_ndarray(format="rgb24"))
    raise IndexError(f"{path} has no frame {index}")


def generated_video(folder: Path) -> Path:
    """A 300-frame 640x480 30 fps libx264 video with a keyframe every 30 frames."""
    frames = (counter_frame(i, 480, 640) for i in range(300))
    return write_video(folder / "generated.mp4", frames, 30, gop_size=30, options={"preset": "veryfast"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--video", type=Path, default=None, help="video file (default: HaWoR kitchen clip)")
    parser.add_argument("-n", type=int, default=20, help="number of random frame indices")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        path = args.video or (DEFAULT_VIDEO if DEFAULT_VIDEO.exists() else generated_video(Path(tmp)))
        with VideoReader(path) as probe:
            info = probe.info
        indices = np.random.default_rng(args.seed).integers(0, info.num_frames, size=args.n)
        print(f"video: {path}")
        print(
            f"  {info.num_frames} frames {info.width}x{info.height} {info.fps:g} fps {info.codec}, "
            f"{info.keyframes} keyframes; machine: {platform.machine()} {platform.processor() or ''}".rstrip()
        )
        print(f"random indices: n={args.n} seed={args.seed} (first 10: {indices[:10].tolist()})")

        t0 = time.perf_counter()
        naive = [_digest(naive_frame(path, int(i))) for i in indices]
        t_naive = time.perf_counter() - t0

        t0 = time.perf_counter()
        with VideoReader(path, cache_size=0) as reader:
            single = [_digest(reader.frame(int(i))) for i in indices]
            seeks = reader.stats.seeks
        t_single = time.perf_counter() - t0

        t0 = time.perf_counter()
        with VideoReader(path, cache_size=0) as reader:
            batch = [_digest(f) for f in reader.frames(indices)]
            batch_seeks = reader.stats.seeks
        t_batch = time.perf_counter() - t0

        same = single == naive and batch == naive
        print(f"frames identical to the baseline: {'yes' if same else 'NO'}")
        print(f"{'method':<16}{'seconds':>10}{'frames/s':>12}{'speed-up':>10}  notes")
        rows = [
            ("naive", t_naive, "decode from frame 0 for every index"),
            ("reader.frame", t_single, f"{seeks} seeks"),
            ("reader.frames", t_batch, f"{batch_seeks} seeks, sorted batch"),
        ]
        for name, seconds, note in rows:
            print(f"{name:<16}{seconds:>10.2f}{args.n / seconds:>12.2f}{t_naive / seconds:>9.1f}x  {note}")
        if not same:
            raise SystemExit("the reader returned frames that differ from the baseline")


if __name__ == "__main__":
    main()
