"""tests/compat/check_numpy1_load.py, run here with our numpy (CI runs it with numpy 1.26.4)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handvla.episodes import make_synthetic_episode, write_episode, write_episode_dict

SCRIPT = Path(__file__).resolve().parents[1] / "compat" / "check_numpy1_load.py"


def _check(*paths: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, paths)], capture_output=True, text=True, check=False
    )


def test_accepts_what_we_write(tmp_path: Path):
    files = [
        write_episode(tmp_path / "a.npy", make_synthetic_episode(9, seed=0, both_hands=True)),
        write_episode(tmp_path / "b.npy", make_synthetic_episode(3, seed=1, caption_status="pending")),
    ]
    result = _check(*files)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("ok ") == 2


def test_accepts_the_official_example(example_episode_path: Path):
    assert _check(example_episode_path).returncode == 0


@pytest.mark.skipif(
    np.lib.NumpyVersion(np.__version__) < "2.0.0", reason="needs numpy 2 to write numpy 2 pickles"
)
def test_rejects_numpy2_pickles(tmp_path: Path):
    native = tmp_path / "native.npy"
    array = np.empty((), dtype=object)
    array[()] = make_synthetic_episode(5, seed=0).to_dict()
    np.save(native, array, allow_pickle=True)  # numpy 2: protocol 4, numpy._core names
    result = _check(native)
    assert result.returncode == 1 and "FAIL" in result.stdout


def test_rejects_wrong_layouts(tmp_path: Path):
    data = make_synthetic_episode(5, seed=0).to_dict()
    del data["right"]["wrist"]
    data["intrinsics"] = data["intrinsics"].astype(np.float32)
    broken = write_episode_dict(tmp_path / "broken.npy", data, validate=False)
    result = _check(broken)
    assert result.returncode == 1
    assert (
        "right: expected a dict with keys" in result.stdout and "intrinsics: dtype float32" in result.stdout
    )
    assert _check().returncode == 2
