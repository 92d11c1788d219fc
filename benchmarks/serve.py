"""Round-trip latency, throughput and the server's own overhead of the policy server (`handvla serve`)
on CPU with the tiny model, unbatched and micro-batched.

Starts a `PolicyServer` in-process on 127.0.0.1 (a free port) once per mode (``--max-batch 1``, and
``--max-batch B --batch-wait-ms T``), then 1, 4 and 16 concurrent clients
(`handvla.inference.client.PolicyClient`, each its own connection and thread) send human observations
(224 x 298 image, 1 sample, DDIM 10 steps, CFG 5, each its own seed) over the real socket. Per row:
the p50 / p95 round trip per request, the model call's time as the server measures it (``infer_ms``:
the whole batch's `Predictor.predict_prepared` call), requests/s overall, the mean batch size, and the
server's own time per request beyond the model: its total from the request frame's arrival to the reply
frame (``prev_total_ms`` of the next reply) minus that request's model call. With batching that
overhead includes the time a request waits for its batch to form and for the batch before it.

Usage: ``.venv/bin/python benchmarks/serve.py [--requests 20] [--clients 1 4 16] [--max-batch 16]
[--batch-wait-ms 2]``
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import torch

from handvla.inference.client import PolicyClient
from handvla.inference.limits import DEFAULT_BATCH_WAIT_MS
from handvla.inference.predictor import Predictor
from handvla.inference.server import PolicyServer, ServerConfig
from handvla.model.checkpoints import init_model


def observation(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "image": rng.integers(0, 255, (224, 298, 3), dtype=np.uint8),
        "instruction": "Left hand: None. Right hand: Pick up the cup.",
        "state": np.zeros(122, np.float32),
        "state_mask": np.array([False, True]),
        "fov": np.array([1.18, 0.92], np.float32),
        "seed": seed,
    }


@dataclass
class Row:
    """Per request: ``rtt`` (ms, client side), ``model`` (ms, the batch's model call), ``overhead`` (ms,
    the server's total minus the model call), ``batch`` (size); ``rps`` requests/s overall."""

    rtt: list[float]
    model: list[float]
    overhead: list[float]
    batch: list[int]
    rps: float


def run(port: int, clients: int, requests: int) -> Row:
    def worker(c: int) -> Row:
        row = Row([], [], [], [], 0.0)
        with PolicyClient("127.0.0.1", port) as client:
            prev = client.infer(observation(c))  # warm-up
            for i in range(requests + 1):  # the last one only reports the server total of the one before
                start = time.perf_counter()
                reply = client.infer(observation(1000 * c + i))
                timing, prev_timing = reply["server_timing"], prev["server_timing"]
                if i > 0:
                    row.overhead.append(timing["prev_total_ms"] - prev_timing["infer_ms"])
                if i < requests:
                    row.rtt.append((time.perf_counter() - start) * 1000)
                    row.model.append(timing["infer_ms"])
                    row.batch.append(timing["batch_size"])
                prev = reply
        return row

    start = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(clients) as pool:
        rows = list(pool.map(worker, range(clients)))
    wall = time.perf_counter() - start
    return Row(
        [x for r in rows for x in r.rtt],
        [x for r in rows for x in r.model],
        [x for r in rows for x in r.overhead],
        [x for r in rows for x in r.batch],
        clients * (requests + 2) / wall,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=20, help="timed requests per client")
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--max-batch", type=int, default=16, help="the batched mode's --max-batch")
    parser.add_argument("--batch-wait-ms", type=float, default=DEFAULT_BATCH_WAIT_MS)
    parser.add_argument("--ddim-steps", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        predictor = Predictor.from_pretrained(
            init_model("tiny", os.path.join(tmp, "tiny")), num_ddim_steps=args.ddim_steps
        )
    print(f"tiny model, CPU, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{os.cpu_count()} cores, DDIM {args.ddim_steps}, CFG 5, 1 sample, 1 inference worker")  # fmt: skip
    print(
        f"{'mode':>22} {'clients':>7} {'requests':>8} {'rtt p50':>8} {'rtt p95':>8} {'model p50':>9} "
        f"{'overhead p50':>12} {'overhead p95':>12} {'batch':>5} {'req/s':>6}   (ms)"
    )
    for max_batch in (1, args.max_batch):
        mode = "unbatched" if max_batch == 1 else f"batch {max_batch}, wait {args.batch_wait_ms:g} ms"
        config = ServerConfig(port=0, max_batch=max_batch, batch_wait_ms=args.batch_wait_ms)
        with PolicyServer(predictor, config) as server:
            for clients in args.clients:
                row = run(server.port, clients, args.requests)
                print(
                    f"{mode:>22} {clients:>7} {len(row.rtt):>8} {np.median(row.rtt):>8.1f} "
                    f"{np.percentile(row.rtt, 95):>8.1f} {np.median(row.model):>9.1f} "
                    f"{np.median(row.overhead):>12.2f} {np.percentile(row.overhead, 95):>12.2f} "
                    f"{np.mean(row.batch):>5.1f} {row.rps:>6.1f}"
                )


if __name__ == "__main__":
    main()
