"""Round trip with the real ``openpi-client`` package against a running ``handvla serve``.

openpi-client needs numpy < 2, so this runs in a side venv, not in the project's::

    python3.11 -m venv /tmp/oc && /tmp/oc/bin/pip install openpi-client
    handvla model init --config tiny --out /tmp/tiny
    handvla serve --model /tmp/tiny --port 8765 --token T &
    /tmp/oc/bin/python tests/compat/openpi_client_roundtrip.py --port 8765 --api-key T

Exits 0 when the metadata frame, a human and a malformed request behave as documented.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def observation(state_dim: int = 122) -> dict:
    rng = np.random.default_rng(0)
    return {
        "image": rng.integers(0, 255, (224, 298, 3), dtype=np.uint8),
        "instruction": "Left hand: None. Right hand: Pick up the cup.",
        "state": np.zeros(state_dim, np.float32),
        "state_mask": np.array([False, True]),
        "fov": np.array([1.18, 0.92], np.float32),
        "samples": 2,
    }


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the server")
    args = parser.parse_args()

    deadline = time.monotonic() + args.wait
    while True:
        try:
            policy = WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    meta = policy.get_server_metadata()
    assert meta["protocol"] == "openpi-websocket-msgpack-numpy", meta
    assert {"image", "instruction", "state", "state_mask", "fov"} <= set(meta["observation"]), meta
    reply = policy.infer(observation())
    actions = reply["actions"]
    assert actions.shape == (2, 16, 102) and actions.dtype == np.float32, (actions.shape, actions.dtype)
    assert np.isfinite(actions).all()
    assert "infer_ms" in reply["policy_timing"]
    try:
        policy.infer({"image": np.zeros((2, 2), np.uint8)})
    except RuntimeError as err:  # openpi clients raise on the server's text error frame
        assert "error" in str(err), err
    else:
        raise AssertionError("a malformed request was not refused")
    again = policy.infer(observation())  # the same connection keeps serving
    assert again["actions"].shape == (2, 16, 102)
    print(
        f"openpi-client round trip OK: actions {actions.shape} {actions.dtype}, "
        f"infer {reply['policy_timing']['infer_ms']:.1f} ms, numpy {np.__version__}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
