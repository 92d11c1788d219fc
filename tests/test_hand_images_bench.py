"""The summary helpers of ``benchmarks/hand_images.py``: the found hands broken down by hand size."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import hand_images as bench  # noqa: E402


def test_hand_images_size_line_counts_found_hands_per_size_range():
    hands = [
        bench.HandResult("s", "a.jpg", None, detected, size_px=size)
        for detected, size in [(True, 10), (False, 31.9), (True, 32), (True, 100), (False, 128), (True, 500)]
    ]
    assert bench.size_line(hands, (32.0, 64.0, 128.0)) == (
        "  by hand size: < 32 px 1/2, 32-64 px 1/1, 64-128 px 1/1, >= 128 px 1/2"
    )


def test_hand_images_results_carry_the_annotated_box_size():
    true = bench.TrueHand(None, None, np.array([10.0, 20.0, 40.0, 70.0]), "left")
    image = bench.TrueImage("s", Path("a.jpg"), None, [true])
    (result,), false = bench.evaluate(image, [])
    assert (result.size_px, result.detected, false) == (50.0, False, 0)
