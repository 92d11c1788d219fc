"""What the command line imports: reading episodes must not pull in the model or video stacks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from handvla.episodes import make_synthetic_episode, write_episode

HEAVY = ("torch", "transformers", "cv2", "mediapipe", "av", "pycolmap", "diffusers")

_PROBE = """
import json, sys
from handvla.cli import app
app(sys.argv[1:], standalone_mode=False)
print(json.dumps(sorted(m for m in {heavy} if m in sys.modules)))
"""


def _heavy_modules_after(*args: str) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE.format(heavy=HEAVY), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return json.loads(proc.stdout.splitlines()[-1])


def test_episode_commands_import_no_heavy_stack(tmp_path: Path):
    path = write_episode(tmp_path / "e.npy", make_synthetic_episode(5, seed=0))
    assert _heavy_modules_after("episodes", "validate", str(path)) == []
    assert _heavy_modules_after("episodes", "show", str(path)) == []


def test_help_lists_every_command():
    proc = subprocess.run(
        [str(Path(sys.executable).with_name("handvla")), "--help"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    for command in (
        "episodes",
        "stats",
        "model",
        "train",
        "analyze",
        "eval",
        "bench",
        "predict",
        "serve",
        "motion",
        "process",
        "demo",
        "caption",
    ):
        assert f" {command} " in proc.stdout, command
