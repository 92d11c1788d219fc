"""Restricted unpickling: load pickles from outside without running their code.

A pickle names the globals (classes, functions) it needs; `RestrictedUnpickler` resolves only the
names in an explicit allow-list and refuses everything else with `UnsafePickleError`, before any of
it runs. Callers build allow-lists for their format (`NUMPY_GLOBALS` for numpy arrays and scalars
under both the numpy 1 ``numpy.core`` and the numpy 2 ``numpy._core`` names).
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]

AllowList = Mapping[tuple[str, str], Callable[..., Any] | type]


class UnsafePickleError(ValueError):
    """A pickle asked for a global outside the allow-list (or a persistent id)."""


def _numpy_globals() -> dict[tuple[str, str], Callable[..., Any] | type]:
    allowed: dict[tuple[str, str], Callable[..., Any] | type] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(module, "_reconstruct")] = _multiarray._reconstruct
        allowed[(module, "scalar")] = _multiarray.scalar
    return allowed


NUMPY_GLOBALS: AllowList = _numpy_globals()


def refused_global(source: str, module: str, name: str) -> UnsafePickleError:
    """The error for a pickle that names ``module.name``, outside its allow-list."""
    return UnsafePickleError(
        f"{source}: refused to load '{module}.{name}' (not an allowed type; "
        "the file may be malicious or not in the expected format)"
    )


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the globals of ``allowed``; ``source`` names the file in errors."""

    def __init__(self, file: io.BufferedIOBase, allowed: AllowList, source: str, encoding: str = "ASCII"):
        super().__init__(file, encoding=encoding)
        self._allowed = allowed
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise refused_global(self._source, module, name) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refused a pickle persistent id")


def restricted_loads(data: bytes, allowed: AllowList, source: str | Path, encoding: str = "ASCII") -> Any:
    """Unpickle ``data`` admitting only ``allowed`` globals; errors name ``source``."""
    return RestrictedUnpickler(io.BytesIO(data), allowed, str(source), encoding=encoding).load()
