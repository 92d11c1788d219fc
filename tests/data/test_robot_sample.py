import h5py
import numpy as np
import pytest

from handvla.actions.embodiments import XHAND
from handvla.data.robot_sample import TeleDataError, read_tele_episode, robot_sample
from handvla.data.synthetic_robot import write_synthetic_tele_episode as write_tele_episode
from handvla.geometry import (
    matrix_to_euler_xyz,
)


def test_camera_frame_pose_from_the_kinematic_chain(tmp_path):
    truth = write_tele_episode(tmp_path / "ep.h5")
    ep = read_tele_episode(tmp_path / "ep.h5")
    np.testing.assert_allclose(ep.hands["right"].mount_in_cam, truth["mount_in_cam"], atol=1e-10)
    assert ep.video_path == tmp_path / "ep.mp4" and ep.num_frames == 30
    assert not ep.hands["left"].valid.any()


def test_sample_actions_state_and_masks(tmp_path):
    truth = write_tele_episode(tmp_path / "ep.h5")
    s = robot_sample(read_tele_episode(tmp_path / "ep.h5"), 2)
    assert s.action_list.shape == (16, 36) and s.current_state.shape == (36,)
    np.testing.assert_array_equal(s.current_state_mask, [False, True])
    np.testing.assert_allclose(s.current_state[18:21], truth["mount_in_cam"][2, :3, 3], atol=1e-10)
    np.testing.assert_allclose(s.current_state[21:24], matrix_to_euler_xyz(truth["mount_in_cam"][2, :3, :3]))
    np.testing.assert_allclose(s.current_state[24:], truth["joints"][2])
    right = s.action_list[:, 18:]
    valid = s.action_mask[:, 1]
    # frame 20 is masked: actions 19->20 and 20->21 (slots 17, 18) fall outside this window; 2..17 valid
    assert valid.all()
    np.testing.assert_allclose(right[:, :3], np.tile([0.01, 0, 0], (16, 1)), atol=1e-10)
    np.testing.assert_allclose(right[:, 3:6], np.tile([0, 0, 0.02], (16, 1)), atol=1e-10)
    np.testing.assert_allclose(right[:, 6:], truth["command"][2:18])
    s = robot_sample(read_tele_episode(tmp_path / "ep.h5"), 10)
    np.testing.assert_array_equal(np.flatnonzero(~s.action_mask[:, 1]), [9, 10])  # 19->20, 20->21
    assert not s.action_mask[:, 0].any() and not s.action_list[:, :18].any()


def test_xhand_mapping_of_a_sample(tmp_path):
    write_tele_episode(tmp_path / "ep.h5")
    s = robot_sample(read_tele_episode(tmp_path / "ep.h5"), 0)
    actions, mask = XHAND.actions_to_human(s.action_list, s.action_mask)
    assert actions.shape == (16, 192) and mask[:, 51:102].all() and not mask[:, :51].any()
    np.testing.assert_allclose(actions[:, 51:57], s.action_list[:, 18:24])


def test_bad_files(tmp_path):
    with pytest.raises(TeleDataError, match="no such episode"):
        read_tele_episode(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(TeleDataError, match="not a readable HDF5"):
        read_tele_episode(tmp_path / "junk.h5")
    write_tele_episode(tmp_path / "ep.h5")
    with h5py.File(tmp_path / "ep.h5", "a") as f:
        del f["state/right_hand_joint"]
    with pytest.raises(TeleDataError, match="missing dataset /state/right_hand_joint"):
        read_tele_episode(tmp_path / "ep.h5")
