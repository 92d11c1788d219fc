import json
import shutil

import numpy as np
from typer.testing import CliRunner

from handvla.actions.normalization import Statistics
from handvla.cli import app
from handvla.episodes.demo import make_demo_dataset

runner = CliRunner()
OFFICIAL_INSTRUCTIONS = {
    f"Left hand: None. Right hand: {c}."
    for c in ["Pick up the spray bottle", "Grasp the spray bottle", "Lift the spray bottle",
              "Take the spray bottle", "Hold the spray bottle"]
}  # fmt: skip


def test_sample_json_matches_the_worked_example(example_episode_path):
    result = runner.invoke(
        app, ["episodes", "sample", str(example_episode_path), "--frame", "0", "--no-augment", "--json"]
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert set(out) == {
        "instruction",
        "action_list",
        "action_mask",
        "current_state",
        "current_state_mask",
        "fov",
    }
    assert out["instruction"] in OFFICIAL_INSTRUCTIONS
    actions, mask = np.array(out["action_list"]), np.array(out["action_mask"])
    assert actions.shape == (16, 102) and mask.shape == (16, 2)
    assert mask[:, 1].all() and not mask[:, 0].any()
    assert out["current_state_mask"] == [False, True]
    np.testing.assert_allclose(out["current_state"][61:64], [0.30189, 0.31510, 0.36067], atol=1e-4)
    np.testing.assert_allclose(
        actions[0, 51:57], [0.01383, -0.03561, 0.02978, 0.00980, 0.01381, 0.01213], atol=1e-4
    )
    np.testing.assert_allclose(out["fov"], [1.66532, 1.37897], atol=1e-4)


def test_sample_with_augmentation_and_seed(example_episode_path):
    args = ["episodes", "sample", str(example_episode_path), "--frame", "5", "--seed", "3", "--json"]
    a, b = runner.invoke(app, args), runner.invoke(app, args)
    assert a.exit_code == 0 and a.output == b.output
    out = json.loads(a.output)
    # a virtual camera: the FoV changed, depth of the wrist stays positive
    assert not np.allclose(out["fov"], [1.66532, 1.37897])
    side = 1 if out["current_state_mask"][1] else 0
    if out["current_state_mask"][side]:
        assert out["current_state"][61 * side + 2] > 0


def test_sample_bad_frame_is_a_clear_error(tmp_path):
    make_demo_dataset(tmp_path / "d", num_episodes=1, num_frames=10)
    episode = next((tmp_path / "d" / "episodic_annotations").glob("*.npy"))
    result = runner.invoke(app, ["episodes", "sample", str(episode), "--frame", "99"])
    assert result.exit_code == 2 and "outside the episode" in result.output


def test_stats_compute_on_the_official_example(tmp_path, example_episode_path):
    folder = tmp_path / "example"
    folder.mkdir()
    (folder / example_episode_path.name).symlink_to(example_episode_path)
    out = tmp_path / "stats.json"
    result = runner.invoke(app, ["stats", "compute", str(folder), "--out", str(out)])
    assert result.exit_code == 0, result.output
    stats = Statistics.load(out, kind="human")
    # flips in expectation: left and right statistics mirror each other (x and the rotation's y, z)
    np.testing.assert_allclose(stats.state_mean[0], -stats.state_mean[61])
    np.testing.assert_allclose(stats.state_mean[1:3], stats.state_mean[62:64])
    np.testing.assert_allclose(stats.action_std[:51], stats.action_std[51:])
    assert stats.num_traj == 1


def test_stats_compute_on_a_generated_dataset(tmp_path):
    make_demo_dataset(tmp_path / "d", num_episodes=3, num_frames=20)
    out = tmp_path / "s.json"
    result = runner.invoke(app, ["stats", "compute", str(tmp_path / "d"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert Statistics.load(out).kind == "human"


def test_stats_compute_refuses_an_empty_directory(tmp_path):
    result = runner.invoke(app, ["stats", "compute", str(tmp_path), "--out", str(tmp_path / "s.json")])
    assert result.exit_code == 2 and "no episodes" in result.output
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_validate_rejects_a_planted_pickle_without_running_it(tmp_path, example_episode_path):
    import os
    import pickle

    marker = tmp_path / "pwned"

    class RunsACommand:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.npy"
    with open(evil, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump(RunsACommand(), f, protocol=3)
    result = runner.invoke(app, ["episodes", "validate", str(evil), str(example_episode_path)])
    assert result.exit_code == 1
    assert (
        "INVALID" in result.output
        and "evil.npy" in result.output
        and "os.system" in result.output.replace("posix", "os")
    )
    assert "1 valid, 1 invalid" in result.output
    assert not marker.exists()
