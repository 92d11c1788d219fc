"""The ``.npy`` header, read and written by hand (no ``np.load``), for 0-d object arrays.

Layout: magic ``\\x93NUMPY``, major and minor version bytes, header length (``<H`` for version 1,
``<I`` for 2 and 3), then a Python-literal dict ``{'descr', 'fortran_order', 'shape'}`` padded with
spaces and a newline so that the data starts on a 64-byte boundary (numpy's ``ARRAY_ALIGN``).
"""

from __future__ import annotations

import ast
import struct
from dataclasses import dataclass

MAGIC = b"\x93NUMPY"
ARRAY_ALIGN = 64
MAX_HEADER_SIZE = 10_000  # numpy's default limit for a header it will parse
# The most bytes a header we accept takes (magic, version, a 4-byte length, the text): reading this
# much of a file is enough to parse its header.
MAX_HEADER_BYTES = len(MAGIC) + 2 + 4 + MAX_HEADER_SIZE


class NpyHeaderError(ValueError):
    """The bytes do not start with a valid ``.npy`` header."""


@dataclass(frozen=True)
class NpyHeader:
    """A parsed header: format version, the header fields, and where the data starts (bytes)."""

    version: tuple[int, int]
    descr: str
    fortran_order: bool
    shape: tuple[int, ...]
    data_offset: int


def parse_npy_header(data: bytes) -> NpyHeader:
    """Parse the header at the start of ``data`` (the whole file or at least its header)."""
    if len(data) < len(MAGIC) + 2 or not data.startswith(MAGIC):
        raise NpyHeaderError("not a .npy file (no \\x93NUMPY magic)")
    major, minor = data[6], data[7]
    if (major, minor) == (1, 0):
        fmt, encoding = "<H", "latin1"
    elif (major, minor) in ((2, 0), (3, 0)):
        fmt, encoding = "<I", "latin1" if major == 2 else "utf8"
    else:
        raise NpyHeaderError(f"unsupported .npy format version {major}.{minor}")
    start = 8 + struct.calcsize(fmt)
    if len(data) < start:
        raise NpyHeaderError("truncated .npy header")
    (length,) = struct.unpack(fmt, data[8:start])
    if length > MAX_HEADER_SIZE:
        raise NpyHeaderError(f".npy header of {length} bytes is larger than the {MAX_HEADER_SIZE} allowed")
    end = start + length
    if len(data) < end:
        raise NpyHeaderError("truncated .npy header")
    try:
        text = data[start:end].decode(encoding)
        header = ast.literal_eval(text)
    except (UnicodeDecodeError, ValueError, SyntaxError, MemoryError, RecursionError) as err:
        raise NpyHeaderError(f"unreadable .npy header ({type(err).__name__})") from None
    if not isinstance(header, dict) or set(header) != {"descr", "fortran_order", "shape"}:
        raise NpyHeaderError(f"malformed .npy header {text.strip()!r}")
    descr, fortran_order, shape = header["descr"], header["fortran_order"], header["shape"]
    if (
        not isinstance(fortran_order, bool)
        or not isinstance(shape, tuple)
        or not all(isinstance(n, int) and n >= 0 for n in shape)
    ):
        raise NpyHeaderError(f"malformed .npy header {text.strip()!r}")
    return NpyHeader((major, minor), str(descr), fortran_order, shape, end)


def object_scalar_header() -> bytes:
    """The version 1.0 header numpy writes for a 0-d object array (128 bytes)."""
    text = "{'descr': '|O', 'fortran_order': False, 'shape': (), }"
    # numpy (format.py `_wrap_header`): pad with spaces, end with '\n', total a multiple of 64.
    length = len(text) + 1
    pad = ARRAY_ALIGN - ((len(MAGIC) + 2 + 2 + length) % ARRAY_ALIGN)
    return (
        MAGIC + bytes([1, 0]) + struct.pack("<H", length + pad) + (text + " " * pad + "\n").encode("latin1")
    )
