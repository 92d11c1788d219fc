"""Latency of the action expert's CFG DDIM sampling for one observation (random weights).

Compares :meth:`ActionExpert.sample` with the condition cache (default: condition, state and timestep
embeddings and all adaLN modulations computed once per call) against the naive official-style loop
(``cache_condition=False``: a full 2N-row DiT forward via ``predict_noise`` at every step). The two
are timed interleaved; "rel. diff" is max |cached − naive| / max |cached| (float rounding).

Then the end-to-end latency of ``VLA.predict_action`` (one VLM pass + sampling, image preprocessing
included) with the tiny shipped model (`handvla model init --config tiny`).

Usage: ``.venv/bin/python benchmarks/action_expert.py [--size DiT-B] [--device cpu] [--runs 7]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import torch

from handvla.model.action_expert import ActionExpert, ActionExpertConfig


def _inputs(sample_times: int, device: torch.device, seed: int = 0):
    """One observation tiled ``sample_times`` times (as the official ``predict_action`` does)."""
    g = torch.Generator().manual_seed(seed)
    cog = torch.randn(1, 2304, generator=g).expand(sample_times, -1)
    state = torch.randn(1, 212, generator=g).expand(sample_times, -1)
    smask = torch.zeros(sample_times, 212, dtype=torch.bool)
    smask[:, :102] = True
    amask = torch.zeros(sample_times, 16, 192, dtype=torch.bool)
    amask[:, :, :102] = True
    noise = torch.randn(sample_times, 16, 192, generator=g)
    return [v.to(device) for v in (cog, state, smask, amask, noise)]


def _time_ms(
    fns: dict[str, Callable[[], object]], device: torch.device, warmup: int, runs: int
) -> dict[str, tuple[float, float]]:
    """(median, min) wall time in ms of each function; the functions are interleaved run by run so that
    load from other processes affects them alike."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for i in range(warmup + runs):
        for name, fn in fns.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i >= warmup:
                times[name].append((time.perf_counter() - start) * 1e3)
    return {name: (statistics.median(t), min(t)) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="DiT-B")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--cfg-scale", type=float, default=5.0)
    parser.add_argument("--sample-times", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--runs", type=int, default=9)
    args = parser.parse_args()

    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = ActionExpert(ActionExpertConfig(size=args.size))
    with torch.no_grad():  # the adaLN-Zero layers start at zero; make every layer non-trivial
        for p in model.parameters():
            if torch.count_nonzero(p) == 0:
                p.normal_(0, 0.02)
    model = model.to(device).eval()
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"{args.size} ({n_params:,} params), device={device}, torch {torch.__version__}, threads={threads}, "
        f"{args.steps} DDIM steps, cfg_scale={args.cfg_scale}, "
        f"median of {args.runs} runs after {args.warmup} warm-up"
    )
    print("ms per call, median (min)")
    print(f"{'sample_times':>12} {'cached':>16} {'naive':>16} {'speed-up':>9} {'rel. diff':>10}")
    for n in args.sample_times:
        cog, state, smask, amask, noise = _inputs(n, device)

        def run(cache: bool, cog=cog, state=state, smask=smask, amask=amask, noise=noise) -> torch.Tensor:
            return model.sample(
                cog, state, smask, amask, args.steps, args.cfg_scale, noise=noise, cache_condition=cache
            )

        out = run(True)
        diff = (out - run(False)).abs().max().item() / out.abs().max().item()
        ms = _time_ms(
            {"cached": lambda run=run: run(True), "naive": lambda run=run: run(False)},
            device,
            args.warmup,
            args.runs,
        )
        (cached, cached_min), (naive, naive_min) = ms["cached"], ms["naive"]
        print(
            f"{n:>12} {f'{cached:.1f} ({cached_min:.1f})':>16} {f'{naive:.1f} ({naive_min:.1f})':>16} "
            f"{naive / cached:>8.2f}x {diff:>10.2e}"
        )
    predictor_latency(device, args.warmup, args.runs, args.sample_times)


def predictor_latency(device: torch.device, warmup: int, runs: int, sample_times: list[int]) -> None:
    """End-to-end ``predict_action`` of the tiny model (small backbone, 2-layer DiT)."""
    import tempfile

    import numpy as np

    from handvla.model import VLA
    from handvla.model.checkpoints import init_model

    with tempfile.TemporaryDirectory() as tmp:
        model = VLA.from_pretrained(init_model("tiny", f"{tmp}/tiny")).to(device)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (368, 480, 3), dtype=np.uint8)
    state, smask = np.zeros(212, np.float32), np.zeros(212, bool)
    amask = np.zeros((16, 192), bool)
    amask[:, 51:102] = True
    fov = np.array([1.2, 1.0], np.float32)
    instruction = "Left hand: None. Right hand: Pick up the cup."
    print("\nend-to-end predict_action, tiny model (480x368 image, 10 DDIM steps, CFG 5), ms per call")
    for n in sample_times:
        ms = _time_ms(
            {
                "e2e": lambda n=n: model.predict_action(
                    image, instruction, state, smask, amask, fov, sample_times=n
                )
            },
            device,
            warmup,
            runs,
        )["e2e"]
        print(f"  sample_times={n}: median {ms[0]:.1f} (min {ms[1]:.1f})")


if __name__ == "__main__":
    main()
