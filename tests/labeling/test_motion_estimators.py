"""Motion labeling with estimators chosen by name: upstream-format files (HaWoR, MegaSaM) written from a
known episode are imported by ``handvla motion`` and the episode comes back; mixed runs (MegaSaM poses
with MediaPipe hands, HaWoR hands with COLMAP poses); the registry (names, YAML, entry points)."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import numpy as np
import pytest
from hand_model import needs_model
from typer.testing import CliRunner
from upstream_formats import (
    episode_cam_hands,
    hawor_params,
    mano_joints,
    rebased,
    write_hawor,
    write_hawor_world,
    write_megasam,
)

from handvla.cli import app
from handvla.episodes import make_synthetic_episode, read_episode
from handvla.geometry import geodesic_angle, invert_se3, resize_intrinsics
from handvla.hands import load_mano_model, write_synthetic_mano
from handvla.perception import estimators as est_module
from handvla.perception.estimators import (
    ESTIMATOR_GROUP,
    EstimatorError,
    EstimatorSettings,
    EstimatorSpec,
    build_estimators,
    read_estimators_file,
)
from handvla.video.writer import write_video

MM = 1e-3
DEG = 0.01
SIZE = (240, 320)  # generated video (height, width)


def angle_deg(A, B):
    return np.degrees(geodesic_angle(A, B))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """A generated episode (both hands, nonzero shapes), its gray video, MANO files and upstream files."""
    root = tmp_path_factory.mktemp("upstream")
    ep = make_synthetic_episode(40, seed=5, both_hands=True, unkept_frames=(7, 8))
    rng = np.random.default_rng(11)
    hands = episode_cam_hands(ep, {"left": rng.normal(0, 1, 10), "right": rng.normal(0, 1, 10)})
    write_synthetic_mano(root / "mano", np.random.default_rng(3))
    mano = load_mano_model(root / "mano")
    video = write_video(root / "clip.mp4", [np.full((*SIZE, 3), 128, np.uint8)] * ep.num_frames, fps=30.0)
    K = resize_intrinsics(ep.intrinsics, SIZE)
    write_hawor(root / "hawor" / "clip", hands, mano, focal=float(K[0, 0]))
    write_megasam(root / "clip_droid.npz", ep.extrinsics, K, SIZE, scale=0.37)
    write_megasam(root / "clip_metric.npz", ep.extrinsics, K, SIZE, scale=1.0)
    return {"root": root, "ep": ep, "hands": hands, "mano": mano, "video": video, "K": K}


def run_motion(args):
    res = CliRunner().invoke(app, ["motion", *map(str, args)])
    assert res.exit_code == 0, res.output
    return res


def check_cameras(ep, ref_extrinsics, scale=1.0):
    ref = rebased(ref_extrinsics)
    assert angle_deg(ep.extrinsics[:, :3, :3], ref[:, :3, :3]).max() <= DEG
    assert np.abs(ep.extrinsics[:, :3, 3] / scale - ref[:, :3, 3]).max() <= MM


def check_hands_cam(ep, hands, mano):
    for side, hand in hands.items():
        track = ep.hand(side)
        k = hand.kept
        assert np.array_equal(track.kept, k), side
        if not k.any():
            continue
        assert angle_deg(track.global_orient_camspace[k], hand.global_orient[k]).max() <= DEG
        assert angle_deg(track.hand_pose[k], hand.hand_pose[k]).max() <= DEG
        assert np.abs(track.joints_camspace[k, 0] - hand.wrist[k]).max() <= MM
        assert np.allclose(track.beta, hand.beta)
        p = hawor_params(hand, side, mano)
        expected = mano_joints(mano, side, p["root"][k], p["pose"][k], p["transl"][k], p["betas"][k])
        kin = ~np.isnan(expected[0, :, 0])
        assert np.abs(track.joints_camspace[k][:, kin] - expected[:, kin]).max() <= MM


def test_done_when_megasam_poses_and_hawor_hands(generated, tmp_path):
    """``handvla motion VIDEO --poses megasam:FILE --hands hawor:DIR --mano DIR`` reproduces the episode."""
    g = generated
    out = tmp_path / "ep.npy"
    res = run_motion([
        g["video"], "--out", out, "--poses", f"megasam:{g['root'] / 'clip_droid.npz'}",
        "--hands", f"hawor:{g['root'] / 'hawor' / 'clip'}", "--mano", g["root"] / "mano",
    ])  # fmt: skip
    assert "K from megasam" in res.output
    ep = read_episode(out)
    assert np.abs(ep.intrinsics - g["K"]).max() <= 1e-6
    # MegaSaM's units (0.37 per metre): no scene point here for the hand-depth scale, so none is applied
    check_cameras(ep, g["ep"].extrinsics, scale=0.37)
    check_hands_cam(ep, g["hands"], g["mano"])


def test_metric_megasam_in_clips_gives_the_world_back(generated, tmp_path):
    g = generated
    out = tmp_path / "ep.npy"
    run_motion([
        g["video"], "--out", out, "--poses", f"megasam:{g['root'] / 'clip_metric.npz'}?metric",
        "--hands", f"hawor:{g['root'] / 'hawor' / '{stem}'}", "--mano", g["root"] / "mano",
        "--clip-seconds", "0.6", "--overlap-seconds", "0.2",
    ])  # fmt: skip
    ep = read_episode(out)
    check_cameras(ep, g["ep"].extrinsics)
    check_hands_cam(ep, g["hands"], g["mano"])
    world_ref = rebased(g["ep"].extrinsics)
    for side in ("left", "right"):
        k = g["hands"][side].kept
        ref = np.einsum("tji,tj->ti", world_ref[:, :3, :3], g["hands"][side].wrist - world_ref[:, :3, 3])
        assert np.abs(ep.hand(side).transl_worldspace[k] - ref[k]).max() <= MM


def test_estimators_file_with_templates(generated, tmp_path):
    g = generated
    spec = tmp_path / "estimators.yaml"
    spec.write_text(
        f"poses: megasam:{g['root']}/{{stem}}_metric.npz?metric\nhands: hawor:{g['root']}/hawor/{{stem}}\n"
        f"mano: {g['root'] / 'mano'}\n"
    )
    out = tmp_path / "ep.npy"
    run_motion([g["video"], "--out", out, "--estimators", spec])
    check_cameras(read_episode(out), g["ep"].extrinsics)


@needs_model
def test_mixed_megasam_poses_mediapipe_hands_generated(generated, tmp_path):
    g = generated
    out = tmp_path / "ep.npy"
    res = run_motion([g["video"], "--out", out, "--poses", f"megasam:{g['root'] / 'clip_metric.npz'}?metric"])
    ep = read_episode(out)
    check_cameras(ep, g["ep"].extrinsics)
    assert "no hands" in res.output and not ep.kept("right").any()


def test_mixed_hawor_hands_static_camera_generated(generated, tmp_path):
    """HaWoR hands with the default (COLMAP) poses: the gray clip is static, so the cameras are the
    identity and the hands are HaWoR's."""
    g = generated
    out = tmp_path / "ep.npy"
    res = run_motion(
        [
            g["video"],
            "--out",
            out,
            "--hands",
            f"hawor:{g['root'] / 'hawor' / 'clip'}",
            "--mano",
            g["root"] / "mano",
        ]
    )
    assert "static" in res.output
    ep = read_episode(out)
    assert np.allclose(ep.extrinsics, np.eye(4))
    check_hands_cam(ep, g["hands"], g["mano"])


@pytest.fixture
def official(example_episode_path, tmp_path):
    ep = read_episode(example_episode_path)
    video = example_episode_path.parent / "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4"
    size = (368, 480)
    K = resize_intrinsics(ep.intrinsics, size)
    mano_dir = tmp_path / "mano"
    write_synthetic_mano(mano_dir, np.random.default_rng(3))
    mano = load_mano_model(mano_dir)
    hands = episode_cam_hands(ep, {"right": np.linspace(-1.0, 1.0, 10)})
    write_hawor(tmp_path / "hawor", hands, mano, focal=float(K[0, 0]))
    write_megasam(tmp_path / "ex_droid.npz", ep.extrinsics, K, size, scale=0.37)
    return {
        "ep": ep,
        "video": video,
        "K": K,
        "mano_dir": mano_dir,
        "mano": mano,
        "hands": hands,
        "dir": tmp_path,
    }


def test_official_example_from_upstream_files(official, tmp_path):
    o = official
    out = tmp_path / "ep.npy"
    run_motion([
        o["video"], "--out", out, "--poses", f"megasam:{o['dir'] / 'ex_droid.npz'}?metric",
        "--hands", f"hawor:{o['dir'] / 'hawor'}", "--mano", o["mano_dir"],
    ])  # fmt: skip
    ep = read_episode(out)
    # ?metric on a file of scale 0.37: the cameras keep MegaSaM's units, as declared
    check_cameras(ep, o["ep"].extrinsics, scale=0.37)
    check_hands_cam(ep, o["hands"], o["mano"])
    assert np.abs(ep.intrinsics - o["K"]).max() <= 1e-6


@needs_model
def test_official_mixed_megasam_poses_mediapipe_hands(official, tmp_path):
    o = official
    out = tmp_path / "ep.npy"
    res = run_motion([o["video"], "--out", out, "--poses", f"megasam:{o['dir'] / 'ex_droid.npz'}"])
    ep = read_episode(out)
    assert ep.kept("right").sum() >= 20
    # not declared metric: the hand-depth scale (triangulated KLT points + MediaPipe hands) is applied
    scale = np.linalg.norm(ep.extrinsics[-1, :3, 3]) / np.linalg.norm(rebased(o["ep"].extrinsics)[-1, :3, 3])
    check_cameras(ep, o["ep"].extrinsics, scale=scale)
    assert "K from megasam" in res.output


def test_official_mixed_hawor_hands_colmap_poses(official, tmp_path):
    o = official
    out = tmp_path / "ep.npy"
    res = run_motion(
        [o["video"], "--out", out, "--hands", f"hawor:{o['dir'] / 'hawor'}", "--mano", o["mano_dir"]]
    )
    assert "moving" in res.output
    ep = read_episode(out)
    check_hands_cam(ep, o["hands"], o["mano"])
    rel = lambda R: R[1:] @ np.swapaxes(R[:-1], 1, 2)  # noqa: E731
    err = angle_deg(rel(ep.extrinsics[:, :3, :3]), rel(o["ep"].extrinsics[:, :3, :3]))
    assert np.median(err) < 0.3


def test_cli_errors_name_the_problem(generated, tmp_path, monkeypatch):
    g = generated
    base = ["motion", str(g["video"]), "--out", str(tmp_path / "x.npy")]
    monkeypatch.delenv("HANDVLA_MANO", raising=False)
    res = CliRunner().invoke(app, [*base, "--hands", f"hawor:{g['root'] / 'hawor' / 'clip'}"])
    assert res.exit_code == 2 and "needs the MANO hand model: pass --mano" in res.output
    res = CliRunner().invoke(app, [*base, "--hands", "openpose"])
    assert res.exit_code == 2 and "unknown estimator 'openpose' (known: hawor, mediapipe" in res.output
    res = CliRunner().invoke(app, [*base, "--poses", f"megasam:{tmp_path / 'none.npz'}"])
    assert res.exit_code == 2 and "none.npz does not exist" in res.output
    res = CliRunner().invoke(app, [*base, "--poses", f"megasam:{g['root'] / 'clip_droid.npz'}?metrc"])
    assert res.exit_code == 2 and "unknown flag ['metrc'] (known: ?metric)" in res.output
    short = write_video(tmp_path / "short.mp4", [np.full((*SIZE, 3), 128, np.uint8)] * 10, fps=30.0)
    res = CliRunner().invoke(
        app,
        [
            "motion",
            str(short),
            "--out",
            str(tmp_path / "x.npy"),
            "--poses",
            f"megasam:{g['root'] / 'clip_droid.npz'}",
        ],
    )
    assert res.exit_code == 2 and "40 camera poses for a video of 10 decoded frames" in res.output


def test_spec_parsing_and_yaml(tmp_path):
    spec = EstimatorSpec.parse("poses", "megasam:/a/b:c.npz?metric")
    assert (spec.name, spec.argument, spec.flags) == ("megasam", "/a/b:c.npz", frozenset({"metric"}))
    assert EstimatorSpec.parse("hands", "mediapipe").argument is None
    (tmp_path / "e.yaml").write_text("hands: [1, 2]\n")
    with pytest.raises(EstimatorError, match=r"\['hands'\] must be strings"):
        read_estimators_file(tmp_path / "e.yaml")
    (tmp_path / "e.yaml").write_text("hand: mediapipe\n")
    with pytest.raises(EstimatorError, match=r"unknown keys \['hand'\]"):
        read_estimators_file(tmp_path / "e.yaml")


class _ConstantIntrinsics:
    def __init__(self, focal):
        self.focal = focal

    def __call__(self, image_size, context):
        from handvla.geometry import intrinsics_matrix
        from handvla.perception.protocols import IntrinsicsResult

        h, w = image_size
        return IntrinsicsResult(K=intrinsics_matrix(self.focal, self.focal, w / 2, h / 2), source="plugin")


def plugin_factory(spec, settings):
    return _ConstantIntrinsics(float(spec.argument))


def not_an_estimator(spec, settings):
    return object()


def test_third_party_estimators_by_entry_point(monkeypatch, tmp_path):
    eps = [
        EntryPoint("intrinsics.const", f"{__name__}:plugin_factory", ESTIMATOR_GROUP),
        EntryPoint("hands.broken", f"{__name__}:not_an_estimator", ESTIMATOR_GROUP),
        EntryPoint("hands.mediapipe", f"{__name__}:not_an_estimator", ESTIMATOR_GROUP),
    ]
    monkeypatch.setattr(est_module, "entry_points", lambda group: [e for e in eps if e.group == group])
    settings = EstimatorSettings(video=tmp_path / "v.mp4", intrinsics="const:123")
    built = build_estimators(settings)
    assert isinstance(built.intrinsics, _ConstantIntrinsics) and built.intrinsics.focal == 123.0
    assert type(built.hands).__name__ == "MediaPipeClipHands"  # a built-in name is not overridden
    with pytest.raises(EstimatorError, match="object does not implement HandEstimator"):
        build_estimators(EstimatorSettings(video=tmp_path / "v.mp4"), hands="broken")


def test_process_with_estimator_templates(generated, tmp_path):
    g = generated
    res = CliRunner().invoke(
        app,
        [
            "process", str(g["video"]), "--out", str(tmp_path / "ds"),
            "--poses", f"megasam:{g['root']}/{{stem}}_metric.npz?metric",
            "--hands", f"hawor:{g['root']}/hawor/{{stem}}", "--mano", str(g["root"] / "mano"),
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert ": done, " in res.output and "failed" not in res.output
    motion = read_episode(tmp_path / "ds" / "work" / "clip" / "motion.npy")
    check_cameras(motion, g["ep"].extrinsics)
    check_hands_cam(motion, g["hands"], g["mano"])


def test_hawor_infilled_world_result(generated, tmp_path):
    """``hawor:DIR?infilled``: HaWoR's world result brought back through its own SLAM cameras (another
    world and scale than MegaSaM's) gives the same camera-space hands."""
    g = generated
    hawor = write_hawor(tmp_path / "clip", g["hands"], g["mano"], focal=float(g["K"][0, 0]))
    c2w = invert_se3(g["ep"].extrinsics)
    write_hawor_world(hawor, g["hands"], g["mano"], c2w, scale=1.7)
    out = tmp_path / "ep.npy"
    run_motion([
        g["video"], "--out", out, "--poses", f"megasam:{g['root'] / 'clip_metric.npz'}?metric",
        "--hands", f"hawor:{hawor}?infilled", "--mano", g["root"] / "mano",
    ])  # fmt: skip
    ep = read_episode(out)
    check_cameras(ep, g["ep"].extrinsics)
    check_hands_cam(ep, g["hands"], g["mano"])
