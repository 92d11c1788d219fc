"""The openpi wire format: msgpack with numpy arrays as maps (msgpack-numpy, openpi's variant).

An array is the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": [..]}``
and a numpy scalar ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}`` (keys are
msgpack binaries). Object, void and complex dtypes are refused both ways, so decoding never runs
code; decoding also checks that the byte count matches the shape and bounds the element count.

Decoding is bounded in what it builds, not only in the bytes it reads: a 1-byte msgpack map decodes to
a ~64-byte Python dict, so 16 MiB of empty maps would become a gigabyte of dicts. Hence at most
``MAX_CONTAINERS`` maps and arrays per message (counted as they are built, so decoding stops at the
first one over), each with at most ``MAX_MAP_LEN`` / ``MAX_ARRAY_LEN`` entries (checked by msgpack on
the header, before it allocates), nested at most ``MAX_DEPTH`` deep, strings of at most
``MAX_STR_BYTES``. An observation or a reply uses a few dozen containers, 3 levels deep.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

MAX_ELEMENTS = 1 << 28
MAX_CONTAINERS = 1024
MAX_MAP_LEN = 64
MAX_ARRAY_LEN = 1024
MAX_DEPTH = 8
MAX_STR_BYTES = 64 << 10
_REFUSED_KINDS = ("O", "V", "c")


class WireError(ValueError):
    """A message that is not valid msgpack-numpy."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise WireError(f"cannot send arrays of dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str) or len(raw) > 16:
        raise WireError("array dtype must be a short numpy dtype string")
    try:
        dtype = np.dtype(raw)
    except TypeError:
        raise WireError(f"unknown array dtype {raw!r}") from None
    if dtype.kind in _REFUSED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"refused array dtype {raw!r}")
    return dtype


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise WireError("array shape must be a list of non-negative integers")
        if len(shape) > 8 or math.prod(shape) > MAX_ELEMENTS:
            raise WireError(f"array shape {list(shape)} is too large")
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
            raise WireError(f"array data does not hold {list(shape)} values of {dtype}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        return _dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def packb(obj: Any) -> bytes:
    """Encode a (nested) dict / list of numbers, strings and numpy arrays."""
    return msgpack.packb(obj, default=_encode)


class _ContainerBudget:
    """msgpack hooks that count the maps and arrays decoded so far and stop at ``MAX_CONTAINERS``."""

    def __init__(self) -> None:
        self.count = 0

    def _spend(self) -> None:
        self.count += 1
        if self.count > MAX_CONTAINERS:
            raise WireError(f"message has more than {MAX_CONTAINERS} maps and arrays")

    def map(self, obj: dict) -> Any:
        self._spend()
        return _decode(obj)

    def list(self, obj: list) -> list:
        self._spend()
        return obj


def _check_depth(obj: Any) -> None:
    """`WireError` when lists / dicts nest deeper than ``MAX_DEPTH`` (decoded arrays are leaves)."""
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            if depth > MAX_DEPTH:
                raise WireError(f"message nests deeper than {MAX_DEPTH} levels")
            children = item.values() if isinstance(item, dict) else item
            stack.extend((child, depth + 1) for child in children)


def unpackb(data: bytes) -> Any:
    """Decode within the bounds of the module doc; `WireError` for anything that is not valid
    msgpack-numpy or exceeds them."""
    budget = _ContainerBudget()
    try:
        obj = msgpack.unpackb(
            data,
            object_hook=budget.map,
            list_hook=budget.list,
            strict_map_key=False,
            max_map_len=MAX_MAP_LEN,
            max_array_len=MAX_ARRAY_LEN,
            max_str_len=MAX_STR_BYTES,
            max_ext_len=0,
        )
    except WireError:
        raise
    except Exception as err:  # malformed msgpack of any kind, or a length over the limits
        raise WireError(f"not a msgpack message ({type(err).__name__}: {err})") from None
    _check_depth(obj)
    return obj
