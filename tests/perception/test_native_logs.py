"""Native logging (MediaPipe, LiteRT, glog) stays off stderr unless verbose; other output is kept."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from hand_model import needs_model

from handvla.perception.native_logs import VERBOSE_ENV, drop_native_noise

NATIVE_MARKERS = ("INFO:", "W0000", "landmark_projection_calculator", "XNNPACK", "LiteRT", "InitGoogle")

_FAKE_NATIVE = r"""
import os, sys
from handvla.perception.native_logs import quiet_native_logs
print("before", file=sys.stderr, flush=True)
with quiet_native_logs():
    os.write(2, b"INFO: [environment.cc:36] Creating LiteRT environment with options\n")
    os.write(2, b"W0000 00:00:1797494641.409082   29978 landmark_projection_calculator.cc:81] Using\n")
    os.write(2, b"WARNING: Logging before InitGoogle() is written to STDERR\n")
    os.write(2, b"E0000 00:00:1797494641.409082   29978 graph.cc:12] a real failure\n")
    print("python line", file=sys.stderr)
print("after", file=sys.stderr, flush=True)
"""

_REAL_MEDIAPIPE = r"""
import numpy as np
from handvla.perception.mediapipe_hands import detect_image
rng = np.random.default_rng(0)
image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
print(sorted(detect_image(image)))
"""


def _run(code: str, verbose: bool) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != VERBOSE_ENV}
    if verbose:
        env[VERBOSE_ENV] = "1"
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300, check=True
    )


def test_drop_native_noise_keeps_errors_and_other_lines():
    text = (
        b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n"
        b"WARNING: Read-only tensor #3 has an unaligned buffer\n"
        b"I0000 00:00:1797494641.409082   29978 gl_context.cc:369] GL version\n"
        b"E0000 00:00:1797494641.409082   29978 graph.cc:12] failed\n"
        b"I20261217 08:37:25.236935 140242197441408 bundle_adjustment.cc:46] === Global BA ===\n"
        b"E20261217 08:36:50.778396 140299615452032 bundle_adjustment.cc:51] Need a frame.\n"
        b"progress 50%\n"
        b"INFO without a colon is ours\n"
    )
    assert drop_native_noise(text) == (
        b"E0000 00:00:1797494641.409082   29978 graph.cc:12] failed\n"
        b"E20261217 08:36:50.778396 140299615452032 bundle_adjustment.cc:51] Need a frame.\n"
        b"progress 50%\n"
        b"INFO without a colon is ours\n"
    )
    # glog's colours: a warning in yellow, the reset opening the next line (bytes seen from COLMAP)
    coloured = (
        b"\x1b[0;33mW20261224 17:33:52.781005 140643498453888 levenberg_marquardt_strategy.cc:123] Linear"
        b" solver failure.\n\x1b[m\x1b[0;33mW20261224 17:33:52.781005 1406 lm.cc:123] again\n"
        b"\x1b[mI20261224 17:33:52.793326 140643498453888 timer.cc:90] Elapsed time: 0.001 [minutes]\n"
        b"\x1b[m\x1b[0;31mE20261224 17:33:52.793326 1406 ba.cc:51] a failure\n\x1b[m"
    )
    assert (
        drop_native_noise(coloured)
        == b"\x1b[m\x1b[0;31mE20261224 17:33:52.793326 1406 ba.cc:51] a failure\n\x1b[m"
    )


@pytest.mark.parametrize("verbose", [False, True])
def test_quiet_block_drops_native_lines_only(verbose):
    err = _run(_FAKE_NATIVE, verbose).stderr
    lines = err.splitlines()
    assert lines[0] == "before" and lines[-1] == "after"
    assert "a real failure" in err and "python line" in err
    assert any(m in err for m in NATIVE_MARKERS) == verbose


@needs_model
def test_real_mediapipe_call_prints_no_native_logs():
    quiet = _run(_REAL_MEDIAPIPE, verbose=False)
    assert quiet.stdout.strip() == "[]"
    found = [m for m in NATIVE_MARKERS if m in quiet.stderr]
    assert not found, quiet.stderr
    # the same call with the logs let through does print them: the check above is not vacuous
    loud = _run(_REAL_MEDIAPIPE, verbose=True)
    assert "INFO:" in loud.stderr
