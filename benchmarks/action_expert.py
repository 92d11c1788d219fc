"""Latency of the action expert's CFG DDIM sampling for one observation (random weights), side by side
with the official VITRA sampler when a checkout of it is given.

Variants, timed interleaved call by call (other processes' load hits them alike), median and min of
``--runs`` calls after ``--warmup``:

* ``ours``: :meth:`ActionExpert.sample`, default path, on an expert built by
  :meth:`ActionExpert.from_official_state_dict` (condition, state, timestep embeddings and adaLN
  modulations once per call; oneDNN-laid-out weights for the linears).
* ``naive``: ``sample(..., cache_condition=False)``: the official loop's arithmetic in our code, a full
  2N-row DiT forward with every embedding recomputed at each step.
* ``ours-bfloat16``, ``ours-int8``: the lower-precision options of ``ours``
  (``linear_precision``; ``--precisions``), each with its largest difference to ``ours`` on the same
  noise; each timed in a pass of its own, interleaved with the baseline (``official``, else ``naive``)
  and given as a ratio to it (the sampler keeps one precision's weight copies at a time, so
  interleaving two precisions would time their rebuilding).
* ``official``: the official ``DiffusionPolicy.sample`` (``--official PATH``: a microsoft/VITRA checkout;
  its DiT needs ``timm`` importable, e.g. ``pip install --target DIR --no-deps timm==0.9.10`` and
  ``PYTHONPATH=DIR``), loaded with the same weights. timm imports torchvision for image code the DiT
  never runs; where torchvision cannot load (a CUDA torchvision wheel next to a CPU torch), an empty
  placeholder module is registered for it, and said so.

For each N it also prints the largest difference between our samples and the official (or naive) ones
on the same noise, the profiler's split of ``ours`` into GEMMs / attention / the rest, and the effective
bandwidth (bytes of weights read per call / time) next to this machine's copy bandwidth.

Then the end-to-end latency of ``VLA.predict_action`` with the tiny shipped model.

Usage: ``.venv/bin/python benchmarks/action_expert.py [--official PATH] [--threads 2] [--runs 5]
[--device cpu|cuda] [--precisions bfloat16 int8]``. ``--device cuda`` without a CUDA device prints
a skip message and exits 0.
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from handvla.model import ActionExpert

TOKEN_SIZE, STATE_DIM, CHUNK, ACTION_DIM = 2304, 212, 16, 192
GEMM_OPS = ("mkldnn::_linear_pointwise", "aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm")
FLOAT_BYTES = 4


class _PlaceholderFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports ``torchvision`` and its submodules as empty placeholders (see the module docstring)."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if name == "torchvision" or name.startswith("torchvision."):
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        from unittest import mock

        module = mock.MagicMock(name=spec.name)
        module.__path__, module.__spec__ = [], spec
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        """Nothing to run: every attribute of a placeholder is a placeholder."""


def load_official_policy(checkout: Path) -> Any:
    """The official ``DiffusionPolicy`` class from a VITRA checkout, imported without ``vitra/models``'
    package init (which pulls in the VLM stack)."""
    try:
        import torchvision  # noqa: F401
    except Exception as err:  # a CUDA build's ops fail to register on a CPU torch
        print(f"torchvision does not import ({type(err).__name__}); a placeholder stands in for timm")
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        sys.meta_path.insert(0, _PlaceholderFinder())
    sys.path.insert(0, str(checkout))
    for name, sub in (("vitra", "vitra"), ("vitra.models", "vitra/models")):
        package = types.ModuleType(name)
        package.__path__ = [str(checkout / sub)]
        sys.modules[name] = package
    from vitra.models.action_model.diffusion_policy import DiffusionPolicy

    return DiffusionPolicy


def _inputs(n: int, device: torch.device, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """One observation tiled ``n`` times (as ``predict_action`` does): cognition ``[n, 1, 2304]``, state
    and state mask ``[n, 212]``, action mask ``[n, 16, 192]`` (one hand's 51 dims + the other's)."""
    g = torch.Generator().manual_seed(seed)
    cog = torch.randn(1, 1, TOKEN_SIZE, generator=g).expand(n, 1, -1).contiguous()
    state = torch.randn(1, STATE_DIM, generator=g).expand(n, -1).contiguous()
    smask = torch.zeros(n, STATE_DIM)
    smask[:, :102] = 1
    amask = torch.zeros(n, CHUNK, ACTION_DIM)
    amask[:, :, :102] = 1
    return tuple(v.to(device) for v in (cog, state, smask, amask))


def _time_ms(
    fns: dict[str, Callable[[], object]], device: torch.device, warmup: int, runs: int
) -> dict[str, tuple[float, float]]:
    """(median, min) wall time in ms of each function, interleaved call by call."""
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
    return {name: (float(np.median(t)), min(t)) for name, t in times.items()}


def copy_bandwidth_gbs(device: torch.device, mib: int = 512, runs: int = 5) -> float:
    """This machine's memory bandwidth: bytes read + written by a large tensor copy / time (best run)."""
    src = torch.ones(mib * 2**20 // FLOAT_BYTES, device=device)
    dst = torch.empty_like(src)
    best = float("inf")
    for _ in range(runs):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        dst.copy_(src)
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - start)
    return 2 * src.numel() * FLOAT_BYTES / best / 1e9


def weight_bytes_per_call(model: ActionExpert, steps: int) -> tuple[int, int]:
    """Bytes of weights one sample call reads: (ours, the official loop). Ours reads the token-wise
    weights (attention, MLP, action embedder, output linear) at every step (the condition and state
    tokens of all steps share step 0's read) and the rest (adaLN, condition, state and timestep
    embedders) once; the official loop reads every parameter at every step."""
    total = sum(p.numel() for p in model.parameters())
    block_modules = [m for b in model.blocks for m in (b.attn, b.mlp)]
    per_step = sum(
        p.numel()
        for m in (*block_modules, model.x_embedder, model.final_layer.linear)
        for p in m.parameters()
    )
    return (per_step * steps + total - per_step) * FLOAT_BYTES, total * steps * FLOAT_BYTES


def profile_split(fn: Callable[[], object]) -> tuple[float, float, float]:
    """Shares (GEMM, attention, rest) of self CPU time in one call of ``fn``."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    gemm = attention = total = 0.0
    for event in prof.key_averages():
        total += event.self_cpu_time_total
        if event.key in GEMM_OPS:
            gemm += event.self_cpu_time_total
        elif "attention" in event.key:
            attention += event.self_cpu_time_total
    return gemm / total, attention / total, 1 - (gemm + attention) / total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--official", type=Path, help="a microsoft/VITRA checkout (its root directory)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--cfg-scale", type=float, default=5.0)
    parser.add_argument("--sample-times", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument(
        "--precisions",
        nargs="*",
        default=["bfloat16", "int8"],
        choices=["bfloat16", "int8"],
        help="lower-precision options of ours timed too, with their difference to float32",
    )
    parser.add_argument("--skip-e2e", action="store_true", help="skip the tiny-model predict_action part")
    args = parser.parse_args()

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("SKIP: --device cuda asked, but this torch sees no CUDA device (CPU build or no GPU)")
        return
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = None
    if args.official is not None:
        policy_cls = load_official_policy(args.official.resolve())
        policy = policy_cls(
            token_size=TOKEN_SIZE,
            model_type="DiT-B",
            in_channels=ACTION_DIM,
            future_action_window_size=CHUNK - 1,
            use_state="DiT",
            state_dim=STATE_DIM,
        )
        net_state = policy.net.state_dict()
    else:
        net_state = ActionExpert().state_dict()
    with torch.no_grad():  # adaLN-Zero starts at zero: make every layer non-trivial
        for value in net_state.values():
            value.normal_(0, 0.02)
    model = ActionExpert.from_official_state_dict({"act_model.net." + k: v for k, v in net_state.items()})
    model = model.to(device).eval()
    if policy is not None:
        policy = policy.to(device).eval()
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"DiT-B ({n_params:,} params), device={device}, torch {torch.__version__}, threads={args.threads}, "
        f"{args.steps} DDIM steps, cfg_scale={args.cfg_scale}, median (min) of {args.runs} calls after "
        f"{args.warmup} warm-ups, interleaved"
    )
    bandwidth = copy_bandwidth_gbs(device)
    ours_bytes, official_bytes = weight_bytes_per_call(model, args.steps)
    print(
        f"copy bandwidth {bandwidth:.1f} GB/s; weights read per call: ours {ours_bytes / 1e9:.2f} GB, "
        f"official loop {official_bytes / 1e9:.2f} GB"
    )
    for n in args.sample_times:
        cog, state, smask, amask = _inputs(n, device)

        def noise(n: int = n) -> torch.Tensor:
            torch.manual_seed(n)
            return torch.randn(n, CHUNK, ACTION_DIM, device=device)

        def ours(cog=cog, state=state, smask=smask, amask=amask, noise=noise) -> torch.Tensor:
            return model.sample(cog, state, smask, amask, args.steps, args.cfg_scale, noise=noise())

        def naive(cog=cog, state=state, smask=smask, amask=amask, noise=noise) -> torch.Tensor:
            return model.sample(
                cog, state, smask, amask, args.steps, args.cfg_scale, noise=noise(), cache_condition=False
            )

        fns: dict[str, Callable[[], torch.Tensor]] = {"ours": ours, "naive": naive}
        lower_fns: dict[str, Callable[[], torch.Tensor]] = {}
        for precision in args.precisions:
            if precision == "int8" and device.type != "cpu":
                continue

            def lower(
                cog=cog, state=state, smask=smask, amask=amask, noise=noise, p=precision
            ) -> torch.Tensor:
                return model.sample(
                    cog, state, smask, amask, args.steps, args.cfg_scale, noise=noise(), linear_precision=p
                )

            lower_fns[f"ours-{precision}"] = lower
        if policy is not None:

            def official(cog=cog, state=state, smask=smask, amask=amask, n=n) -> torch.Tensor:
                torch.manual_seed(n)  # the official sampler draws its x_T itself: the same noise as ours
                steps, scale = args.steps, args.cfg_scale
                return policy.sample(cog, scale, state[:, None], smask[:, None], True, steps, amask) * amask

            fns["official"] = official
        with torch.no_grad():
            reference = fns["official" if policy is not None else "naive"]()
            got = ours()
            diff = (got - reference).abs().max().item()
            lower_diffs = {name: (fn() - got).abs().max().item() for name, fn in lower_fns.items()}
            ms = _time_ms(fns, device, args.warmup, args.runs)
            gemm, attention, rest = profile_split(ours) if device.type == "cpu" else (float("nan"),) * 3
            # The sampler keeps the weight copies of one precision at a time: each option is timed in a
            # pass of its own against the same baseline, so that no call pays for rebuilding them.
            base_name = "official" if policy is not None else "naive"
            base = ms[base_name][0]
            ratios = {name: median / base for name, (median, _) in ms.items()}
            for name, fn in lower_fns.items():
                times = _time_ms({name: fn, base_name: fns[base_name]}, device, args.warmup, args.runs)
                ms[name] = times[name]
                ratios[name] = times[name][0] / times[base_name][0]
        print(
            f"\nN = {n}: max |ours - {'official' if policy is not None else 'naive'}| = {diff:.2e} "
            f"(samples up to {reference.abs().max().item():.1f})"
        )
        for name, (median, low) in ms.items():
            line = f"  {name:>8}: {median:8.1f} ms (min {low:7.1f})  {ratios[name]:5.3f}x"
            if name == "ours":
                line += f"  {ours_bytes / (median / 1e3) / 1e9:5.1f} GB/s of weights"
            elif name in ("official", "naive"):
                line += f"  {official_bytes / (median / 1e3) / 1e9:5.1f} GB/s of weights"
            elif name in lower_diffs:
                line += (
                    f"  max |{name} - ours float32| = {lower_diffs[name]:.2e} (an option, not the default)"
                )
            print(line)
        if device.type == "cpu":
            print(f"  ours, profiler self time: GEMM {gemm:.0%}, attention {attention:.0%}, rest {rest:.0%}")
    if not args.skip_e2e:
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
