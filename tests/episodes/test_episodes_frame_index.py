"""The frame index says why episodes give no sample (and the command says how to caption them)."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from handvla.cli import app
from handvla.episodes import DatasetDir, DatasetInfo, make_synthetic_episode, read_frame_index
from handvla.episodes.frame_index import (
    CAPTIONED_NA,
    CAPTIONS_PENDING,
    NO_KEPT_PAIR,
    index_dataset,
    unsampled_reason,
)


def _dataset(root: Path) -> DatasetDir:
    ds = DatasetDir.create(root, DatasetInfo(name="ds"))
    ds.write_episode(make_synthetic_episode(6, seed=0, video_name="a"), 0)
    ds.write_episode(make_synthetic_episode(6, seed=1, video_name="b", caption_status="pending"), 0)
    ds.write_episode(make_synthetic_episode(6, seed=2, video_name="c", caption_status="pending"), 0)
    ds.write_episode(make_synthetic_episode(6, seed=3, video_name="d", caption_status="na"), 0)
    ds.write_episode(make_synthetic_episode(6, seed=4, video_name="e", unkept_frames=[1, 3, 5]), 0)
    return ds


def test_reasons_for_no_sample(tmp_path: Path):
    ds = _dataset(tmp_path / "ds")
    reasons = [unsampled_reason(ds.read_episode(i)) for i in ds.episode_ids()]
    assert reasons == [None, CAPTIONS_PENDING, CAPTIONS_PENDING, CAPTIONED_NA, NO_KEPT_PAIR]
    index, unsampled = index_dataset(ds.root)
    assert index.samples_per_episode().tolist() == [5, 0, 0, 0, 0]
    assert unsampled == {CAPTIONS_PENDING: 2, CAPTIONED_NA: 1, NO_KEPT_PAIR: 1}
    assert read_frame_index(ds.root).num_episodes == 5


def test_index_command_says_why_and_how_to_caption(tmp_path: Path):
    ds = _dataset(tmp_path / "ds")
    result = CliRunner().invoke(app, ["episodes", "index", str(ds.root)])
    assert result.exit_code == 0
    assert result.output.splitlines() == [
        f"{ds.frame_index_path}: 5 samples from 1 of 5 episodes",
        f"  2 episodes without samples: {CAPTIONS_PENDING}",
        f"  1 episode without samples: {CAPTIONED_NA}",
        f"  1 episode without samples: {NO_KEPT_PAIR}",
        f"  caption the pending ones with: handvla caption {ds.root} --vlm-base-url URL --vlm-model M",
    ]
