"""Retargeting the official example episode's right hand onto the shipped robot hands: per hand and
method, the mean fingertip vector error (m, robot scale) against the rest pose's, and the time per frame.

    .venv/bin/python benchmarks/retarget_error.py [--urdf-dir ../shared/data/robot_hands] [--episode FILE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from handvla.retarget.human import load_human_hand
from handvla.retarget.robot import Retargeter

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data"
HANDS = (
    "inspire_hand_right_dexpilot.yml",
    "allegro_hand_right.yml",
    "leap_hand_right.yml",
    "ability_hand_right.yml",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--urdf-dir", type=Path, default=ROOT / "robot_hands")
    parser.add_argument(
        "--episode",
        type=Path,
        default=ROOT / "vitra_example" / "Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy",
    )
    args = parser.parse_args()
    human = load_human_hand(args.episode)
    print(
        f"{args.episode.name}: {human.num_frames} frames, {int(human.valid.sum())} with the {human.side} hand"
    )
    print(f"{'config':34s} {'method':9s} {'joints':>6s} {'error mm':>9s} {'rest mm':>8s} {'ms/frame':>9s}")
    for hand in HANDS:
        for method in ("dexpilot", "vector", "angle"):
            retargeter = Retargeter(hand, args.urdf_dir, method)
            start = time.perf_counter()
            result = retargeter.run(human)
            ms = (time.perf_counter() - start) * 1000 / human.num_frames
            error, rest = np.nanmean(result.vector_error) * 1000, np.nanmean(result.rest_error) * 1000
            print(f"{hand:34s} {method:9s} {len(result.joint_names):6d} {error:9.1f} {rest:8.1f} {ms:9.1f}")


if __name__ == "__main__":
    main()
