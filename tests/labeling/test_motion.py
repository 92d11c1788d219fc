"""Motion labeling: world-track cleaning on generated tracks, the pipeline on generated and real clips."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hand_model import needs_model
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


def test_cli_rejects_bad_clip_options(tmp_path):
    video = write_video(tmp_path / "v.mp4", [np.zeros((32, 32, 3), np.uint8)] * 3, fps=10.0)
    args = ["motion", str(video), "--out", str(tmp_path / "x.npy"), "--clip-seconds", "2"]
    res = CliRunner().invoke(app, [*args, "--overlap-seconds", "2"])
    assert res.exit_code == 2 and "overlap_seconds must be in (0, clip_seconds / 2]" in res.output
    res = CliRunner().invoke(
        app, ["process", str(video), "--out", str(tmp_path / "ds"), "--overlap-seconds", "0"]
    )
    assert res.exit_code == 2 and "overlap_seconds" in res.output
    assert not (tmp_path / "x.npy").exists() and not (tmp_path / "ds").exists()


@needs_model
def test_cli_static_video_in_clips(tmp_path):
    rng = np.random.default_rng(1)
    base = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    video = write_video(tmp_path / "still.mp4", [base] * 30, fps=10.0)
    out = tmp_path / "ep.npy"
    args = ["motion", str(video), "--out", str(out), "--clip-seconds", "1", "--overlap-seconds", "0.3"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "4 clips: [0, 10), [7, 17), [14, 24), [21, 30)" in res.output
    ep = read_episode(out)
    assert ep.num_frames == 30 and np.array_equal(ep.video_decode_frame, np.arange(30))
    assert np.allclose(ep.extrinsics, np.eye(4)) and not ep.kept("right").any()


def _relative_motion(ext: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``(n, 3, 3)`` and camera displacements ``(n, 3)`` (in the first camera's frame) of
    ``frames`` relative to ``frames[0]``: comparable across different world frames."""
    c2w = np.linalg.inv(ext[frames])
    rel = np.linalg.inv(c2w[0]) @ c2w
    return rel[:, :3, :3], rel[:, :3, 3]


@needs_model
@pytest.mark.slow
def test_hawor_clips_agree_with_single_run(hawor_video_path, tmp_path):
    """The 121-frame HaWoR kitchen video (30 fps, turning and walking camera) as 3 clips of 2 s (0.5 s
    overlap) against one run over the whole video. The single run's SfM registers only part of the
    video (frames before its first registered frame are held still), so the camera paths are compared
    on the frames it registered, relative to the first of them: rotations within a few degrees, the
    path length within the per-clip metric scale errors (±20 % each, `handvla.perception.scale`)."""
    from handvla.episodes import check_episode_file, write_episode
    from handvla.geometry import geodesic_angle
    from handvla.labeling import MotionOptions, label_motion

    single = label_motion(hawor_video_path)
    res = label_motion(hawor_video_path, MotionOptions(clip_seconds=2.0, overlap_seconds=0.5))
    ep = res.episode
    assert [(c.span.start, c.span.stop) for c in res.clips] == [(0, 60), (45, 105), (90, 121)]
    write_episode(tmp_path / "ep.npy", ep)
    check = check_episode_file(tmp_path / "ep.npy")
    assert check.valid, check.problems
    assert ep.num_frames == single.episode.num_frames == 121
    assert np.array_equal(ep.video_decode_frame, np.arange(121))
    for clip in res.clips[1:]:
        a = clip.alignment
        print(f"clip [{clip.span.start}, {clip.span.stop}): {a.overlap_frames} frames, "
              f"residual {a.rotation_residual_deg:.2f} deg {a.center_residual:.3f} m, "
              f"scale ratio {a.measured_scale}")  # fmt: skip
    frames = np.flatnonzero(single.poses.registered)
    r_single, d_single = _relative_motion(single.episode.extrinsics, frames)
    r_clips, d_clips = _relative_motion(ep.extrinsics, frames)
    rot = np.degrees(geodesic_angle(r_clips, r_single))
    length = [np.linalg.norm(np.diff(d, axis=0), axis=1).sum() for d in (d_single, d_clips)]
    print(f"single registered {frames.size} frames ({frames[0]}..{frames[-1]}), composed registered "
          f"{int(res.poses.registered.sum())}; relative rotation vs single: median {np.median(rot):.2f} "
          f"max {rot.max():.2f} deg; path on those frames single {length[0]:.3f} m composed "
          f"{length[1]:.3f} m; whole path single {single.episode.total_transl_dist:.3f} m composed "
          f"{ep.total_transl_dist:.3f} m; K {single.K_work[0, 0]:.1f} vs {res.K_work[0, 0]:.1f}")  # fmt: skip
    # real SfM of 2 s clips on a fast-turning camera: clips disagree by a few degrees / centimetres
    assert all(c.alignment.rotation_residual_deg < 10.0 for c in res.clips[1:])
    assert all(c.alignment.center_residual < 0.3 for c in res.clips[1:])
    assert np.median(rot) < 5.0
    assert length[1] == pytest.approx(length[0], rel=0.5)
    assert res.K_work[0, 0] == pytest.approx(single.K_work[0, 0], rel=0.1)
    assert ep.kept("right").sum() >= 0.8 * single.episode.kept("right").sum()


def _panning(height: int, width: int, n: int, seed: int = 0) -> list[np.ndarray]:
    """A textured scene the camera pans across (2 px per frame), no hands."""
    rng = np.random.default_rng(seed)
    texture = rng.integers(0, 255, (height // 4 + 1, (width + 2 * n) // 4 + 1, 3), dtype=np.uint8)
    scene = np.kron(texture, np.ones((4, 4, 1), np.uint8))[:height]
    return [np.ascontiguousarray(scene[:, 2 * t : 2 * t + width]) for t in range(n)]


@needs_model
@pytest.mark.parametrize(
    ("name", "height", "width", "n", "pts"),
    [
        ("three_frames", 120, 160, 3, None),
        ("portrait_odd", 241, 135, 12, None),
        ("variable_rate", 120, 160, 12, [0, 30, 70, 100, 160, 190, 200, 240, 300, 310, 350, 400]),
    ],
)
def test_cli_awkward_videos(tmp_path, name, height, width, n, pts):
    kwargs = {"pts": pts, "time_base": Fraction(1, 1000)} if pts else {}
    video = write_video(tmp_path / f"{name}.mp4", _panning(height, width, n), fps=30.0, **kwargs)
    out = tmp_path / "ep.npy"
    res = CliRunner().invoke(app, ["motion", str(video), "--out", str(out)])
    assert res.exit_code == 0, res.output
    ep = read_episode(out)
    assert ep.num_frames == n and np.isfinite(ep.extrinsics).all()
    assert ep.intrinsics[0, 2] == pytest.approx(width / 2, abs=1.0)  # K at the video's own size
    assert ep.intrinsics[1, 2] == pytest.approx(height / 2, abs=1.0)
    assert not ep.kept("right").any() and not ep.kept("left").any()


def test_cli_truncated_file(tmp_path):
    video = write_video(tmp_path / "whole.mp4", _panning(120, 160, 30), fps=30.0)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    res = CliRunner().invoke(app, ["motion", str(cut), "--out", str(tmp_path / "x.npy")])
    assert res.exit_code == 2 and "cut.mp4" in res.output and "Traceback" not in res.output
