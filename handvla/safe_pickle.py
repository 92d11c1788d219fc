"""What pickles from outside may name, and the error for what they may not.

`NUMPY_GLOBALS` is the allow-list of numpy's array and scalar reconstructors under both the numpy 1
``numpy.core`` and the numpy 2 ``numpy._core`` names: the globals `handvla.bounded_unpickle` admits
in every format, and the only ones the episode writer (`handvla.episodes.pickle_compat`) may emit. An
allow-list alone does not make a pickle safe to read (numpy's ``__setstate__`` trusts its input, the C
unpickler's memo and hashing are unbounded), so pickles from outside are read by
`handvla.bounded_unpickle`, never by `pickle.Unpickler`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]

AllowList = Mapping[tuple[str, str], Callable[..., Any] | type]


class UnsafePickleError(ValueError):
    """A pickle asked for something its format does not admit (a global, an opcode, a state)."""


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
