"""The kinematic hand fitted to 2D keypoints, on keypoints generated from a known skeleton and K."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handvla.geometry import axis_angle_to_matrix, intrinsics_from_fov, project
from handvla.hands.keypoint_fit import (
    JOINT_LIMITS_DEG,
    MEAN_HAND_LENGTH,
    fit_hand,
    hand_length,
    joint_axes,
)
from handvla.hands.sides import MIRROR_X
from handvla.hands.skeleton import HandSkeleton
from handvla.perception.hand3d import default_skeleton

K = intrinsics_from_fov(np.radians(60.0), (480, 640))


def _sized(scale: float) -> HandSkeleton:
    """The default skeleton at ``scale`` times the mean adult hand length."""
    sk = default_skeleton()
    return HandSkeleton(
        offsets=sk.offsets * (scale * MEAN_HAND_LENGTH / hand_length(sk)), mean_pose=sk.mean_pose
    )


def _pose(rng: np.random.Generator, T: int = 1) -> np.ndarray:
    """Finger rotations ``(T, 15, 3, 3)`` flexing each joint by 0-60° about its flexion axis."""
    axes = joint_axes(default_skeleton())
    flex = rng.uniform(0.0, np.radians(60.0), size=(T, 15))
    return np.stack([[axis_angle_to_matrix(axes[j, 0] * flex[t, j]) for j in range(15)] for t in range(T)])


def _hand(rng: np.random.Generator, depth: float, scale: float = 1.0, side: str = "right") -> np.ndarray:
    R = axis_angle_to_matrix(np.array([0.0, 0.0, np.pi]) + rng.normal(size=3) * 0.5)
    return _sized(scale).forward(R[None], _pose(rng), np.array([[0.02, 0.03, depth]]), side=side)


def _flat_start(joints: np.ndarray, depth_factor: float) -> np.ndarray:
    """A start as MediaPipe gives it: the joints' depth steps flattened 3x, at a wrong wrist depth."""
    flat = joints.copy()
    flat[..., 2] = joints[..., :1, 2] + (joints[..., 2] - joints[..., :1, 2]) / 3.0
    uv = project(joints, K)
    rays = np.concatenate([(uv - K[:2, 2]) / K[0, 0], np.ones((*uv.shape[:-1], 1))], -1)
    return rays * flat[..., 2:] * depth_factor


@pytest.mark.parametrize("depth", [0.3, 0.6, 1.0])
def test_a_mean_sized_hand_comes_back_at_its_depth(depth):
    rng = np.random.default_rng(int(depth * 10))
    joints = _hand(rng, depth)
    uv = project(joints, K)
    fit = fit_hand(uv, K, default_skeleton(), "right", _flat_start(joints, 1.3))
    assert abs(fit.wrist[0, 2] / depth - 1.0) < 0.03
    assert np.median(np.linalg.norm(fit.joints - joints, axis=-1)) < 0.01
    assert fit.reprojection_px[0] < 1.0
    assert abs(np.log(fit.scale)) < 0.03


def test_depth_over_size_is_what_the_image_fixes():
    """A hand 10 % larger than the mean: the fitted size stays near the prior, and the depth moves with
    it, so depth / size (what the keypoints determine) is the true one."""
    rng = np.random.default_rng(5)
    joints = _hand(rng, 0.5, scale=1.1)
    fit = fit_hand(project(joints, K), K, default_skeleton(), "right", _flat_start(joints, 1.0))
    assert fit.wrist[0, 2] < 0.5 * 0.97  # the size prior pulls the hand closer, to a smaller size
    assert abs((fit.wrist[0, 2] / fit.scale) / (0.5 / 1.1) - 1.0) < 0.03


def test_joint_limits_hold_against_keypoints_that_break_them():
    """Index PIP bent 80° backwards in the keypoints: the fit stays within the range plus slack."""
    sk = _sized(1.0)
    axes = joint_axes(sk)
    pose = np.broadcast_to(np.eye(3), (1, 15, 3, 3)).copy()
    pose[0, 1] = axis_angle_to_matrix(axes[1, 0] * np.radians(-80.0))  # MANO joint 2 = index PIP
    joints = sk.forward(np.eye(3)[None], pose, np.array([[0.0, 0.0, 0.5]]))
    uv = project(joints, K)
    fit = fit_hand(uv, K, sk, "right", joints)
    flexion = np.degrees(Rotation.from_matrix(fit.hand_pose[0, 1]).as_rotvec() @ axes[1, 0])
    assert JOINT_LIMITS_DEG["pip"][0] - 15.0 < flexion < 0.0
    assert np.linalg.norm(project(fit.joints, K) - uv, axis=-1)[0, 8] > 5.0  # the index tip is not followed


def test_the_mirrored_keypoints_fit_the_stored_left_hand():
    rng = np.random.default_rng(7)
    joints = _hand(rng, 0.5)
    uv = project(joints, K)
    right = fit_hand(uv, K, default_skeleton(), "right", _flat_start(joints, 1.2))
    mirrored_uv = np.stack([2 * K[0, 2] - uv[..., 0], uv[..., 1]], -1)
    left = fit_hand(mirrored_uv, K, default_skeleton(), "left", _flat_start(joints @ MIRROR_X, 1.2))
    np.testing.assert_allclose(left.joints, right.joints @ MIRROR_X, atol=1e-5)
    np.testing.assert_allclose(left.hand_pose, right.hand_pose, atol=1e-4)


def test_a_track_is_smoother_than_its_frames_and_shares_one_size():
    rng = np.random.default_rng(9)
    T = 12
    sk = _sized(1.0)
    glob = np.stack([axis_angle_to_matrix(np.array([0.2, 0.05 * t, np.pi])) for t in range(T)])
    wrist = np.stack([[0.01 * t, 0.03, 0.5] for t in range(T)])
    joints = sk.forward(glob, np.broadcast_to(_pose(rng)[0], (T, 15, 3, 3)), wrist)
    uv = project(joints, K) + rng.normal(scale=2.0, size=(T, 21, 2))
    start = _flat_start(joints, 1.1)
    track = fit_hand(uv, K, sk, "right", start)
    alone = fit_hand(uv, K, sk, "right", start, linked=np.zeros(T - 1, bool))
    assert np.isscalar(track.scale)

    def jitter(fit):
        return np.abs(np.diff(np.log(fit.wrist[:, 2]), 2)).mean()

    assert jitter(track) < jitter(alone)
    assert np.median(np.abs(track.wrist[:, 2] / 0.5 - 1.0)) < 0.05


def test_bad_keypoints_are_refused():
    with pytest.raises(ValueError, match=r"\(T, 21, 2\)"):
        fit_hand(np.zeros((1, 20, 2)), K, default_skeleton(), "right", np.zeros((1, 21, 3)))
