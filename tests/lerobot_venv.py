"""The lerobot side venv of the LeRobot checks (built by ``../shared/tools/lerobot-venv.sh``).

Its location is ``$HANDVLA_LEROBOT_VENV`` or ``.lerobot-venv`` in the repository root; tests that need
it skip with a message when it is absent.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COMPAT = REPO / "tests" / "compat"
VENV_ENV = "HANDVLA_LEROBOT_VENV"


def lerobot_python() -> Path:
    """The side venv's python; skips the test when the venv is absent."""
    venv = Path(os.environ.get(VENV_ENV, REPO / ".lerobot-venv"))
    python = venv / "bin" / "python"
    if not python.is_file():
        pytest.skip(
            f"no lerobot side venv at {venv} (build it with ../shared/tools/lerobot-venv.sh {venv}, "
            f"or point ${VENV_ENV} at one)"
        )
    return python


def run_in_lerobot(script: str, *args: str | Path, timeout: float = 600) -> str:
    """Run ``tests/compat/<script>`` in the side venv; its stdout (a failure shows its stderr)."""
    proc = subprocess.run(
        [str(lerobot_python()), str(COMPAT / script), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=COMPAT,
    )
    assert proc.returncode == 0, f"{script} failed in the lerobot venv:\n{proc.stderr[-4000:]}"
    return proc.stdout
