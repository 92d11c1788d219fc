import numpy as np
import pytest

from handvla.actions.human import HandPoses, step_actions
from handvla.actions.trajectory import integrate_chunks, integrate_hand
from handvla.geometry import axis_angle_to_matrix, euler_xyz_to_matrix, matrix_to_euler_xyz, random_rotations


def _state(t=(0.0, 0.0, 0.5), euler=(0.0, 0.0, 0.0), fingers=None):
    fingers = np.zeros(45) if fingers is None else fingers
    return np.concatenate([t, euler, fingers])


def test_constant_translation():
    actions = np.zeros((16, 51))
    actions[:, 0] = 0.01
    traj = integrate_hand(_state(), actions)
    assert traj.transl.shape == (17, 3)
    np.testing.assert_allclose(traj.transl[:, 0], 0.01 * np.arange(17))
    np.testing.assert_allclose(traj.transl[:, 2], 0.5)
    np.testing.assert_allclose(traj.rot, np.broadcast_to(np.eye(3), (17, 3, 3)), atol=1e-12)


def test_constant_rotation_about_z_left_multiplied():
    start = euler_xyz_to_matrix(np.array([0.3, -0.2, 0.1]))
    actions = np.zeros((16, 51))
    actions[:, 5] = np.pi / 32  # Euler 'xyz' (0, 0, a) = rotation about z by a
    traj = integrate_hand(_state(euler=matrix_to_euler_xyz(start)), actions)
    for k in range(17):
        expected = axis_angle_to_matrix(np.array([0.0, 0.0, k * np.pi / 32])) @ start
        np.testing.assert_allclose(traj.rot[k], expected, atol=1e-10)
    np.testing.assert_allclose(
        traj.rot[16] @ start.T, axis_angle_to_matrix(np.array([0, 0, np.pi / 2])), atol=1e-10
    )


def test_fingers_are_absolute():
    rng = np.random.default_rng(0)
    fingers0 = rng.normal(size=45) * 0.1
    actions = rng.normal(size=(16, 51)) * 0.05
    traj = integrate_hand(_state(fingers=fingers0), actions)
    np.testing.assert_allclose(traj.finger_euler[0], fingers0)
    np.testing.assert_allclose(traj.finger_euler[1:], actions[:, 6:])
    assert traj.hand_pose.shape == (17, 15, 3, 3)
    np.testing.assert_allclose(traj.as_vectors()[0], _state(fingers=fingers0), atol=1e-12)


def test_inverse_of_the_data_pipeline_step_actions():
    rng = np.random.default_rng(1)
    transl = np.cumsum(rng.normal(size=(17, 3)) * 0.02, axis=0) + [0, 0, 0.5]
    rot = random_rotations(17, rng)
    fingers = rng.normal(size=(17, 45)) * 0.2
    poses = HandPoses(transl=transl, rot=rot, finger_euler=fingers)
    actions, valid = step_actions(poses, np.ones(17, dtype=bool))
    assert valid.all()
    state = np.concatenate([transl[0], matrix_to_euler_xyz(rot[0]), fingers[0]])
    traj = integrate_hand(state, actions)
    np.testing.assert_allclose(traj.transl, transl, atol=1e-12)
    np.testing.assert_allclose(traj.rot, rot, atol=1e-9)
    np.testing.assert_allclose(traj.finger_euler[1:], fingers[1:], atol=1e-12)


def test_chunks_of_both_hands_with_samples():
    rng = np.random.default_rng(2)
    state = rng.normal(size=122) * 0.1
    actions = rng.normal(size=(3, 16, 102)) * 0.01
    out = integrate_chunks(actions, state, np.array([True, False]))
    assert set(out) == {"left"}
    assert out["left"].transl.shape == (3, 17, 3) and out["left"].rot.shape == (3, 17, 3, 3)
    np.testing.assert_allclose(out["left"].transl[:, 0], np.broadcast_to(state[0:3], (3, 3)))
    both = integrate_chunks(actions, state)
    # the right hand starts from state[61:112] (β of the left hand skipped)
    np.testing.assert_allclose(both["right"].transl[:, 0], np.broadcast_to(state[61:64], (3, 3)))
    np.testing.assert_allclose(both["right"].transl[:, -1], state[61:64] + actions[:, :, 51:54].sum(1))


def test_bad_shapes():
    with pytest.raises(ValueError, match="51"):
        integrate_hand(np.zeros(50), np.zeros((16, 51)))
    with pytest.raises(ValueError, match="102"):
        integrate_chunks(np.zeros((16, 36)), np.zeros(122))
    with pytest.raises(ValueError, match="122"):
        integrate_chunks(np.zeros((16, 102)), np.zeros(36))
    with pytest.raises(ValueError, match="non-finite"):
        integrate_hand(np.full(51, np.nan), np.zeros((16, 51)))
