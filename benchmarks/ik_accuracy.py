"""IK accuracy and speed: closed-form hand IK against the official VITRA example and synthetic hands.

    .venv/bin/python benchmarks/ik_accuracy.py [--episode PATH]

Official example (right hand): the skeleton (bone offsets, mean pose, hinge axes) is calibrated on
frames 0-12, then the IK solves frames 13-24 from ``joints_camspace`` (float32) and is compared with the
annotation's ``global_orient_camspace`` and ``hand_pose``. Errors are geodesic angles in degrees, medians
pooled over frames (wrist) and over frames x joints (fingers; per finger over its three joints).
Synthetic: the same on the synthetic MANO model (80 calibration frames, 80 test frames with random
twist). Speed: ms per hand-frame, on a batch of 12 frames and on 12,000.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from handvla.episodes import read_episode_dict
from handvla.geometry import geodesic_angle, random_rotations
from handvla.hands import (
    DEFAULT_PRIOR,
    HAND_POSE_FINGER_ROWS,
    HandSkeleton,
    ManoLayer,
    make_synthetic_mano,
    sample_hand_pose,
    solve_ik,
)

EXAMPLE = (
    Path(__file__).resolve().parents[2]
    / "shared/data/vitra_example/Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"
)
PRIORS = ("swing", "mean", "hinge")
FINGER_ORDER = ("thumb", "index", "middle", "ring", "pinky")


def degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(geodesic_angle(a, b))


def ms_per_frame(joints: np.ndarray, skeleton: HandSkeleton, prior: str, repeats: int) -> float:
    solve_ik(joints, skeleton, prior=prior)  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        solve_ik(joints, skeleton, prior=prior)
    return (time.perf_counter() - start) * 1000.0 / (repeats * len(joints))


def report(title: str, train: tuple, test: tuple) -> None:
    joints, orient, pose = train
    test_joints, test_orient, test_pose = test
    print(title)
    header = f"{'prior':8s}{'wrist':>8s}{'fingers':>9s}" + "".join(f"{f:>8s}" for f in FINGER_ORDER)
    print(header + f"{'ms/frame@12':>13s}{'ms/frame@12k':>14s}")
    for hinge_center in ("mean", "identity"):
        skeleton = HandSkeleton.calibrate(joints, orient, pose, hinge_center=hinge_center)
        for prior in PRIORS:
            if hinge_center == "identity" and prior != "hinge":
                continue
            result = solve_ik(test_joints, skeleton, prior=prior)
            wrist = np.median(degrees(result.global_orient, test_orient))
            fingers = degrees(result.hand_pose, test_pose)
            per_finger = [np.median(fingers[:, list(HAND_POSE_FINGER_ROWS[f])]) for f in FINGER_ORDER]
            small = test_joints[:12]
            big = np.tile(small, (1000, 1, 1))
            name = (
                prior + ("*" if prior == DEFAULT_PRIOR else "") + ("@I" if hinge_center == "identity" else "")
            )
            speed_small = ms_per_frame(small, skeleton, prior, 50)
            speed_big = ms_per_frame(big, skeleton, prior, 3)
            print(
                f"{name:8s}{wrist:8.3f}{np.median(fingers):9.2f}"
                + "".join(f"{v:8.2f}" for v in per_finger)
                + f"{speed_small:13.4f}{speed_big:14.4f}"
            )
    print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--episode", type=Path, default=EXAMPLE, help="VITRA-1M episode .npy (right hand used)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print("geodesic errors in degrees (medians); * = default prior; hinge@I = hinge about identity")
    print()
    if args.episode.is_file():
        right = read_episode_dict(args.episode)["right"]
        cols = (right["joints_camspace"], right["global_orient_camspace"], right["hand_pose"])
        report(
            f"official example {args.episode.name}: calibrate frames 0-12, solve 13-24 from joints_camspace",
            tuple(c[:13] for c in cols),
            tuple(c[13:25] for c in cols),
        )
    else:
        print(f"official example not found at {args.episode}; skipping it", file=sys.stderr)

    rng = np.random.default_rng(0)
    model = make_synthetic_mano(rng)
    layer = ManoLayer(model, dtype=torch.float64)
    betas = rng.normal(0.0, 1.0, 10)

    def hands(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        orient, pose = random_rotations(n, rng), sample_hand_pose(rng, n)
        out = layer(
            torch.as_tensor(np.repeat(betas[None], n, 0)), torch.as_tensor(orient), torch.as_tensor(pose)
        )
        return out.joints.numpy(), orient, pose

    report(
        "synthetic MANO-format hand: calibrate on 80 frames, solve 80 others (twist std 4.6 deg)",
        hands(80),
        hands(80),
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
