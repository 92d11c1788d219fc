"""A small dataset directory of synthetic episodes *with* generated videos (tests, demos, benchmarks).

Frame ``k`` of every video is a smooth colour pattern that changes with ``k``, so different frames are
distinguishable to a model (a flat image would carry no information about the frame)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handvla.episodes.dataset_dir import DatasetDir, DatasetInfo, VideoSource
from handvla.episodes.frame_index import build_frame_index
from handvla.episodes.synthetic import make_synthetic_episode
from handvla.video.writer import write_video


def _frame(k: int, height: int, width: int) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    phase = 0.35 * k
    r = 127 + 100 * np.sin(x / width * 2 * np.pi + phase)
    g = 127 + 100 * np.cos(y / height * 2 * np.pi - phase)
    b = np.full_like(x, (40 * k) % 256)
    return np.stack([r, g, b], axis=-1).clip(0, 255).astype(np.uint8)


def make_video_dataset(
    root: str | Path,
    num_episodes: int = 2,
    num_frames: int = 24,
    image_size: tuple[int, int] = (48, 64),
    seed: int = 0,
    name: str = "gen",
    fps: float = 10,
    video_pattern: str = "{video_name}.mp4",
    codec: str = "libx264",
) -> DatasetDir:
    """Write ``num_episodes`` synthetic episodes (``make_synthetic_episode`` with seeds ``seed + n``),
    each with its own video ``videos/vid{n}.mp4`` (named by ``video_pattern``, encoded with the FFmpeg
    encoder ``codec``), and build the frame index."""
    root = Path(root)
    dataset = DatasetDir.create(root, DatasetInfo(name=name, videos=VideoSource("videos", video_pattern)))
    (root / "videos").mkdir(exist_ok=True)
    h, w = image_size
    for n in range(num_episodes):
        episode = make_synthetic_episode(num_frames, seed=seed + n, image_size=(h, w)).replace(
            video_name=f"vid{n}"
        )
        count = int(episode.video_decode_frame.max()) + 1
        frames = [_frame(k, h, w) for k in range(count)]
        path = root / "videos" / video_pattern.format(video_name=f"vid{n}")
        write_video(path, frames, fps=fps, codec=codec)
        dataset.write_episode(episode, n)
    build_frame_index(root)
    return dataset
