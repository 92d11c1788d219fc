"""Reading a LeRobot v3.0 dataset with pyarrow (rows) and PyAV (frames), without lerobot.

`LeRobotReader(root)` checks ``meta/info.json`` (version, keys), the episode metadata and the tasks on
opening; data files are read when an episode's columns are asked for (and kept while the next episode
comes from the same file). A missing file or column raises `LeRobotFormatError` naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from handvla.data.lerobot.layout import (
    LeRobotFormatError,
    LeRobotInfo,
    column_values,
    read_data_file,
    read_episodes,
    read_info,
    read_tasks,
)


@dataclass(frozen=True)
class VideoRef:
    """Where an episode's frames of one video key are: the file and the episode's start in it (s)."""

    path: Path
    from_timestamp: float


@dataclass(frozen=True)
class EpisodeRef:
    """One row of the episode metadata: ``length`` frames at global indices ``[start, stop)``."""

    index: int
    length: int
    start: int
    stop: int
    tasks: tuple[str, ...]
    data_file: tuple[int, int]
    videos: dict[str, VideoRef]


class LeRobotReader:
    """A LeRobot v3.0 dataset on disk: ``info``, ``tasks`` (by task_index), ``episodes``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.info: LeRobotInfo = read_info(self.root)
        self.tasks: list[str] = read_tasks(self.root)
        table = read_episodes(self.info)
        where = self.root / "meta/episodes"
        cols = {c: table.column(c).to_pylist() for c in table.column_names}
        self.episodes: list[EpisodeRef] = []
        for i in range(table.num_rows):
            videos = {
                key: VideoRef(
                    self.info.video_file(
                        key,
                        int(cols[f"videos/{key}/chunk_index"][i]),
                        int(cols[f"videos/{key}/file_index"][i]),
                    ),
                    float(cols[f"videos/{key}/from_timestamp"][i]),
                )
                for key in self.info.video_keys
            }
            self.episodes.append(
                EpisodeRef(
                    index=int(cols["episode_index"][i]),
                    length=int(cols["length"][i]),
                    start=int(cols["dataset_from_index"][i]),
                    stop=int(cols["dataset_to_index"][i]),
                    tasks=tuple(cols["tasks"][i]) if "tasks" in cols and cols["tasks"][i] is not None else (),
                    data_file=(int(cols["data/chunk_index"][i]), int(cols["data/file_index"][i])),
                    videos=videos,
                )
            )
        for ref in self.episodes:
            if ref.stop - ref.start != ref.length:
                raise LeRobotFormatError(
                    f"{where}: episode {ref.index} has length {ref.length} but frames {ref.start}..{ref.stop}"
                )
        self._table: tuple[tuple[int, int], tuple[str, ...], pa.Table] | None = None

    @property
    def fps(self) -> int:
        return self.info.fps

    @property
    def features(self) -> dict[str, dict]:
        return self.info.features

    def columns(self) -> list[str]:
        """The non-video feature names (the columns of the data files)."""
        return [k for k, f in self.features.items() if f.get("dtype") != "video"]

    def episode_columns(self, position: int, columns: list[str]) -> dict[str, np.ndarray]:
        """Columns ``columns`` (plus the default features) of episode ``self.episodes[position]``, rows in
        frame order: ``(length,)`` or ``(length, d)`` each."""
        ref = self.episodes[position]
        wanted = tuple(dict.fromkeys(columns))
        if self._table is None or self._table[0] != ref.data_file or not set(wanted) <= set(self._table[1]):
            table = read_data_file(self.info, *ref.data_file, list(wanted))
            self._table = (ref.data_file, tuple(table.column_names), table)
        table = self._table[2]
        path = self.info.data_file(*ref.data_file)
        index = column_values(table, "index", path)
        rows = np.nonzero((index >= ref.start) & (index < ref.stop))[0]
        out = {}
        order = np.argsort(index[rows], kind="stable")
        for name in table.column_names:
            out[name] = column_values(table, name, path)[rows][order]
        if len(rows) != ref.length:
            raise LeRobotFormatError(
                f"{path}: episode {ref.index} has {len(rows)} rows, its metadata {ref.length}"
            )
        return out

    def task_texts(self, task_index: np.ndarray) -> list[str]:
        """The task text of every frame of a ``task_index`` column."""
        try:
            return [self.tasks[int(i)] for i in task_index]
        except IndexError:
            raise LeRobotFormatError(
                f"{self.root / 'meta/tasks.parquet'}: a frame names task_index beyond {len(self.tasks) - 1}"
            ) from None

    def video_frame_index(self, position: int, key: str, timestamp: float) -> tuple[Path, int]:
        """The video file of ``key`` holding episode ``position``'s frame at ``timestamp`` (s), and that
        frame's index in the file (frames of a LeRobot video are at ``k / fps``)."""
        if key not in self.episodes[position].videos:
            raise LeRobotFormatError(
                f"{self.root / 'meta/info.json'}: no video feature {key!r} (video features: "
                f"{', '.join(self.info.video_keys) or 'none'})"
            )
        ref = self.episodes[position].videos[key]
        return ref.path, int(round((ref.from_timestamp + float(timestamp)) * self.fps))
