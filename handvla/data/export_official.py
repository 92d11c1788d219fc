"""`handvla episodes export-official`: a dataset directory in the official VITRA-1M layout.

::

    ROOT/Annotation/{name}/episodic_annotations/{Prefix}_{video}_ep_{NNNNNN}.npy   (links)
    ROOT/Annotation/{name}/episode_frame_index.npz
    ROOT/Annotation/statistics/{name}_angle_statistics.json
    ROOT/Video/{Prefix}_root/{video file}                                          (links)

The official loader picks the video naming rule from the episode-name prefix, so the prefix is chosen
from our videos' naming rule: ``{video_name}.mp4`` -> ``Ego4D``, ``.MP4`` -> ``epic``, ``.webm`` ->
``somethingsomethingv2``. Episodes and videos are symbolic links (absolute), nothing is copied. The
statistics are computed here, as the official training code needs a statistics file per dataset.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from handvla.data.sources import EpisodeSource
from handvla.data.statistics import source_statistics
from handvla.episodes.dataset_dir import EPISODES_DIR, FRAME_INDEX_FILE, DatasetDir, parse_episode_id
from handvla.episodes.frame_index import FrameIndex, build_frame_index, write_frame_index

PREFIX_BY_PATTERN = {
    "{video_name}.mp4": "Ego4D",
    "{video_name}.MP4": "epic",
    "{video_name}.webm": "somethingsomethingv2",
}


def _link(target: Path, link: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    os.symlink(target.resolve(), link)


def export_official(dataset_dir: str | Path, root: str | Path) -> Path:
    """Write the official layout of ``dataset_dir`` under ``root``; returns the annotation folder."""
    dataset = DatasetDir.open(dataset_dir)
    pattern = dataset.info.videos.pattern
    prefix = PREFIX_BY_PATTERN.get(pattern)
    if prefix is None:
        raise ValueError(
            f"{dataset_dir}: videos named {pattern!r} have no official naming rule "
            f"(supported: {', '.join(PREFIX_BY_PATTERN)})"
        )
    root = Path(root)
    annotation = root / "Annotation" / dataset.name
    index = build_frame_index(dataset.root, write=False)
    renamed: dict[str, str] = {}
    videos: set[str] = set()
    for path in dataset.episode_files():
        _, video, suffix = parse_episode_id(path.stem)
        new_id = f"{prefix}_{video}_ep_{suffix}"
        renamed[path.stem] = new_id
        _link(path, annotation / EPISODES_DIR / f"{new_id}.npy")
        videos.add(video)
    for video in sorted(videos):
        source = dataset.video_path(video)
        if not source.is_file():
            raise ValueError(f"{dataset_dir}: the video of {video!r} is missing ({source})")
        _link(source, root / "Video" / f"{prefix}_root" / source.name)
    ids = np.array([renamed[str(i)] for i in index.index_to_episode_id])
    write_frame_index(annotation / FRAME_INDEX_FILE, FrameIndex(index.index_frame_pair, ids))
    files = {str(i): dataset.episodes_dir / f"{i}.npy" for i in index.index_to_episode_id}
    stats = source_statistics(EpisodeSource(f"{dataset.name}_angle", dataset.root, files, index, []))
    stats.save(root / "Annotation" / "statistics" / f"{dataset.name}_angle_statistics.json")
    return annotation
