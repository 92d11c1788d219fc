"""Motion labeling: world-track cleaning on generated tracks, the pipeline on generated and real clips."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from handvla.cli import app
from handvla.episodes import read_episode
from handvla.labeling import CleaningOptions, clean_world_track
from handvla.video.writer import write_video


def test_clean_world_track():
    T = 30
    joints = np.zeros((T, 21, 3))
    joints[:, :, 0] = np.linspace(0, 0.3, T)[:, None]  # 0.3 m/s at 30 fps
    kept = np.ones(T, bool)
    kept[10:13] = False  # short gap: filled
    kept[20:29] = False  # long gap: stays unkept; frame 29 is an island: dropped
    joints[5, :, 1] = 0.5  # a jump: outlier, then refilled as a 1-frame gap
    out, k = clean_world_track(joints, kept, 30.0, CleaningOptions(sigma=0.0))
    assert k[:20].all() and not k[20:].any()
    np.testing.assert_allclose(out[:20, 0, 0], np.linspace(0, 0.3, T)[:20], atol=1e-9)
    assert abs(out[5, 0, 1]) < 1e-9


def _model_available() -> bool:
    from handvla.perception.mediapipe_hands import HandModelError, hand_landmarker_model

    try:
        hand_landmarker_model(download=False)
    except HandModelError:
        return False
    return True


needs_model = pytest.mark.skipif(not _model_available(), reason="no hand landmarker model in the cache")


@needs_model
def test_cli_no_hands_static(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    video = write_video(tmp_path / "still.mp4", [base] * 8, fps=10.0)
    out = tmp_path / "ep.npy"
    res = CliRunner().invoke(app, ["motion", str(video), "--out", str(out), "--fov-deg", "70"])
    assert res.exit_code == 0, res.output
    assert "no hands" in res.output and "static" in res.output
    ep = read_episode(out)
    assert ep.num_frames == 8 and not ep.kept("right").any() and not ep.kept("left").any()
    assert ep.caption_status == "none" and np.allclose(ep.extrinsics, np.eye(4))


def test_cli_unreadable_file(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video")
    res = CliRunner().invoke(app, ["motion", str(bad), "--out", str(tmp_path / "x.npy")])
    assert res.exit_code == 2 and "broken.mp4" in res.output
    res = CliRunner().invoke(app, ["motion", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "x.npy")])
    assert res.exit_code == 2 and "missing.mp4" in res.output


@needs_model
def test_example_clip(example_episode_path, tmp_path):
    from handvla.geometry import geodesic_angle
    from handvla.labeling import label_motion

    ref = read_episode(example_episode_path)
    res = label_motion(example_episode_path.parent / "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4")
    ep = res.episode
    assert res.motion.moving and res.poses.metric
    assert res.K_work[0, 0] == pytest.approx(218.32, rel=0.02)
    rel = lambda R: R[1:] @ np.swapaxes(R[:-1], 1, 2)  # noqa: E731
    err = np.degrees(geodesic_angle(rel(ep.extrinsics[:, :3, :3]), rel(ref.extrinsics[:, :3, :3])))
    assert np.median(err) < 0.3
    assert ep.kept("right").sum() >= 20 and not ep.kept("left").any() and ep.anno_type == "right"
    both = ep.kept("right") & ref.kept("right")
    wrist = np.linalg.norm(ep.right.joints_camspace[both, 0] - ref.right.joints_camspace[both, 0], axis=1)
    assert np.median(wrist) < 0.03
    assert ep.total_transl_dist == pytest.approx(ref.total_transl_dist, rel=0.2)
