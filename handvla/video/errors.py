"""The one error of the video package: a video file could not be opened, indexed or decoded."""

from __future__ import annotations

from pathlib import Path


class VideoError(ValueError):
    """A video file is missing, unreadable, truncated, or was asked for a frame it does not have.

    ``path`` is the file concerned and ``problem`` says what is wrong; the message is
    ``"{path}: {problem}"``. PyAV / FFmpeg errors are converted to this (their text is kept in
    ``problem``) so that callers never see a deep PyAV traceback.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")
