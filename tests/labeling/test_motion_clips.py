"""Long videos as clips: planning, cross-fade weights, and recomposition of generated clips with known
answers (a camera path and a hand cut into overlapping clips, each in its own first-camera frame)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handvla.geometry import geodesic_angle, invert_se3, make_se3, transform_points
from handvla.labeling.motion_clips import (
    ClipSpan,
    blend_joints,
    compose_extrinsics,
    crossfade_weights,
    frame_owners,
    plan_clips,
)


def spans_of(plan: list[ClipSpan]) -> list[tuple[int, int]]:
    return [(s.start, s.stop) for s in plan]


def test_plan_short_video_is_one_clip():
    assert spans_of(plan_clips(121, 30.0)) == [(0, 121)]
    assert spans_of(plan_clips(600, 30.0)) == [(0, 600)]  # exactly one clip long
    assert spans_of(plan_clips(1, 30.0, clip_seconds=1.0, overlap_seconds=0.5)) == [(0, 1)]


def test_plan_exact_multiple_and_remainders():
    # L = 60, O = 15: clips start every 45 frames
    assert spans_of(plan_clips(150, 30.0, 2.0, 0.5)) == [(0, 60), (45, 105), (90, 150)]
    # 5 frames past the second clip: a 20-frame final clip (< L / 2) is absorbed by the previous one
    assert spans_of(plan_clips(110, 30.0, 2.0, 0.5)) == [(0, 60), (45, 110)]
    # a final clip of exactly L / 2 frames is kept
    assert spans_of(plan_clips(120, 30.0, 2.0, 0.5)) == [(0, 60), (45, 105), (90, 120)]
    # one frame more than a clip: absorbed into a single clip
    assert spans_of(plan_clips(61, 30.0, 2.0, 0.5)) == [(0, 61)]
    # the default: 20 s clips, 2 s overlap
    assert spans_of(plan_clips(30 * 50, 30.0)) == [(0, 600), (540, 1140), (1080, 1500)]


@pytest.mark.parametrize(
    ("clip", "overlap", "message"),
    [(2.0, 2.0, "overlap_seconds must be in"), (2.0, 3.0, "overlap_seconds must be in"),
     (2.0, 1.5, "only consecutive clips overlap"), (2.0, 0.0, "overlap_seconds must be in"),
     (0.0, 0.0, "clip_seconds must be > 0"), (-1.0, 0.5, "clip_seconds must be > 0")],
)  # fmt: skip
def test_plan_rejects_bad_options(clip, overlap, message):
    with pytest.raises(ValueError, match=message):
        plan_clips(1000, 30.0, clip, overlap)


def test_crossfade_weights():
    plan = [ClipSpan(0, 10), ClipSpan(7, 20)]
    w = crossfade_weights(plan, 20)
    np.testing.assert_allclose(w.sum(axis=0), 1.0)
    np.testing.assert_allclose(w[1, 7:10], [0.25, 0.5, 0.75])
    np.testing.assert_allclose(w[0, 7:10], [0.75, 0.5, 0.25])
    assert (w[0, :7] == 1).all() and (w[1, 10:] == 1).all() and (w[0, 10:] == 0).all()
    np.testing.assert_array_equal(frame_owners(plan, 20)[6:10], [0, 0, 0, 1])


def test_blend_joints_weights_and_kept():
    plan = [ClipSpan(0, 10), ClipSpan(7, 20)]
    a = np.zeros((10, 21, 3))
    b = np.ones((13, 21, 3))
    ka, kb = np.ones(10, bool), np.ones(13, bool)
    kb[1] = False  # frame 8: only the first clip keeps the hand
    ka[9] = False  # frame 9: only the second
    ka[:3] = False  # frames 0-2: nobody
    joints, kept = blend_joints(plan, [a, b], [ka, kb])
    assert not kept[:3].any() and kept[3:].all()
    np.testing.assert_allclose(joints[7, 0], 0.25)  # cross-fade
    np.testing.assert_allclose(joints[8, 0], 0.0)  # the keeping clip alone
    np.testing.assert_allclose(joints[9, 0], 1.0)
    assert (joints[:3] == 0).all()


def _camera_path(T: int, static: slice | None = None) -> np.ndarray:
    """World→camera extrinsics (T, 4, 4) of a turning, walking camera, identity at frame 0."""
    t = np.linspace(0.0, 1.0, T)
    if static is not None:  # the camera stands still over `static`
        t[static] = t[static.start]
        t[static.stop :] -= t[static.stop] - t[static.start]
    rotvec = np.stack([0.3 * np.sin(3 * t), 1.2 * t, 0.2 * t**2], axis=1)
    centres = np.stack([1.5 * t, 0.1 * np.sin(5 * t), 0.6 * t**2], axis=1)
    c2w = make_se3(Rotation.from_rotvec(rotvec).as_matrix(), centres)
    return invert_se3(invert_se3(c2w[0]) @ c2w)


def _hand_path(T: int) -> np.ndarray:
    """World joints (T, 21, 3): a rigid hand-sized point set moving in front of the cameras."""
    rng = np.random.default_rng(3)
    shape = rng.normal(scale=0.04, size=(21, 3))
    t = np.linspace(0.0, 1.0, T)[:, None]
    wrist = np.concatenate([0.8 * t, 0.1 * np.cos(4 * t), 0.5 + 0.3 * t], axis=1)
    return wrist[:, None, :] + shape


def _split(ext: np.ndarray, plan: list[ClipSpan], scales: list[float]) -> list[np.ndarray]:
    """Each clip's extrinsics in its own world (its first camera), translations divided by its scale."""
    out = []
    for span, scale in zip(plan, scales, strict=True):
        clip = ext[span.start : span.stop] @ invert_se3(ext[span.start])
        clip[:, :3, 3] /= scale
        out.append(clip)
    return out


def _assert_same_cameras(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> None:
    assert np.degrees(geodesic_angle(a[:, :3, :3], b[:, :3, :3])).max() < tol
    np.testing.assert_allclose(invert_se3(a)[:, :3, 3], invert_se3(b)[:, :3, 3], atol=tol)


def test_recompose_known_trajectory_and_hand():
    T = 130
    plan = plan_clips(T, 30.0, clip_seconds=2.0, overlap_seconds=0.5)
    assert len(plan) == 3
    ext = _camera_path(T)
    world = _hand_path(T)
    cam = transform_points(ext, world)  # metric camera-space joints: what each clip lifts
    # the middle clip has no metric scale of its own: its translations are in SfM units (x 1/0.37)
    clips = _split(ext, plan, [1.0, 0.37, 1.0])
    cameras = compose_extrinsics(plan, clips, [True, False, True])
    alignments = cameras.alignments
    _assert_same_cameras(cameras.extrinsics, ext)
    assert cameras.registered.all()
    assert alignments[1].scale == pytest.approx(0.37) and alignments[2].scale == 1.0
    assert alignments[2].measured_scale == pytest.approx(1.0)  # metric clips agree: ratio 1
    for a in alignments[1:]:
        assert a.overlap_frames == 15 and a.rotation_residual_deg < 1e-6 and a.center_residual < 1e-9
    c2w = invert_se3(cameras.extrinsics)
    per_clip = [transform_points(c2w[s.start : s.stop], cam[s.start : s.stop]) for s in plan]
    joints, kept = blend_joints(plan, per_clip, [np.ones(s.num_frames, bool) for s in plan])
    assert kept.all()
    np.testing.assert_allclose(joints, world, atol=1e-9)


def test_recompose_mixed_static_and_moving_clips():
    T = 100
    plan = plan_clips(T, 30.0, clip_seconds=40 / 30, overlap_seconds=10 / 30)
    assert [(s.start, s.stop) for s in plan] == [(0, 40), (30, 70), (60, 100)]
    ext = _camera_path(T, static=slice(30, 70))
    clips = _split(ext, plan, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(clips[1], np.tile(np.eye(4), (40, 1, 1)), atol=1e-12)  # a static clip
    clips[1] = np.tile(np.eye(4), (40, 1, 1))
    cameras = compose_extrinsics(plan, clips, [True, True, True])
    _assert_same_cameras(cameras.extrinsics, ext)
    assert cameras.alignments[2].measured_scale is None  # a still overlap cannot tell the scale


def test_recompose_noisy_clips_cross_fade():
    """Clips disagreeing by small errors: the composed path stays within them, and continuous."""
    T = 130
    plan = plan_clips(T, 30.0, clip_seconds=2.0, overlap_seconds=0.5)
    ext = _camera_path(T)
    rng = np.random.default_rng(0)
    clips = []
    for clip in _split(ext, plan, [1.0, 1.0, 1.0]):
        noise = make_se3(Rotation.from_rotvec(rng.normal(scale=2e-3, size=(len(clip), 3))).as_matrix(),
                         rng.normal(scale=2e-3, size=(len(clip), 3)))  # fmt: skip
        clips.append(noise @ clip)
    cameras = compose_extrinsics(plan, clips, [True, True, True])
    video = cameras.extrinsics
    for a in cameras.alignments[1:]:
        assert 0 < a.rotation_residual_deg < 0.5 and 0 < a.center_residual < 0.02
    err = np.linalg.norm(invert_se3(video)[:, :3, 3] - invert_se3(ext)[:, :3, 3], axis=1)
    assert err.max() < 0.03
    steps = np.linalg.norm(np.diff(invert_se3(video)[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.03  # no jump at the clip boundaries (true steps are ~0.012 m)


def test_recompose_prefers_estimated_poses_and_bridges_gaps():
    """Clip 0 did not register frames 40-49 and 55-59, clip 1 (from frame 45) its first 5 frames (their
    interpolated poses are wrong here): the alignment uses frames 50-54, estimated by both, the video
    takes clip 1's poses on 55-59, and frames 40-49 (estimated by no clip) are interpolated between
    frames 39 and 50."""
    T = 130
    plan = plan_clips(T, 30.0, clip_seconds=2.0, overlap_seconds=0.5)
    ext = _camera_path(T)
    clips = _split(ext, plan, [1.0, 1.0, 1.0])
    known = [np.ones(s.num_frames, bool) for s in plan]
    known[0][40:50] = known[0][55:] = False
    clips[0][40:50] = clips[0][39]
    clips[0][55:] = clips[0][54]
    known[1][:5] = False
    clips[1][:5] = clips[1][5]
    clips[1] = clips[1] @ invert_se3(clips[1][0])  # its world is still its first (held) camera
    cameras = compose_extrinsics(plan, clips, [True, True, True], known)
    assert cameras.alignments[1].overlap_frames == 5 and cameras.alignments[1].gap_frames == 0
    assert cameras.alignments[1].rotation_residual_deg < 1e-6
    gap = np.zeros(T, bool)
    gap[40:50] = True
    np.testing.assert_array_equal(cameras.registered, ~gap)
    _assert_same_cameras(cameras.extrinsics[~gap], ext[~gap], tol=1e-8)
    got, want = invert_se3(cameras.extrinsics[gap]), invert_se3(ext[gap])
    assert np.linalg.norm(got[:, :3, 3] - want[:, :3, 3], axis=1).max() < 5e-3  # linear vs curved path
    assert np.degrees(geodesic_angle(got[:, :3, :3], want[:, :3, :3])).max() < 0.5


def test_align_on_the_frames_nearest_to_estimates():
    """Clip 0 registered up to frame 52, clip 1 from frame 54 (both hold their poses beyond): the
    alignment uses frames 52-54, 2 frames from estimates in both clips."""
    T = 130
    plan = plan_clips(T, 30.0, clip_seconds=2.0, overlap_seconds=0.5)
    clips = _split(_camera_path(T), plan, [1.0, 1.0, 1.0])
    known = [np.ones(s.num_frames, bool) for s in plan]
    known[0][53:] = False
    clips[0][53:] = clips[0][52]
    known[1][:9] = False
    clips[1][:9] = clips[1][9]
    a = compose_extrinsics(plan, clips, [True, True, True], known).alignments[1]
    assert a.overlap_frames == 3 and a.gap_frames == 2
