import numpy as np

from handvla.actions.trajectory import integrate_hand
from handvla.geometry import intrinsics_from_fov, project
from handvla.hands import write_synthetic_mano
from handvla.viz.trajectories import FINGERTIPS, KeypointModel, grid, render_samples


def _traj(samples=2):
    state = np.zeros(51)
    state[:3] = [0.0, 0.0, 0.5]
    actions = np.zeros((samples, 16, 51))
    actions[..., 0] = 0.005
    return integrate_hand(state, actions)


def test_skeleton_keypoints_follow_the_wrist():
    kp = KeypointModel().keypoints(_traj(), "right")
    assert kp.shape == (2, 17, 21, 3)
    np.testing.assert_allclose(kp[0, :, 0], _traj().transl[0], atol=1e-12)
    tips = kp[0, 0, list(FINGERTIPS)] - kp[0, 0, 0]
    assert np.all(np.linalg.norm(tips, axis=-1) > 0.08)  # fingertips 8+ cm from the wrist
    left = KeypointModel().keypoints(_traj(), "left")
    np.testing.assert_allclose(left[..., 0] - left[..., :1, 0], -(kp[..., 0] - kp[..., :1, 0]), atol=1e-12)


def test_mano_keypoints_match_the_skeleton(tmp_path):
    npz, _ = write_synthetic_mano(tmp_path, np.random.default_rng(0))
    mano = KeypointModel(npz).keypoints(_traj(1), "right", np.zeros(10))
    skel = KeypointModel().keypoints(_traj(1), "right")
    assert mano.shape == skel.shape
    np.testing.assert_allclose(mano, skel, atol=0.01)  # same bone lengths, same convention


def test_render_samples_draws_on_the_image():
    image = np.zeros((120, 160, 3), np.uint8)
    K = intrinsics_from_fov(1.0, (120, 160))
    kp = {"right": KeypointModel().keypoints(_traj(3), "right")}
    picture, frames = render_samples(image, kp, K)
    assert picture.shape == (240, 320, 3) and len(frames) == 17 and frames[0].shape == picture.shape
    u, v = project(kp["right"][0, 0, 0], K).round().astype(int)
    assert picture[v - 1 : v + 2, u - 1 : u + 2].any()
    assert grid([image] * 4).shape == (240, 320, 3)
