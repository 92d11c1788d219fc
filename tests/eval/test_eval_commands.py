import json

import numpy as np
import pytest
from typer.testing import CliRunner

from handvla.actions.trajectory import HandTrajectory
from handvla.cli import app
from handvla.data.demo_videos import make_video_dataset
from handvla.eval.grasp_bench import HandState, write_item
from handvla.eval.offline import chunk_errors
from handvla.geometry import axis_angle_to_matrix
from handvla.model.checkpoints import init_model

runner = CliRunner()


def _traj(offset_m=0.0, angle=0.0, K=1):
    P = 17
    transl = np.stack([np.linspace(0, 0.16, P), np.zeros(P), np.full(P, 0.5)], axis=1)
    rot = np.broadcast_to(axis_angle_to_matrix(np.array([0, 0, angle])), (P, 3, 3))
    fingers = np.zeros((P, 45))
    t = transl + [offset_m, 0, 0]
    return HandTrajectory(np.stack([t] * K), np.stack([rot] * K), np.stack([fingers] * K))


def test_chunk_errors_known_answers():
    gt = _traj()
    gt = HandTrajectory(gt.transl[0], gt.rot[0], gt.finger_euler[0])
    pred = _traj(offset_m=0.02, angle=np.deg2rad(10), K=2)
    kp_pred = np.zeros((2, 17, 21, 3))
    kp_gt = np.zeros((17, 21, 3))
    kp_pred[..., :, 0] = 0.003  # every keypoint 3 mm off
    errors = chunk_errors(pred, gt, 8, kp_pred, kp_gt)
    np.testing.assert_allclose(errors["ade_cm"], [2.0, 2.0])
    np.testing.assert_allclose(errors["fde_cm"], [2.0, 2.0])
    np.testing.assert_allclose(errors["rot_deg"], [10.0, 10.0])
    np.testing.assert_allclose(errors["finger_deg"], [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(errors["tip_mm"], [3.0, 3.0])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return init_model("tiny", tmp_path_factory.mktemp("m") / "tiny")


def test_eval_offline_on_a_generated_dataset(tmp_path, tiny):
    make_video_dataset(tmp_path / "d", num_episodes=2, num_frames=20)
    out = tmp_path / "results.json"
    result = runner.invoke(app, ["eval", "offline", "--model", str(tiny), "--data", str(tmp_path / "d"),
                                 "--max-samples", "3", "--samples", "2", "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    results = json.loads(out.read_text())
    assert (
        results["summary"]
        and results["per_episode"]
        and len({(r["episode"], r["frame"]) for r in results["samples"]}) == 3
    )
    metrics = results["summary"]["all"]
    for name in ("ade_cm", "fde_cm", "rot_deg", "finger_deg", "tip_mm"):
        assert metrics[f"{name}_best"] <= metrics[f"{name}_mean"] + 1e-9
    assert results["settings"]["seed"] == 0 and results["versions"]["handvla"]


def test_bench_grasp_runs_and_reports_the_baseline(tmp_path, tiny):
    state = {
        "right": HandState(
            np.array([0.0, 0.05, 0.45]),
            np.eye(3),
            np.broadcast_to(np.eye(3), (15, 3, 3)).copy(),
            np.zeros(10),
        )
    }
    ball = np.array([0.0, 0.05, 0.6]) + 0.02 * np.random.default_rng(0).normal(size=(200, 3))
    image = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    for k in range(2):
        instruction = "Left hand: None. Right hand: Grasp the ball."
        write_item(tmp_path / "bench", f"item{k}", image, instruction, "right", (70.0, 55.0), state, ball)
    out = tmp_path / "grasp.json"
    result = runner.invoke(
        app, ["bench", "grasp", "--model", str(tiny), "--bench", str(tmp_path / "bench"), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    results = json.loads(out.read_text())
    assert results["score"]["items"] == 2 and results["initial_position_baseline"]["items"] == 2
    # both items start identically: the baseline is the same distance for both
    assert results["items"][0]["initial_m"] == pytest.approx(results["items"][1]["initial_m"])
    (tmp_path / "bench" / "item0" / "object_points.npy").unlink()
    result = runner.invoke(
        app, ["bench", "grasp", "--model", str(tiny), "--bench", str(tmp_path / "bench"), "--out", str(out)]
    )
    assert result.exit_code == 2 and "item0" in result.output
