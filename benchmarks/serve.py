"""Round-trip latency and throughput of the policy server (`handvla serve`) on CPU with the tiny model.

Starts a `PolicyServer` in-process on 127.0.0.1 (a free port), then 1 and 4 concurrent clients
(`handvla.inference.client.PolicyClient`, each its own connection and thread) send human
observations (224 x 298 image, 1 sample, DDIM 10 steps, CFG 5) over the real socket. Reports the
median and p95 round trip per request, the server-side inference time, and requests/s overall.

Usage: ``.venv/bin/python benchmarks/serve.py [--requests 40] [--clients 1 4] [--workers 1]``
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import tempfile
import time

import numpy as np
import torch

from handvla.inference.client import PolicyClient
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
    }


def run(port: int, clients: int, requests: int) -> tuple[list[float], list[float], float]:
    def worker(c: int) -> tuple[list[float], list[float]]:
        rtts, infers = [], []
        with PolicyClient("127.0.0.1", port) as client:
            client.infer(observation(c))  # warm-up
            for i in range(requests):
                obs = observation(1000 * c + i)
                start = time.perf_counter()
                reply = client.infer(obs)
                rtts.append((time.perf_counter() - start) * 1000)
                infers.append(reply["policy_timing"]["infer_ms"])
        return rtts, infers

    start = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(clients) as pool:
        results = list(pool.map(worker, range(clients)))
    wall = time.perf_counter() - start
    rtts = [x for r, _ in results for x in r]
    infers = [x for _, i in results for x in i]
    return rtts, infers, clients * (requests + 1) / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=40, help="timed requests per client")
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--workers", type=int, default=1, help="server inference threads")
    parser.add_argument("--ddim-steps", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        predictor = Predictor.from_pretrained(
            init_model("tiny", os.path.join(tmp, "tiny")), num_ddim_steps=args.ddim_steps
        )
    print(f"tiny model, CPU, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"DDIM {args.ddim_steps}, CFG 5, 1 sample, server workers {args.workers}")  # fmt: skip
    with PolicyServer(predictor, ServerConfig(port=0, workers=args.workers)) as server:
        print(
            f"{'clients':>7} {'requests':>8} {'rtt median ms':>13} {'rtt p95 ms':>10} "
            f"{'infer median ms':>15} {'req/s':>7}"
        )
        for clients in args.clients:
            rtts, infers, rps = run(server.port, clients, args.requests)
            print(f"{clients:>7} {len(rtts):>8} {np.median(rtts):>13.1f} {np.percentile(rtts, 95):>10.1f} "
                  f"{np.median(infers):>15.1f} {rps:>7.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
