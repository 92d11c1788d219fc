"""Keep third-party native logging (MediaPipe, LiteRT / TFLite, XNNPACK, absl / glog) off the terminal.

MediaPipe's C++ graph and the LiteRT runtime under it write their ``INFO:`` / ``WARNING:`` lines and
glog-style ``W0000 ...`` lines straight to file descriptor 2, so neither Python's ``logging`` nor
``sys.stderr`` sees them. The installed mediapipe also ignores ``GLOG_minloglevel``,
``TF_CPP_MIN_LOG_LEVEL`` and absl's flags for these lines (checked: the same lines with any of them set),
so `quiet_native_logs` redirects fd 2 itself: around each native call (landmarker creation, every
``detect`` and ``close``) fd 2 points at an anonymous temporary file; afterwards fd 2 is restored and
what was written there is read back. Lines at a native log's info or warning level are dropped; every
other line (errors, fatal checks, anything unrecognised, and Python output from other threads during
the call) is written to the real stderr, so nothing else is lost, only delayed to the end of the call.
Progress bars and our own messages are written outside these calls and are not touched.

``--verbose`` on the commands that run MediaPipe calls `show_native_logs`, which sets
``HANDVLA_VERBOSE=1`` in the environment: the redirection is then skipped, in this process and in the
worker processes it starts (they inherit the environment).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from collections.abc import Iterator

VERBOSE_ENV = "HANDVLA_VERBOSE"

# LiteRT / TFLite ("INFO: ...", "WARNING: ..."), absl ("I0000 00:00:... file.cc:81] ...") and glog with
# the year, as COLMAP logs ("I20261217 08:37:25.236935 ... bundle_adjustment.cc:46] ..."); glog may colour
# them (COLMAP's ceres warnings came coloured with fd 2 a file), so a line may begin with ANSI colour codes
# ("\x1b[0;33mW2026...", the previous line's reset "\x1b[m" before it)
_NOISE = re.compile(
    rb"^(?:\x1b\[[0-9;]*m)*(?:(?:INFO|WARNING|VERBOSE\d*|DEBUG): |[IW](?:\d{4}|\d{8}) \d\d:\d\d:\d+\.\d+ )"
)


def show_native_logs() -> None:
    """Let native logging reach the terminal, in this process and in the processes it starts."""
    os.environ[VERBOSE_ENV] = "1"


def native_logs_shown() -> bool:
    """Whether `show_native_logs` (or ``HANDVLA_VERBOSE`` set to anything but ``0`` / empty) is in force."""
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


def drop_native_noise(text: bytes) -> bytes:
    """``text`` without the lines that begin like a native info / warning log line (``_NOISE``)."""
    return b"".join(line for line in text.splitlines(keepends=True) if not _NOISE.match(line))


@contextlib.contextmanager
def quiet_native_logs() -> Iterator[None]:
    """Run the block with fd 2 captured and its native info / warning lines dropped (module docstring);
    a no-op when `native_logs_shown`."""
    if native_logs_shown():
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            kept = memoryview(drop_native_noise(capture.read()))
            while kept:
                kept = kept[os.write(2, kept) :]
