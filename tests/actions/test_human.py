import numpy as np
import pytest

from handvla.actions.human import hand_window, human_labels
from handvla.episodes.npy_io import read_episode_dict
from handvla.geometry import axis_angle_to_matrix, make_se3, matrix_to_euler_xyz, random_rotations


def _hands(T: int, kept_right: np.ndarray | None = None) -> dict:
    """Right hand moving +1 cm in x and turning 0.01 rad about z per frame; left hand never kept."""
    rng = np.random.default_rng(0)
    t = np.arange(T)
    right = {
        "transl_worldspace": np.stack([0.01 * t, np.zeros(T), np.full(T, 0.5)], axis=1),
        "global_orient_worldspace": axis_angle_to_matrix(np.outer(0.01 * t, [0, 0, 1.0])),
        "hand_pose": np.broadcast_to(random_rotations(15, rng), (T, 15, 3, 3)).copy(),
        "kept_frames": np.ones(T, dtype=np.int64) if kept_right is None else kept_right,
        "beta": np.arange(10.0),
    }
    left = {**right, "kept_frames": np.zeros(T, dtype=np.int64), "beta": -np.arange(10.0)}
    return {"left": left, "right": right}


def test_window_inside_and_at_the_end():
    kept = np.ones(30, dtype=int)
    w = hand_window(0, 0, 29, kept)
    np.testing.assert_array_equal(w.frames, np.arange(17))
    assert w.kept.all()
    # ends exactly on hi: the last action is a valid zero-motion action (official behaviour)
    w = hand_window(14, 0, 29, kept)
    np.testing.assert_array_equal(w.frames[-2:], [29, 29])
    assert w.kept.all()
    # past hi: out-of-range slots and the extra slot are not kept
    w = hand_window(20, 0, 29, kept)
    np.testing.assert_array_equal(w.kept[:10], True)
    np.testing.assert_array_equal(w.kept[10:], False)


def test_step_actions_with_identity_camera():
    T = 20
    extr = np.broadcast_to(np.eye(4), (T, 4, 4))
    labels = human_labels(0, extr, _hands(T), {"left": (0, T - 1), "right": (0, T - 1)})
    right = labels.actions[:, 51:]
    np.testing.assert_allclose(right[:, :3], np.tile([0.01, 0, 0], (16, 1)), atol=1e-12)
    np.testing.assert_allclose(right[:, 3:6], np.tile([0, 0, 0.01], (16, 1)), atol=1e-12)
    fingers = matrix_to_euler_xyz(_hands(T)["right"]["hand_pose"][1]).reshape(45)
    np.testing.assert_allclose(right[:, 6:], np.tile(fingers, (16, 1)))
    assert labels.action_mask[:, 1].all() and not labels.action_mask[:, 0].any()
    np.testing.assert_array_equal(labels.actions[:, :51], 0.0)
    np.testing.assert_array_equal(labels.state_mask, [False, True])
    np.testing.assert_allclose(labels.state[61:64], [0, 0, 0.5])
    np.testing.assert_array_equal(labels.state[112:122], np.arange(10.0))
    np.testing.assert_array_equal(labels.state[51:61], -np.arange(10.0))


def test_labels_are_in_the_observation_camera():
    T = 20
    rng = np.random.default_rng(3)
    extr = make_se3(random_rotations(T, rng), rng.standard_normal((T, 3)))
    f = 4
    labels = human_labels(f, extr, _hands(T), {"left": (0, T - 1), "right": (0, T - 1)})
    R, t = extr[f, :3, :3], extr[f, :3, 3]
    np.testing.assert_allclose(labels.state[61:64], R @ [0.04, 0, 0.5] + t, atol=1e-12)
    np.testing.assert_allclose(labels.actions[0, 51:54], R @ [0.01, 0, 0], atol=1e-12)
    expected_rot = R @ axis_angle_to_matrix(np.array([0, 0, 0.01])) @ R.T
    np.testing.assert_allclose(labels.actions[0, 54:57], matrix_to_euler_xyz(expected_rot), atol=1e-12)


def test_unkept_frames_invalidate_their_actions():
    T = 20
    kept = np.ones(T, dtype=np.int64)
    kept[5] = 0
    labels = human_labels(
        0, np.broadcast_to(np.eye(4), (T, 4, 4)), _hands(T, kept), {"left": (0, 19), "right": (0, 19)}
    )
    # actions 4 (4->5) and 5 (5->6) touch the unkept frame
    np.testing.assert_array_equal(np.flatnonzero(~labels.action_mask[:, 1]), [4, 5])
    np.testing.assert_array_equal(labels.actions[4:6, 51:], 0.0)


def test_sub_hand_range_limits_its_window():
    T = 20
    hands = _hands(T)
    hands["left"]["kept_frames"] = np.ones(T, dtype=np.int64)
    labels = human_labels(2, np.broadcast_to(np.eye(4), (T, 4, 4)), hands, {"left": (2, 7), "right": (0, 19)})
    # left window 2..7: actions 2->3 .. 6->7 valid (5), then out of range
    np.testing.assert_array_equal(np.flatnonzero(labels.action_mask[:, 0]), np.arange(5))


def test_official_example_worked_values(example_episode_path):
    raw = read_episode_dict(example_episode_path)
    labels = human_labels(0, raw["extrinsics"], raw, {"left": (0, 24), "right": (0, 24)})
    np.testing.assert_array_equal(labels.state_mask, [False, True])
    np.testing.assert_allclose(labels.state[61:64], [0.30189, 0.31510, 0.36067], atol=1e-5)
    np.testing.assert_allclose(labels.state[64:67], [-2.56719, 0.45880, 1.19679], atol=1e-5)
    np.testing.assert_allclose(
        labels.actions[0, 51:57], [0.01383, -0.03561, 0.02978, 0.00980, 0.01381, 0.01213], atol=1e-5
    )
    assert labels.action_mask[:, 1].all() and not labels.action_mask[:, 0].any()


@pytest.mark.parametrize("frame", [0, 9, 23])
def test_example_properties_hold_at_any_frame(example_episode_path, frame):
    raw = read_episode_dict(example_episode_path)
    labels = human_labels(frame, raw["extrinsics"], raw, {"left": (0, 24), "right": (0, 24)})
    # the summed translation deltas reach the camera-frame wrist of the last valid frame
    valid = labels.action_mask[:, 1]
    last = min(frame + int(valid.sum()), 24)  # a window ending on the last frame ends with a zero action
    R, t = raw["extrinsics"][frame, :3, :3], raw["extrinsics"][frame, :3, 3]
    end = R @ raw["right"]["transl_worldspace"][last] + t
    np.testing.assert_allclose(labels.state[61:64] + labels.actions[valid, 51:54].sum(0), end, atol=1e-9)
