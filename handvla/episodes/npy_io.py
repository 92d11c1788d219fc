"""Episode ``.npy`` files: safe reading and numpy-1-compatible, atomic writing.

A file is a ``.npy`` (any format version) holding a 0-d object array whose item is the episode dict
(spec §3.2), what ``np.save(path, dict)`` writes. We parse the header ourselves and unpickle the
payload admitting only numpy arrays and scalars (`handvla.episodes.pickle_compat`), so reading an
untrusted file never runs its code. We write the format of the official files: ``.npy`` version
1.0, pickle protocol 3, ``numpy.core.multiarray`` names (numpy 1.26 and 2.x both load it with
``np.load(path, allow_pickle=True).item()``).

Every failure raises `EpisodeFileError`, whose message starts with the file's path.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from handvla.episodes.atomic import atomic_write_bytes
from handvla.episodes.errors import EpisodeError, EpisodeFileError
from handvla.episodes.npy_header import NpyHeaderError, object_scalar_header, parse_npy_header
from handvla.episodes.pickle_compat import dumps_object_array, loads_restricted
from handvla.episodes.records import Episode
from handvla.safe_pickle import UnsafePickleError


def _is_object_descr(descr: str) -> bool:
    try:
        return np.dtype(descr).kind == "O"
    except (TypeError, ValueError):
        return False


def decode_episode_bytes(data: bytes, source: str | Path) -> dict[str, Any]:
    """The raw episode dict of the bytes of an episode file; errors name ``source``."""
    try:
        header = parse_npy_header(data)
    except NpyHeaderError as err:
        raise EpisodeFileError(source, str(err)) from None
    if not _is_object_descr(header.descr) or header.shape != ():
        raise EpisodeFileError(
            source,
            f"holds an array of dtype {header.descr!r} and shape {header.shape}, not the 0-d object "
            "array of an episode dict",
        )
    try:
        obj, used = loads_restricted(data[header.data_offset :], str(source))
    except UnsafePickleError as err:
        reason = str(err).removeprefix(f"{source}: ")
        raise EpisodeFileError(source, f"unsafe content: {reason}") from err
    except Exception as err:  # any failure inside the unpickler is a bad file, never a crash
        raise EpisodeFileError(
            source, f"truncated or corrupt pickle payload ({type(err).__name__}: {err})"
        ) from None
    if header.data_offset + used != len(data):
        raise EpisodeFileError(
            source, f"{len(data) - header.data_offset - used} unexpected bytes after the data"
        )
    if not (isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ()):
        raise EpisodeFileError(source, f"payload is a {type(obj).__name__}, not a 0-d object array")
    item = obj.item()
    if not isinstance(item, dict):
        raise EpisodeFileError(source, f"holds a {type(item).__name__}, not an episode dict")
    return item


def encode_episode_dict(data: dict[str, Any]) -> bytes:
    """The bytes of an episode file holding ``data`` (``.npy`` 1.0, pickle protocol 3, numpy 1 names).

    Raises ``pickle.PicklingError`` for values outside numpy arrays / scalars and plain containers.
    """
    return object_scalar_header() + dumps_object_array(data)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise EpisodeFileError(path, "no such file") from None
    except IsADirectoryError:
        raise EpisodeFileError(path, "is a directory, not an episode file") from None
    except OSError as err:
        raise EpisodeFileError(path, f"cannot read ({err.strerror or err})") from None


def read_episode_dict(path: str | Path) -> dict[str, Any]:
    """The raw episode dict of ``path`` (safely unpickled; the record itself is not validated)."""
    path = Path(path)
    return decode_episode_bytes(_read_bytes(path), path)


def read_episode(path: str | Path) -> Episode:
    """The validated `Episode` of ``path``."""
    path = Path(path)
    data = read_episode_dict(path)
    try:
        return Episode.from_dict(data)
    except EpisodeError as err:
        raise EpisodeFileError(path, str(err)) from err


def write_episode_dict(path: str | Path, data: dict[str, Any], validate: bool = True) -> Path:
    """Write a raw episode dict to ``path`` atomically (validated as an `Episode` first unless
    ``validate`` is False); returns the path."""
    path = Path(path)
    if validate:
        try:
            Episode.from_dict(data)
        except EpisodeError as err:
            raise EpisodeFileError(path, f"not written: {err}") from err
    try:
        payload = encode_episode_dict(data)
    except pickle.PicklingError as err:
        raise EpisodeFileError(path, f"not written: {err}") from None
    return atomic_write_bytes(path, payload)


def write_episode(path: str | Path, episode: Episode) -> Path:
    """Write ``episode`` to ``path`` atomically in the official format; returns the path."""
    if not isinstance(episode, Episode):
        raise TypeError(f"expected an Episode, got {type(episode).__name__}")
    return write_episode_dict(path, episode.to_dict(), validate=False)
