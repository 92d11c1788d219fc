"""Shared test helpers: the real test data in ../shared/data, skipped with a message when absent."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from vlm_server import ChatServer, running_server

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
EXAMPLE_EPISODE = "vitra_example/Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"
EXAMPLE_VIDEO = "vitra_example/03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4"


def shared_file(relpath: str) -> Path:
    """Path of ``../shared/data/<relpath>``; skips the test with a message when it is absent."""
    path = SHARED_DATA / relpath
    if not path.exists():
        pytest.skip(f"test data {path} is absent (it lives in ../shared/data, never in the repo)")
    return path


@pytest.fixture
def example_episode_path() -> Path:
    """The official VITRA example annotation (25 frames, right hand)."""
    return shared_file(EXAMPLE_EPISODE)


@pytest.fixture
def hawor_video_path() -> Path:
    """The HaWoR kitchen video (121 frames at 30 fps, 1920x1080, moving camera)."""
    return shared_file("hawor_kitchen/video_0.mp4")


@pytest.fixture
def vlm_server() -> Iterator[ChatServer]:
    """A real chat-completions server on 127.0.0.1 (see ``tests/vlm_server.py``)."""
    with running_server() as srv:
        yield srv
