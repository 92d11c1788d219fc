"""The `handvla episodes` commands (through typer's CliRunner)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from handvla.cli import app
from handvla.episodes import (
    DatasetDir,
    DatasetInfo,
    make_synthetic_episode,
    read_episode,
    read_frame_index,
    write_episode,
)

runner = CliRunner()


def _run(*args: str):
    result = runner.invoke(app, ["episodes", *args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    return result


@pytest.fixture(params=["generated", "official"])
def episode_path(request: pytest.FixtureRequest, tmp_path: Path) -> Path:
    if request.param == "official":
        return request.getfixturevalue("example_episode_path")
    episode = make_synthetic_episode(25, seed=7, both_hands=True, unkept_frames=[4])
    return write_episode(tmp_path / "synthetic_synthetic-0007_ep_000000.npy", episode)


def test_validate_accepts_valid_files(episode_path: Path):
    result = _run("validate", str(episode_path))
    assert result.exit_code == 0, result.output
    assert result.output.strip() == "1 valid, 0 invalid"
    assert "ok" in _run("validate", "-v", str(episode_path)).output


def test_validate_reports_invalid_files(tmp_path: Path, episode_path: Path):
    folder = tmp_path / "mixed"
    (folder / "deep").mkdir(parents=True)
    good = write_episode(folder / "good.npy", read_episode(episode_path))
    (folder / "deep" / "junk.npy").write_bytes(b"junk")
    inconsistent = make_synthetic_episode(10, seed=1)
    inconsistent.right.transl_worldspace[2] += 0.01
    write_episode(folder / "deep" / "moved.npy", inconsistent)
    result = _run("validate", str(folder), str(tmp_path / "missing.npy"))
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert lines[-1] == "1 valid, 3 invalid"
    assert f"INVALID {folder / 'deep' / 'junk.npy'}: not a .npy file" in result.output
    assert (
        f"INVALID {folder / 'deep' / 'moved.npy'}: right.transl_worldspace: differs from joints_worldspace"
        in (result.output)
    )
    assert f"INVALID {tmp_path / 'missing.npy'}: no such file or directory" in result.output
    assert str(good) not in result.output
    # structure only: the inconsistent file passes
    assert _run("validate", "--no-consistency", str(folder / "deep" / "moved.npy")).exit_code == 0
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no .npy files" in _run("validate", str(empty)).output


def test_show(episode_path: Path):
    result = _run("show", str(episode_path))
    assert result.exit_code == 0, result.output
    episode = read_episode(episode_path)
    out = result.output
    assert f"frames        {episode.num_frames}" in out
    assert episode.video_name in out
    assert f"main hand     {episode.anno_type}" in out
    assert episode.main_caption in out
    for rephrasing in episode.captions(episode.anno_type)[0].rephrasings:
        assert rephrasing.strip() in out
    rotation = float(episode.total_rotvec_degree)
    assert f"rotation {rotation:.2f} deg (stored {rotation:.2f})" in out
    assert "FoV" in out and "wrist step mean" in out


def test_show_official_numbers(example_episode_path: Path):
    out = _run("show", str(example_episode_path)).output
    assert "kept 25/25 frames: [0, 25)" in out and "kept 0/25 frames: none" in out
    assert "path 0.2263 m (stored 0.2263)" in out
    assert "image 1440x1080, FoV 95.42 x 79.01 deg" in out
    assert "24 training samples" in out


def test_show_errors_are_messages(tmp_path: Path):
    result = _run("show", str(tmp_path / "missing.npy"))
    assert result.exit_code == 2
    assert "error:" in result.output and "no such file" in result.output
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY\x01\x00")
    result = _run("show", str(tmp_path / "bad.npy"))
    assert result.exit_code == 2 and "truncated .npy header" in result.output


def test_index_and_demo(tmp_path: Path):
    out = tmp_path / "demo"
    result = _run("demo", "--out", str(out), "--episodes", "4", "--frames", "12")
    assert result.exit_code == 0, result.output
    assert "validation: 4 valid, 0 invalid" in result.output
    dataset = DatasetDir.open(out)
    assert len(dataset.episode_ids()) == 4 and dataset.name == "synthetic"
    index = read_frame_index(out)
    assert f"frame index: {len(index)} samples" in result.output
    assert index.samples_per_episode()[-1] == 0  # the last demo episode's captions are pending
    # a second run replaces the demo's episodes
    assert _run("demo", "--out", str(out), "--episodes", "2", "--frames", "5").exit_code == 0
    assert len(DatasetDir.open(out).episode_ids()) == 2
    (out / "episode_frame_index.npz").unlink()
    result = _run("index", str(out))
    assert result.exit_code == 0
    index = read_frame_index(out)
    assert result.output.strip().splitlines() == [
        f"{out / 'episode_frame_index.npz'}: {len(index)} samples from 1 of 2 episodes",
        "  1 episode without samples: captions pending",
        f"  caption the pending ones with: handvla caption {out} --vlm-base-url URL --vlm-model M",
    ]
    assert _run("validate", str(out)).exit_code == 0


def test_demo_leaves_other_data_alone(tmp_path: Path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    result = _run("demo", "--out", str(other))
    assert result.exit_code == 2 and "does not hold a demo dataset" in result.output
    dataset = tmp_path / "dataset"
    DatasetDir.create(dataset, DatasetInfo(name="mine"))
    assert _run("demo", "--out", str(dataset)).exit_code == 2
    assert _run("demo", "--out", str(other), "--frames", "4", "--overwrite").exit_code == 0
    assert (other / "notes.txt").read_text() == "mine"


def test_index_errors(tmp_path: Path):
    result = _run("index", str(tmp_path))
    assert result.exit_code == 2 and "no episodic_annotations/ folder" in result.output


def test_synth(tmp_path: Path):
    path = tmp_path / "one.npy"
    result = _run("synth", str(path), "--frames", "9", "--seed", "4")
    assert result.exit_code == 0 and str(path) in result.output
    data = np.load(path, allow_pickle=True).item()
    assert data["extrinsics"].shape == (9, 4, 4)
    assert _run("validate", str(path)).exit_code == 0
