"""Motion labeling is reproducible across processes and thread counts, and stable under perturbations of
the feature tracks far below a pixel (the size of the differences other BLAS / SIMD kernels, thread
splits or builds of the native libraries cause), so a label does not depend on the machine.

Documented tolerance (`handvla.perception.colmap_poses`): on the same machine and package versions the
same video gives the same cameras and focal whatever the thread counts; with the tracks moved by
1e-3 px the focal stays within 2 %, the same frames are registered and the rotations stay within
about half a degree."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hand_model import needs_model

from handvla.geometry import geodesic_angle

pytestmark = [pytest.mark.slow, needs_model]

_LABEL = """
import sys, cv2, numpy as np
cv2.setNumThreads(int(sys.argv[3]))
from handvla.labeling import label_motion
res = label_motion(sys.argv[1])
np.savez(sys.argv[2], extrinsics=res.episode.extrinsics, K=res.K_work, registered=res.poses.registered)
"""


def _label_in_process(video: Path, out: Path, threads: int) -> dict[str, np.ndarray]:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads)}
    subprocess.run([sys.executable, "-c", _LABEL, str(video), str(out), str(threads)], env=env, check=True,
                   capture_output=True, timeout=600)  # fmt: skip
    with np.load(out) as z:
        return dict(z)


def _relative_rotations(ext: np.ndarray, frames: np.ndarray, ref: int) -> np.ndarray:
    R = ext[frames, :3, :3]
    return R @ R[ref].T


def test_kitchen_same_labels_in_two_processes_with_other_thread_counts(hawor_video_path, tmp_path):
    a = _label_in_process(hawor_video_path, tmp_path / "a.npz", threads=1)
    b = _label_in_process(hawor_video_path, tmp_path / "b.npz", threads=2)
    np.testing.assert_array_equal(a["registered"], b["registered"])
    assert b["K"][0, 0] == pytest.approx(a["K"][0, 0], rel=1e-6)
    np.testing.assert_allclose(b["extrinsics"], a["extrinsics"], atol=1e-6)


@pytest.fixture
def kitchen_frames_and_masks(hawor_video_path):
    from handvla.labeling import MotionOptions
    from handvla.labeling.motion_clips import ClipSpan
    from handvla.labeling.motion_stages import probe_video, read_frames
    from handvla.perception.masks import detection_masks
    from handvla.perception.mediapipe_hands import MediaPipeHands

    video = hawor_video_path
    opt = MotionOptions()
    n, fps, _ = probe_video(video)
    frames = read_frames(video, ClipSpan(0, n), opt.work_width)
    detections = MediaPipeHands(opt.hand_model, confidence=opt.hand_confidence)(frames, fps)
    return frames, detection_masks(detections)


def test_kitchen_poses_stable_under_subpixel_track_noise(kitchen_frames_and_masks, monkeypatch):
    import handvla.perception.colmap_poses as colmap_poses
    from handvla.perception.klt_tracks import FeatureTracks, track_features

    frames, masks = kitchen_frames_and_masks
    tracks = track_features(frames, masks)
    runs = []
    for seed in (None, 0, 1):
        jitter = np.random.default_rng(seed)
        noisy = tracks if seed is None else FeatureTracks(
            tracks.ids, [xy + jitter.normal(0, 1e-3, xy.shape) for xy in tracks.xy], tracks.num_tracks
        )  # fmt: skip
        monkeypatch.setattr(colmap_poses, "track_features", lambda *a, _t=noisy, **k: _t)
        runs.append(colmap_poses.ColmapPoses()(frames, masks, None, 30.0))
    base = runs[0]
    frames_reg = np.flatnonzero(base.registered)
    assert frames_reg.size > 0.4 * len(frames)
    for run in runs[1:]:
        print(f"focal {run.focal:.2f} vs {base.focal:.2f}, registered {int(run.registered.sum())}")
        assert run.focal == pytest.approx(base.focal, rel=0.02)
        np.testing.assert_array_equal(run.registered, base.registered)
        for ref in (0, frames_reg.size // 2):  # relative to the first registered frame and to a middle one
            err = np.degrees(
                geodesic_angle(
                    _relative_rotations(run.extrinsics, frames_reg, ref),
                    _relative_rotations(base.extrinsics, frames_reg, ref),
                )
            )
            assert np.median(err) < 0.5 and err.max() < 1.5
