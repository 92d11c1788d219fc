"""The demo dataset: a small dataset directory of synthetic episodes, indexed and validated."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from handvla.episodes.dataset_dir import DatasetDir, DatasetError, DatasetInfo, make_provenance
from handvla.episodes.frame_index import FrameIndex, build_frame_index
from handvla.episodes.synthetic import make_synthetic_episode
from handvla.episodes.validate import FileCheck, validate_paths

DEMO_NAME = "synthetic"
DEMO_SOURCE = "handvla episodes demo (synthetic, no videos)"


def _replaceable(out: Path) -> bool:
    """Whether ``out`` is absent, empty, or a dataset an earlier demo wrote."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return True
    try:
        info = DatasetDir.open(out).info
    except DatasetError:
        return False
    return info.name == DEMO_NAME and info.provenance.get("source") == DEMO_SOURCE


@dataclass(frozen=True)
class DemoResult:
    """What `make_demo_dataset` made: the dataset, its episode files, index and validation."""

    dataset: DatasetDir
    episode_files: list[Path]
    index: FrameIndex
    checks: list[FileCheck]


def make_demo_dataset(
    out: str | Path, num_episodes: int = 6, num_frames: int = 48, seed: int = 0, overwrite: bool = False
) -> DemoResult:
    """Write ``num_episodes`` synthetic episodes (two per synthetic video; right and left main hands,
    some with both hands, gaps of unkept frames, the last one with captions pending) to the dataset
    directory ``out``, build its frame index and validate every episode.

    An earlier demo dataset at ``out`` is replaced; any other dataset, or a non-empty directory that
    is not a dataset, is refused unless ``overwrite`` (the episode files of a dataset are then
    replaced, other files left alone)."""
    if num_episodes < 1 or num_frames < 2:
        raise ValueError("the demo needs at least one episode of at least two frames")
    out = Path(out)
    if not overwrite and not _replaceable(out):
        raise DatasetError(
            f"{out}: exists and does not hold a demo dataset (pass overwrite to write there anyway)"
        )
    settings = {"num_episodes": num_episodes, "num_frames": num_frames, "seed": seed}
    info = DatasetInfo(name=DEMO_NAME, provenance=make_provenance(settings, source=DEMO_SOURCE))
    dataset = DatasetDir.create(out, info, exist_ok=True)
    for old in dataset.episode_files():
        old.unlink()
    files = []
    for i in range(num_episodes):
        gap_start = num_frames // 2
        episode = make_synthetic_episode(
            num_frames,
            seed=seed + i,
            anno_type="right" if i % 2 == 0 else "left",
            video_name=f"synthetic-video-{i // 2:03d}",
            first_frame=(i % 2) * num_frames,
            both_hands=i % 3 == 1,
            unkept_frames=range(gap_start, min(gap_start + 3, num_frames)) if i % 2 == 1 else (),
            drop_prob=0.05 if i % 4 == 3 else 0.0,
            caption_status="pending" if i == num_episodes - 1 and num_episodes > 1 else None,
        )
        files.append(dataset.write_episode(episode, number=i % 2))
    index = build_frame_index(out)
    checks = validate_paths([dataset.episodes_dir])
    return DemoResult(dataset, files, index, checks)
