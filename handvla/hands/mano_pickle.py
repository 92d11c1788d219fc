"""The official MANO model pickle (``MANO_RIGHT.pkl``) without chumpy: a restricted reader and a writer.

The released file is a Python-2 pickle (protocol 2; read with ``encoding='latin1'``) of a dict whose
values are numpy arrays, Python-2 strings, a ``scipy.sparse`` CSC matrix (``J_regressor``, pickled under
SciPy's old module name ``scipy.sparse.csc``) and chumpy objects (``shapedirs`` is a
``chumpy.reordering.Select`` over a ``chumpy.ch.Ch``). Those objects pickle as follows (chumpy 0.70
``ch.py`` / ``reordering.py``; SciPy keeps no custom pickling for sparse matrices):

* ``chumpy.ch.Ch``: ``NEWOBJ`` of the class with no arguments, then ``BUILD`` with
  ``Ch.__getstate__()`` = the instance ``__dict__`` minus ``_parents`` and ``_cache``. Its value is the
  array under ``'x'``; the rest is bookkeeping (``_dirty_vars`` is a ``set``, pickled as a
  ``__builtin__.set`` call).
* ``chumpy.reordering.Select``: the same, with ``'a'`` (a ``Ch``), ``'idxs'`` (int array) and
  ``'preferred_shape'`` (tuple) in its state; chumpy evaluates it as
  ``a.ravel()[idxs].reshape(preferred_shape)``.
* ``scipy.sparse.csc.csc_matrix``: ``NEWOBJ`` then ``BUILD`` with the instance ``__dict__``:
  ``_shape``, ``data``, ``indices``, ``indptr`` (and ``maxprint``, ``format``).

`read_mano_pickle` admits exactly these globals, plus numpy's array / dtype reconstructors and ``set``;
chumpy and scipy objects are replaced by stand-ins that only record their state, and are then evaluated
to plain numpy arrays (the sparse matrix to a dense one). Any other global is refused before anything
runs (`handvla.safe_pickle.UnsafePickleError`, naming the file). `write_mano_pickle` writes a dict of
the same structure, byte-level Python-2 style (``BINSTRING`` strings, ``numpy.core.multiarray`` names),
so the reader can be tested on a file shaped like the real one without chumpy or MANO data.
"""

from __future__ import annotations

import builtins
import io
import pickle
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from handvla.safe_pickle import NUMPY_GLOBALS, RestrictedUnpickler, UnsafePickleError

# ------------------------------------------------------------------------------------------------
# Reading


class _PickledStandIn:
    """Stands in for a chumpy or scipy object during unpickling: records the state, runs nothing."""

    kind: ClassVar[str] = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> _PickledStandIn:
        obj = object.__new__(cls)
        obj.state = None
        return obj

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _ChStandIn(_PickledStandIn):
    kind = "chumpy.ch.Ch"


class _SelectStandIn(_PickledStandIn):
    kind = "chumpy.reordering.Select"


class _CscStandIn(_PickledStandIn):
    kind = "scipy.sparse.csc_matrix"


def _reconstructor(cls: type, base: type, state: Any) -> _PickledStandIn:
    """``copy_reg._reconstructor`` (protocol 0/1 objects), restricted to the stand-ins."""
    if not (isinstance(cls, type) and issubclass(cls, _PickledStandIn)) or base is not object:
        raise UnsafePickleError(f"copy_reg._reconstructor called on {cls!r} / {base!r}")
    return cls.__new__(cls)


def _mano_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = dict(NUMPY_GLOBALS)
    allowed[("chumpy.ch", "Ch")] = _ChStandIn
    allowed[("chumpy", "Ch")] = _ChStandIn
    allowed[("chumpy.reordering", "Select")] = _SelectStandIn
    for module in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse"):
        allowed[(module, "csc_matrix")] = _CscStandIn
    for module in ("__builtin__", "builtins"):
        allowed[(module, "set")] = builtins.set
    for module in ("copy_reg", "copyreg"):
        allowed[(module, "_reconstructor")] = _reconstructor
    return allowed


MANO_PICKLE_GLOBALS = _mano_globals()


_MAX_DENSE_ENTRIES = 10**8  # MANO's regressor has 16 x 778


def _csc_to_dense(state: Any, where: str) -> np.ndarray:
    if not isinstance(state, dict):
        raise ValueError(f"{where}: csc_matrix state is a {type(state).__name__}, not a dict")
    shape = state.get("_shape", state.get("shape"))
    try:
        data = np.asarray(state["data"])
        indices = np.asarray(state["indices"], dtype=np.int64)
        indptr = np.asarray(state["indptr"], dtype=np.int64)
        n_rows, n_cols = (int(s) for s in shape)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{where}: malformed csc_matrix state ({err})") from None
    if n_rows * n_cols > _MAX_DENSE_ENTRIES:
        raise ValueError(f"{where}: csc_matrix of shape {(n_rows, n_cols)} is too large to densify")
    if state.get("format", "csc") != "csc":
        raise ValueError(f"{where}: sparse format {state.get('format')!r}, expected 'csc'")
    nnz = int(indptr[-1]) if indptr.size else 0
    if (
        indptr.shape != (n_cols + 1,)
        or data.shape != (nnz,)
        or indices.shape != (nnz,)
        or np.any(np.diff(indptr) < 0)
        or (nnz and (indices.min() < 0 or indices.max() >= n_rows))
    ):
        raise ValueError(f"{where}: inconsistent csc_matrix arrays")
    dense = np.zeros((n_rows, n_cols), dtype=data.dtype)
    cols = np.repeat(np.arange(n_cols), np.diff(indptr))
    np.add.at(dense, (indices, cols), data)  # duplicates add up, as in scipy
    return dense


def _evaluate(value: Any, where: str) -> Any:
    """A stand-in as the numpy array chumpy / scipy would compute; any other value unchanged."""
    if isinstance(value, _ChStandIn):
        if not isinstance(value.state, dict) or "x" not in value.state:
            raise ValueError(f"{where}: chumpy Ch without an 'x' array")
        return np.asarray(_evaluate(value.state["x"], where))
    if isinstance(value, _SelectStandIn):
        state = value.state
        if not isinstance(state, dict) or "a" not in state or "idxs" not in state:
            raise ValueError(f"{where}: chumpy Select without 'a' / 'idxs'")
        flat = np.asarray(_evaluate(state["a"], where)).ravel()
        selected = flat[np.asarray(state["idxs"], dtype=np.int64)].copy()
        if "preferred_shape" in state:
            selected = selected.reshape(tuple(int(s) for s in state["preferred_shape"]))
        return selected
    if isinstance(value, _CscStandIn):
        return _csc_to_dense(value.state, where)
    return value


def read_mano_pickle(path: str | Path) -> dict[str, Any]:
    """Read a MANO model pickle without chumpy; returns ``{key: value}`` with plain numpy arrays.

    chumpy objects become arrays (``Ch`` -> its ``x``; ``Select`` -> ``a.ravel()[idxs]`` reshaped),
    the CSC ``J_regressor`` becomes a dense array, strings stay strings. Raises
    `handvla.safe_pickle.UnsafePickleError` for any other global (nothing from the file runs) and
    ``ValueError`` for a file that is not a MANO dict; both name ``path``.
    """
    path = Path(path)
    data = path.read_bytes()
    try:
        loaded = RestrictedUnpickler(
            io.BytesIO(data), MANO_PICKLE_GLOBALS, str(path), encoding="latin1"
        ).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError, IndexError) as err:
        raise ValueError(f"{path}: not a readable MANO model pickle ({type(err).__name__}: {err})") from None
    if not isinstance(loaded, dict):
        raise ValueError(f"{path}: holds a {type(loaded).__name__}, not a MANO model dict")
    return {str(key): _evaluate(value, f"{path}[{key!r}]") for key, value in loaded.items()}


# ------------------------------------------------------------------------------------------------
# Writing


@dataclass(frozen=True)
class ChumpyArray:
    """What is written as a ``chumpy.ch.Ch`` holding ``x``."""

    x: np.ndarray


@dataclass(frozen=True)
class ChumpySelect:
    """What is written as a ``chumpy.reordering.Select``; its value is
    ``a.x.ravel()[idxs].reshape(preferred_shape)``."""

    a: ChumpyArray
    idxs: np.ndarray
    preferred_shape: tuple[int, ...]


@dataclass(frozen=True)
class CscMatrix:
    """What is written as a ``scipy.sparse.csc.csc_matrix`` (``data``, ``indices``, ``indptr``, ``shape``)."""

    data: np.ndarray
    indices: np.ndarray
    indptr: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def from_dense(cls, dense: np.ndarray) -> CscMatrix:
        """The CSC form of a dense ``(rows, cols)`` array (column-major, sorted row indices)."""
        dense = np.asarray(dense)
        rows, cols = np.nonzero(dense.T)  # column-major scan: (col, row) pairs sorted by column
        indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=dense.shape[1]))])
        return cls(
            data=dense.T[rows, cols].copy(),
            indices=cols.astype(np.int32),
            indptr=indptr.astype(np.int32),
            shape=(int(dense.shape[0]), int(dense.shape[1])),
        )


def _chumpy_bookkeeping() -> dict[str, Any]:
    # The rest of a fresh Ch's __getstate__() (chumpy 0.70, DEBUG off).
    return {
        "_dirty_vars": set(),
        "_itr": None,
        "_make_dense": False,
        "_make_sparse": False,
        "_depends_on_deps": {},
    }


class _Py2PickleWriter:
    """Emits protocol-2 opcodes as Python 2's cPickle wrote them for MANO's value types."""

    def __init__(self) -> None:
        self.out = io.BytesIO()

    def dump(self, obj: Any) -> bytes:
        self.out.write(pickle.PROTO + b"\x02")
        self.save(obj)
        self.out.write(pickle.STOP)
        return self.out.getvalue()

    def write_global(self, module: str, name: str) -> None:
        self.out.write(pickle.GLOBAL + f"{module}\n{name}\n".encode("ascii"))

    def save(self, obj: Any) -> None:
        w = self.out.write
        if obj is None:
            w(pickle.NONE)
        elif obj is True or obj is False or isinstance(obj, np.bool_):
            w(pickle.NEWTRUE if obj else pickle.NEWFALSE)
        elif isinstance(obj, int | np.integer):
            self.save_int(int(obj))
        elif isinstance(obj, float | np.floating):
            w(pickle.BINFLOAT + struct.pack(">d", float(obj)))
        elif isinstance(obj, str):
            self.save_py2_str(obj)
        elif isinstance(obj, bytes):
            self.save_py2_bytes(obj)
        elif isinstance(obj, tuple):
            self.save_tuple(obj)
        elif isinstance(obj, list):
            w(pickle.EMPTY_LIST)
            if obj:
                w(pickle.MARK)
                for item in obj:
                    self.save(item)
                w(pickle.APPENDS)
        elif isinstance(obj, set):
            self.write_global("__builtin__", "set")
            self.save_tuple((sorted(obj, key=repr),))
            w(pickle.REDUCE)
        elif isinstance(obj, dict):
            w(pickle.EMPTY_DICT)
            if obj:
                w(pickle.MARK)
                for key, value in obj.items():
                    self.save(key)
                    self.save(value)
                w(pickle.SETITEMS)
        elif isinstance(obj, np.ndarray):
            self.save_ndarray(obj)
        elif isinstance(obj, ChumpyArray):
            self.save_object("chumpy.ch", "Ch", {"x": np.asarray(obj.x), **_chumpy_bookkeeping()})
        elif isinstance(obj, ChumpySelect):
            state = {"a": obj.a, "idxs": np.asarray(obj.idxs), "preferred_shape": tuple(obj.preferred_shape)}
            self.save_object("chumpy.reordering", "Select", {**state, **_chumpy_bookkeeping()})
        elif isinstance(obj, CscMatrix):
            state = {
                "_shape": tuple(obj.shape),
                "maxprint": 50,
                "format": "csc",
                "data": np.asarray(obj.data),
                "indices": np.asarray(obj.indices),
                "indptr": np.asarray(obj.indptr),
            }
            self.save_object("scipy.sparse.csc", "csc_matrix", state)
        else:
            raise TypeError(f"cannot write a {type(obj).__name__} into a MANO-style pickle")

    def save_int(self, value: int) -> None:
        w = self.out.write
        if 0 <= value < 256:
            w(pickle.BININT1 + struct.pack("<B", value))
        elif 0 <= value < 65536:
            w(pickle.BININT2 + struct.pack("<H", value))
        elif -(2**31) <= value < 2**31:
            w(pickle.BININT + struct.pack("<i", value))
        else:
            raw = value.to_bytes((value.bit_length() + 8) // 8, "little", signed=True)
            w(pickle.LONG1 + struct.pack("<B", len(raw)) + raw)

    def save_py2_bytes(self, raw: bytes) -> None:
        if len(raw) < 256:
            self.out.write(pickle.SHORT_BINSTRING + struct.pack("<B", len(raw)) + raw)
        else:
            self.out.write(pickle.BINSTRING + struct.pack("<i", len(raw)) + raw)

    def save_py2_str(self, text: str) -> None:
        try:
            self.save_py2_bytes(text.encode("ascii"))  # a Python-2 ``str``
        except UnicodeEncodeError:
            raw = text.encode("utf-8")
            self.out.write(pickle.BINUNICODE + struct.pack("<I", len(raw)) + raw)

    def save_tuple(self, items: tuple[Any, ...]) -> None:
        w = self.out.write
        if not items:
            w(pickle.EMPTY_TUPLE)
            return
        if len(items) > 3:
            w(pickle.MARK)
        for item in items:
            self.save(item)
        w({1: pickle.TUPLE1, 2: pickle.TUPLE2, 3: pickle.TUPLE3}.get(len(items), pickle.TUPLE))

    def save_dtype(self, dtype: np.dtype) -> None:
        if dtype.kind not in "biuf" or dtype.fields is not None:
            raise TypeError(f"cannot write arrays of dtype {dtype} into a MANO-style pickle")
        self.write_global("numpy", "dtype")
        self.save_tuple((f"{dtype.kind}{dtype.itemsize}", 0, 1))
        self.out.write(pickle.REDUCE)
        byteorder = "|" if dtype.itemsize == 1 else "<"
        self.save_tuple((3, byteorder, None, None, None, -1, -1, 0))
        self.out.write(pickle.BUILD)

    def save_ndarray(self, array: np.ndarray) -> None:
        array = np.ascontiguousarray(array)
        dtype = array.dtype.newbyteorder("<") if array.dtype.itemsize > 1 else array.dtype
        self.write_global("numpy.core.multiarray", "_reconstruct")
        self.write_global("numpy", "ndarray")
        self.save_tuple((0,))
        self.save_py2_bytes(b"b")
        self.out.write(pickle.TUPLE3 + pickle.REDUCE)
        self.out.write(pickle.MARK)
        self.save_int(1)
        self.save_tuple(tuple(int(s) for s in array.shape))
        self.save_dtype(dtype)
        self.out.write(pickle.NEWFALSE)  # not Fortran-ordered
        self.save_py2_bytes(array.astype(dtype, copy=False).tobytes())
        self.out.write(pickle.TUPLE + pickle.BUILD)

    def save_object(self, module: str, name: str, state: dict[str, Any]) -> None:
        self.write_global(module, name)
        self.out.write(pickle.EMPTY_TUPLE + pickle.NEWOBJ)
        self.save(state)
        self.out.write(pickle.BUILD)


def mano_pickle_bytes(values: Mapping[str, Any]) -> bytes:
    """The bytes of a Python-2-style protocol-2 pickle of ``values`` (see `write_mano_pickle`)."""
    return _Py2PickleWriter().dump(dict(values))


def write_mano_pickle(path: str | Path, values: Mapping[str, Any]) -> Path:
    """Write ``values`` as a pickle structured like the official ``MANO_RIGHT.pkl``.

    Values may be numpy arrays (numeric), ``str``, ``int``, ``float``, ``bool``, ``None``, tuples,
    lists, dicts, sets, and the stand-ins `ChumpyArray`, `ChumpySelect` and `CscMatrix`, written as
    ``chumpy.ch.Ch``, ``chumpy.reordering.Select`` and ``scipy.sparse.csc.csc_matrix`` objects.
    Strings are Python-2 ``str`` (``BINSTRING``) and arrays use the ``numpy.core.multiarray`` names.
    """
    path = Path(path)
    path.write_bytes(mano_pickle_bytes(values))
    return path
