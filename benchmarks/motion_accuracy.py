"""Accuracy of `handvla.labeling.label_motion` on the VITRA example vs its annotation.

Run: ``.venv/bin/python benchmarks/motion_accuracy.py [VIDEO ANNOTATION]`` (defaults: ../shared/data).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from handvla.episodes import read_episode
from handvla.geometry import geodesic_angle
from handvla.labeling import label_motion

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "vitra_example"
VIDEO = DATA / "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4"
ANNO = DATA / "Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"


def _rel(R: np.ndarray) -> np.ndarray:
    return R[1:] @ np.swapaxes(R[:-1], 1, 2)


def main(video: Path = VIDEO, anno: Path = ANNO) -> None:
    ref = read_episode(anno)
    res = label_motion(video)
    ep = res.episode
    w = res.work_size[1]
    ref_fx = ref.intrinsics[0, 0] * w / (2 * ref.intrinsics[0, 2])
    fx = res.K_work[0, 0]
    print(f"frames {ep.num_frames}, moving {res.motion.moving} (score {res.motion.score:.4f} > "
          f"threshold {res.motion.threshold:.4f}), intrinsics from {res.intrinsics_source}")  # fmt: skip
    print(f"focal: {fx:.2f} px vs {ref_fx:.2f} at {w} px width ({100 * (fx / ref_fx - 1):+.2f} %)")
    err = np.degrees(geodesic_angle(_rel(ep.extrinsics[:, :3, :3]), _rel(ref.extrinsics[:, :3, :3])))
    print(f"relative camera rotation per pair: median {np.median(err):.3f} deg, max {err.max():.3f} deg")
    path = ep.total_transl_dist
    print(f"camera path length: {path:.4f} m vs {ref.total_transl_dist:.4f} m "
          f"({100 * (path / ref.total_transl_dist - 1):+.1f} %), metric {res.poses.metric}")  # fmt: skip
    for side in ("right", "left"):
        kept, ref_kept = ep.kept(side), ref.kept(side)
        print(f"{side} hand kept {kept.sum()}/{ep.num_frames} frames (reference {ref_kept.sum()})")
    both = ep.kept("right") & ref.kept("right")
    if both.any():
        a, b = ep.right, ref.right
        wr = np.linalg.norm(a.joints_camspace[both, 0] - b.joints_camspace[both, 0], axis=1)
        print(
            f"right wrist camera-space error: median {100 * np.median(wr):.2f} cm, "
            f"max {100 * wr.max():.2f} cm"
        )
        go = np.degrees(geodesic_angle(a.global_orient_camspace[both], b.global_orient_camspace[both]))
        print(f"right wrist rotation error: median {np.median(go):.1f} deg")
        rr_a = a.joints_camspace[both] - a.joints_camspace[both, :1]
        rr_b = b.joints_camspace[both] - b.joints_camspace[both, :1]
        print(f"root-relative joints: median {1000 * np.median(np.linalg.norm(rr_a - rr_b, axis=-1)):.1f} mm")
        fg = np.degrees(geodesic_angle(a.hand_pose[both], b.hand_pose[both]))
        print(f"finger rotations: median {np.median(fg):.1f} deg")
    print("notes:", "; ".join(res.notes) or "none")
    print("timings (s):", {k: round(v, 2) for k, v in res.timings.items()})


if __name__ == "__main__":
    main(*(Path(a) for a in sys.argv[1:3]))
