"""Validation of episode files: structure (`Episode` construction) and cross-field consistency."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from handvla.episodes.consistency import ConsistencyTolerances, consistency_problems
from handvla.episodes.errors import EpisodeFileError
from handvla.episodes.npy_io import read_episode


@dataclass(frozen=True)
class FileCheck:
    """The outcome for one path: valid when ``problems`` is empty."""

    path: Path
    problems: list[str] = field(default_factory=list)

    @property
    def valid(self) -> bool:
        """No problem found."""
        return not self.problems


def find_episode_files(paths: Iterable[str | Path]) -> list[FileCheck | Path]:
    """Each path as itself (a file) or the ``*.npy`` files under it (a directory, recursively,
    sorted); a missing path or a directory without episodes becomes a failed `FileCheck`."""
    out: list[FileCheck | Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            files = sorted(p for p in path.rglob("*.npy") if p.is_file())
            out.extend(files or [FileCheck(path, ["no .npy files in this directory"])])
        elif path.exists():
            out.append(path)
        else:
            out.append(FileCheck(path, ["no such file or directory"]))
    return out


def check_episode_file(
    path: str | Path, consistency: bool = True, tolerances: ConsistencyTolerances | None = None
) -> FileCheck:
    """Read and validate one episode file (and check its consistency unless told not to)."""
    path = Path(path)
    try:
        episode = read_episode(path)
    except EpisodeFileError as err:
        return FileCheck(path, [err.reason])
    return FileCheck(path, consistency_problems(episode, tolerances) if consistency else [])


def validate_paths(
    paths: Iterable[str | Path], consistency: bool = True, tolerances: ConsistencyTolerances | None = None
) -> list[FileCheck]:
    """`check_episode_file` for every episode file of ``paths`` (files or directories)."""
    return [
        item if isinstance(item, FileCheck) else check_episode_file(item, consistency, tolerances)
        for item in find_episode_files(paths)
    ]
