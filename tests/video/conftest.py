"""Fixtures of the video tests: generated counter-pattern videos and a plain sequential decoder."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest

from handvla.video import counter_frame, write_video


def _decode_all(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


@pytest.fixture(scope="session")
def decode_all() -> Callable[[Path], list[np.ndarray]]:
    """``decode_all(path)``: every frame decoded from the start by plain PyAV, RGB uint8 (H, W, 3)."""
    return _decode_all


@pytest.fixture(scope="session")
def shared_file(pytestconfig: pytest.Config) -> Callable[[str], Path]:
    """The ``shared_file(relpath)`` helper of ``tests/conftest.py`` (skips when the data is absent).

    Taken from the registered conftest plugin rather than ``import conftest``, which is ambiguous when
    several test folders have a conftest.py.
    """
    root = Path(__file__).resolve().parents[1] / "conftest.py"
    for plugin in pytestconfig.pluginmanager.get_plugins():
        file = getattr(plugin, "__file__", None)
        if file and Path(file).resolve() == root:
            return plugin.shared_file
    raise RuntimeError(f"{root} is not loaded as a conftest")


@pytest.fixture(scope="session")
def make_video(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``make_video(name, n, height=48, width=64, fps=30, **writer_kwargs)`` → path (cached per name).

    Frame ``i`` shows `counter_frame(i)`, so `read_counter` tells which frame was decoded.
    """
    root = tmp_path_factory.mktemp("videos")
    made: dict[str, Path] = {}

    def make(name: str, n: int, height: int = 48, width: int = 64, fps: float = 30, **kwargs: Any) -> Path:
        if name not in made:
            frames = (counter_frame(i, height, width) for i in range(n))
            made[name] = write_video(root / name, frames, fps, **kwargs)
        return made[name]

    return make
