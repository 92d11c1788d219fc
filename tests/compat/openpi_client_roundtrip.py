"""Round trip with the real ``openpi-client`` package against a running ``handvla serve``.

openpi-client needs numpy < 2, so this runs in a side venv, not in the project's::

    python3.11 -m venv /tmp/oc && /tmp/oc/bin/pip install openpi-client
    handvla model init --config tiny --out /tmp/tiny
    handvla serve --model /tmp/tiny --port 8765 --token T &
    /tmp/oc/bin/python tests/compat/openpi_client_roundtrip.py --port 8765 --api-key T

Exits 0 when the metadata frame, a human and a malformed request behave as documented. With
``--openpi-chunks`` (against ``handvla serve --openpi-chunks``) it checks instead that openpi's
``ActionChunkBroker`` replays the served chunk one step at a time.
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


def check_broker(policy: WebsocketClientPolicy) -> None:
    from openpi_client.action_chunk_broker import ActionChunkBroker

    obs = {**observation(), "samples": 1, "seed": 3}
    chunk = policy.infer(obs)["actions"]
    assert chunk.shape == (16, 102), chunk.shape
    broker = ActionChunkBroker(policy, action_horizon=6)
    steps = [broker.infer(obs)["actions"] for _ in range(7)]  # the 7th re-queries the server
    assert all(step.shape == (102,) for step in steps), [step.shape for step in steps]
    np.testing.assert_array_equal(np.stack(steps[:6]), chunk[:6])
    np.testing.assert_array_equal(steps[6], chunk[0])  # same seed: the same new chunk
    print(f"openpi ActionChunkBroker OK: chunk {chunk.shape}, steps {steps[0].shape}")


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the server")
    parser.add_argument("--openpi-chunks", action="store_true", help="the server replies one chunk")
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
    if args.openpi_chunks:
        assert meta["actions"]["shape"] == [16, -1], meta["actions"]
        check_broker(policy)
        return 0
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
