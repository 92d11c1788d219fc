"""Strict comparison of raw episode values (dicts, lists, tuples, arrays, scalars, strings).

Two values are equal when they have the same type everywhere (``int`` is not ``np.int64``, a tuple
is not a list), arrays the same dtype, shape and values (NaNs equal), dicts the same keys (order
ignored). Used to check that a round trip is lossless.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def value_differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Human-readable differences between ``a`` and ``b`` (empty when they are equal)."""
    where = path or "<root>"
    if type(a) is not type(b):
        return [f"{where}: type {type(a).__name__} != {type(b).__name__}"]
    if isinstance(a, dict):
        out = []
        for key in a.keys() - b.keys():
            out.append(f"{where}: key {key!r} only in the first")
        for key in b.keys() - a.keys():
            out.append(f"{where}: key {key!r} only in the second")
        for key in a:
            if key in b:
                out.extend(value_differences(a[key], b[key], f"{path}.{key}" if path else str(key)))
        return out
    if isinstance(a, list | tuple):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} != {len(b)}"]
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out.extend(value_differences(x, y, f"{path}[{i}]"))
        return out
    if isinstance(a, np.ndarray | np.generic):
        if a.dtype != b.dtype:
            return [f"{where}: dtype {a.dtype} != {b.dtype}"]
        if np.shape(a) != np.shape(b):
            return [f"{where}: shape {np.shape(a)} != {np.shape(b)}"]
        if a.dtype == object:
            return value_differences(np.asarray(a).tolist(), np.asarray(b).tolist(), path)
        equal_nan = a.dtype.kind in "fc"
        if not np.array_equal(a, b, equal_nan=equal_nan):
            return [f"{where}: values differ"]
        return []
    if isinstance(a, float) and a != a and b != b:  # both NaN
        return []
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def values_equal(a: Any, b: Any) -> bool:
    """Whether `value_differences` finds none."""
    return not value_differences(a, b)
