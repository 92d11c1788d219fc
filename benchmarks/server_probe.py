"""Hostile-request probe of the policy server (`handvla serve`): response times and the server's RSS.

Creates a tiny model (``handvla model init --config tiny``), starts ``handvla serve`` on it as a
separate process on 127.0.0.1 (so that its memory is its own), and sends, each on a fresh connection:
a normal request; images of shape (1, 8192, 3), (1, 4000, 3) and (20, 2000, 3) (the model resizes
the short side to 224 px); 16 MiB of empty msgpack maps in one array, and 15 M of them nested in
arrays of 1024; msgpack nested 20 deep; a 20 MiB and a 70 MiB message; then ``--max-connections``
idle connections (the next handshake should be refused) and how long until a slot is free again;
then a normal request. For each probe it prints the time to the reply (or to the close), what the
reply said, and the server's peak RSS during the probe (``/proc/PID/status`` VmRSS sampled every
20 ms); at the end the server's peak RSS over the whole run (VmHWM).

To probe another checkout (e.g. the code before a change), put it first on the path:
``PYTHONPATH=/tmp/old .venv/bin/python benchmarks/server_probe.py --idle-timeout 0`` (0: do not pass
``--idle-timeout`` to a server that has no such option).

Usage: ``.venv/bin/python benchmarks/server_probe.py [--idle-timeout 2] [--max-connections 64]``
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from handvla.inference.wire import packb, unpackb

MIB = 1 << 20
HANDVLA = str(Path(sys.executable).with_name("handvla"))


def observation(image: np.ndarray | None = None) -> dict:
    rng = np.random.default_rng(0)
    return {
        "image": rng.integers(0, 255, (224, 298, 3), dtype=np.uint8) if image is None else image,
        "instruction": "Left hand: None. Right hand: Pick up the cup.",
        "state": np.zeros(122, np.float32),
        "state_mask": np.array([False, True]),
        "fov": np.array([1.18, 0.92], np.float32),
    }


def nested(depth: int) -> list:
    obj: list = []
    for _ in range(depth):
        obj = [obj]
    return obj


def probes() -> list[tuple[str, Callable[[], bytes]]]:
    """(name, payload factory): built lazily, one at a time, so the probe itself stays small."""
    flat_maps = 16 * MIB - 5
    return [
        ("normal request", lambda: packb(observation())),
        ("image (1, 8192, 3)", lambda: packb(observation(np.zeros((1, 8192, 3), np.uint8)))),
        ("image (1, 4000, 3)", lambda: packb(observation(np.zeros((1, 4000, 3), np.uint8)))),
        ("image (20, 2000, 3)", lambda: packb(observation(np.zeros((20, 2000, 3), np.uint8)))),
        ("16 MiB of empty maps, flat", lambda: b"\xdd" + flat_maps.to_bytes(4, "big") + b"\x80" * flat_maps),
        ("15 MiB of empty maps, nested", lambda: msgpack.packb([[[{}] * 1024] * 1024] * 15)),
        ("msgpack nested 20 deep", lambda: msgpack.packb({"image": nested(20)})),
        ("20 MiB message", lambda: b"\0" * (20 * MIB)),
        ("70 MiB message", lambda: b"\0" * (70 * MIB)),
    ]


class RssSampler:
    """Samples a process's VmRSS (MiB) every 20 ms; `peak` since the last `reset`."""

    def __init__(self, pid: int):
        self.status = Path(f"/proc/{pid}/status")
        self.peak = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def field(self, name: str) -> float:
        for line in self.status.read_text().splitlines():
            if line.startswith(name + ":"):
                return int(line.split()[1]) / 1024
        return 0.0

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            with contextlib.suppress(OSError):
                self.peak = max(self.peak, self.field("VmRSS"))

    def reset(self) -> None:
        self.peak = self.field("VmRSS")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def open_client(port: int) -> Iterator[ClientConnection]:
    with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30) as ws:
        unpackb(ws.recv(timeout=30))  # the metadata frame
        yield ws


def ask(port: int, payload: bytes, timeout: float) -> tuple[float, str]:
    """Seconds to the reply and a short description of it."""
    with open_client(port) as ws:
        start = time.perf_counter()
        try:
            ws.send(payload)
            reply = ws.recv(timeout=timeout)
        except ConnectionClosed as err:
            return time.perf_counter() - start, f"connection closed ({err.rcvd.code if err.rcvd else '?'})"
        except TimeoutError:
            return time.perf_counter() - start, f"no reply within {timeout:g} s"
        elapsed = time.perf_counter() - start
    if isinstance(reply, str):
        return elapsed, reply[:90]
    return elapsed, f"actions {tuple(unpackb(reply)['actions'].shape)}"


def idle_probe(port: int, count: int, wait: float) -> tuple[str, str]:
    """Open ``count`` idle connections; whether one more is refused, and when the slots are free."""
    with contextlib.ExitStack() as stack:
        for _ in range(count):
            stack.enter_context(open_client(port))
        try:
            stack.enter_context(open_client(port))
            refused = f"connection {count + 1} accepted"
        except InvalidStatus as err:
            refused = f"connection {count + 1} refused: HTTP {err.response.status_code}"
        start = time.perf_counter()
        while time.perf_counter() - start < wait:
            try:
                with open_client(port):
                    return refused, f"a slot was free again after {time.perf_counter() - start:.1f} s"
            except InvalidStatus:
                time.sleep(0.5)
        return refused, f"all slots still taken after {wait:g} s"


@contextlib.contextmanager
def server(model: Path, port: int, args: argparse.Namespace) -> Iterator[subprocess.Popen]:
    cmd = [HANDVLA, "serve", "--model", str(model), "--port", str(port), "--ddim-steps", "2"]
    cmd += ["--max-connections", str(args.max_connections)]
    if args.idle_timeout > 0:
        cmd += ["--idle-timeout", str(args.idle_timeout)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                    break
            except OSError:
                if proc.poll() is not None:
                    raise RuntimeError(f"the server exited with {proc.returncode}") from None
                time.sleep(0.1)
        yield proc
    finally:
        proc.terminate()
        proc.wait(30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--idle-timeout", type=float, default=2.0, help="passed to the server (0: not passed)"
    )
    parser.add_argument("--max-connections", type=int, default=64)
    parser.add_argument("--idle-wait", type=float, default=15.0, help="seconds to wait for free slots")
    parser.add_argument("--reply-timeout", type=float, default=120.0, help="seconds to wait for a reply")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "tiny"
        subprocess.run([HANDVLA, "model", "init", "--config", "tiny", "--out", str(model)], check=True,
                       stdout=subprocess.DEVNULL)  # fmt: skip
        port = free_port()
        with server(model, port, args) as proc:
            rss = RssSampler(proc.pid)
            start_rss = rss.field("VmRSS")
            print(f"handvla serve (pid {proc.pid}), tiny model, DDIM 2; RSS at start {start_rss:.0f} MiB")
            print(f"{'probe':<30} {'seconds':>8} {'peak RSS MiB':>12}  reply")
            for name, payload in [*probes(), probes()[0]]:
                rss.reset()
                elapsed, what = ask(port, payload(), args.reply_timeout)
                time.sleep(0.1)  # let the sampler see the aftermath
                print(f"{name:<30} {elapsed:>8.3f} {rss.peak:>12.0f}  {what}")
            rss.reset()
            refused, freed = idle_probe(port, args.max_connections, args.idle_wait)
            name = f"{args.max_connections} idle connections"
            print(f"{name:<30} {'':>8} {rss.peak:>12.0f}  {refused}; {freed}")
            elapsed, what = ask(port, packb(observation()), args.reply_timeout)
            print(f"{'normal request':<30} {elapsed:>8.3f} {rss.peak:>12.0f}  {what}")
            print(f"server peak RSS over the run (VmHWM): {rss.field('VmHWM'):.0f} MiB")
            rss.stop()


if __name__ == "__main__":
    main()
