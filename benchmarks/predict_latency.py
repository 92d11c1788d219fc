"""End-to-end prediction latency on CPU, stage by stage (`latency_stages`): input checks and
normalisation, image preprocessing, backbone forward, expert sampling, post-processing.

Two models, both randomly initialised and written to a temporary directory first: the shipped
``tiny`` config, and the >= 1 GB model of `model_load.py` (SigLIP 768 x 6 at 224 px, Gemma-2 1024 x 12,
the official DiT-B expert). Each is loaded with `Predictor.from_pretrained` (float32) and predicts
one observation (a random 480x640 image, a random two-hand state, 10 DDIM steps, CFG 5), batch 1
and 4.

Usage: ``.venv/bin/python benchmarks/predict_latency.py [--threads 2] [--runs 3] [--skip-large]``
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import torch
from latency_stages import format_row, make_inputs, stage_times
from model_load import build

from handvla.inference.predictor import Predictor
from handvla.model.checkpoints import init_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--skip-large", action="store_true", help="only the tiny model")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"{platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"threads={args.threads}, median of {args.runs} after 1 warm-up"
    )
    inputs = make_inputs()
    with tempfile.TemporaryDirectory(prefix="predict_latency.") as tmp:
        models = {"tiny": Path(tmp) / "tiny"}
        init_model("tiny", models["tiny"])
        if not args.skip_large:
            models["1 GB (DiT-B)"] = Path(tmp) / "large"
            start = time.perf_counter()
            build(models["1 GB (DiT-B)"])
            size = (models["1 GB (DiT-B)"] / "model.safetensors").stat().st_size / 1e9
            print(f"built the {size:.2f} GB model in {time.perf_counter() - start:.0f} s")
        for name, directory in models.items():
            predictor = Predictor.from_pretrained(directory)
            params = sum(p.numel() for p in predictor.model.parameters())
            print(f"{name}: {params / 1e6:.1f} M parameters")
            for batch in args.batches:
                ms = stage_times(predictor, inputs, batch=batch, runs=args.runs)
                print(format_row(f"  batch {batch}", ms))
            del predictor


if __name__ == "__main__":
    main()
