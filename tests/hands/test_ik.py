import dataclasses

import numpy as np
import pytest
import torch

from handvla import hands as h
from handvla.geometry import geodesic_angle, orthonormality_error, random_rotations
from handvla.hands.rotation_fit import rotation_about
from handvla.hands.synthetic import synthetic_flexion_axes

M = np.diag([-1.0, 1.0, 1.0])
TIPS = [4, 8, 12, 16, 20]
KINEMATIC = [k for k in range(21) if k not in TIPS]
PRIORS = ["swing", "mean", "hinge"]


def deg(a, b):
    return np.degrees(geodesic_angle(a, b))


class Hands:
    """Synthetic hands of one shape posed through the MANO layer."""

    def __init__(self, model, side, n, seed, hand_pose=None):
        rng = np.random.default_rng(seed)
        self.model, self.side = model, side
        self.betas = rng.normal(0.0, 1.0, 10)
        self.global_orient = random_rotations(n, rng)
        self.hand_pose = h.sample_hand_pose(rng, n) if hand_pose is None else hand_pose
        self.wrist = rng.normal(0.0, 0.3, (n, 3))
        self.layer = h.ManoLayer(model, side=side, dtype=torch.float64)
        self.joints = self.fk(self.global_orient, self.hand_pose, self.wrist)

    def fk(self, global_orient, hand_pose, wrist):
        n = len(global_orient)
        betas = torch.as_tensor(np.repeat(self.betas[None], n, 0))
        out = self.layer(
            betas, torch.as_tensor(global_orient), torch.as_tensor(hand_pose), torch.as_tensor(wrist)
        )
        return out.joints.numpy()


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("prior", PRIORS)
def test_fk_ik_fk_reproduces_the_joints(synthetic_model, side, prior):
    train = Hands(synthetic_model, side, 60, seed=1)
    test = Hands(synthetic_model, side, 40, seed=2)
    test.betas = train.betas
    test.joints = test.fk(test.global_orient, test.hand_pose, test.wrist)
    skeleton = h.HandSkeleton.calibrate(train.joints, train.global_orient, train.hand_pose, side=side)
    result = h.solve_ik(test.joints, skeleton, side=side, prior=prior)
    assert result.global_orient.shape == (40, 3, 3) and result.hand_pose.shape == (40, 15, 3, 3)
    assert orthonormality_error(result.hand_pose).max() < 1e-12
    np.testing.assert_array_equal(result.wrist, test.joints[:, 0])
    again = test.fk(result.global_orient, result.hand_pose, result.wrist)
    assert np.abs(again[:, KINEMATIC] - test.joints[:, KINEMATIC]).max() < 1e-3  # 1 mm (in fact ~1e-12)
    assert np.abs(again[:, TIPS] - test.joints[:, TIPS]).max() < 5e-3  # skinned tips may move more
    assert deg(result.global_orient, test.global_orient).max() < 1e-3  # the palm is rigid
    skeleton_fk = skeleton.forward(result.global_orient, result.hand_pose, result.wrist, side=side)
    assert np.abs(skeleton_fk[:, KINEMATIC] - test.joints[:, KINEMATIC]).max() < 1e-9


@pytest.mark.parametrize("side", ["right", "left"])
def test_from_mano_skeleton_and_shapes(synthetic_model, side):
    hands = Hands(synthetic_model, side, 8, seed=3)
    skeleton = h.HandSkeleton.from_mano(synthetic_model, hands.betas)
    with pytest.raises(ValueError, match="hinge"):
        h.solve_ik(hands.joints, skeleton, side=side, prior="hinge")
    with pytest.raises(ValueError, match="prior"):
        h.solve_ik(hands.joints, skeleton, prior="twist")
    result = h.solve_ik(hands.joints.astype(np.float32), skeleton, side=side)
    again = hands.fk(result.global_orient, result.hand_pose, result.wrist)
    assert np.abs(again[:, KINEMATIC] - hands.joints[:, KINEMATIC]).max() < 1e-6
    single = h.solve_ik(hands.joints[0], skeleton, side=side)
    assert single.global_orient.shape == (3, 3) and single.hand_pose.shape == (15, 3, 3)
    assert single.wrist.shape == (3,)
    np.testing.assert_allclose(single.hand_pose, h.solve_ik(hands.joints, skeleton, side=side).hand_pose[0])


def test_priors_recover_twist(synthetic_model):
    """Calibrated priors beat swing-only on held-out synthetic frames with twisted joints."""
    train = Hands(synthetic_model, "right", 80, seed=4)
    test = Hands(synthetic_model, "right", 80, seed=5)
    test.betas = train.betas
    test.joints = test.fk(test.global_orient, test.hand_pose, test.wrist)
    skeleton = h.HandSkeleton.calibrate(train.joints, train.global_orient, train.hand_pose)
    error = {
        p: np.median(deg(h.solve_ik(test.joints, skeleton, prior=p).hand_pose, test.hand_pose))
        for p in PRIORS
    }
    assert error["mean"] < error["swing"] and error["hinge"] < error["swing"]
    assert error["hinge"] < 6.0


def test_pure_hinge_poses_are_recovered_exactly(synthetic_model):
    rigid = dataclasses.replace(synthetic_model, posedirs=np.zeros_like(synthetic_model.posedirs))
    weights = np.zeros_like(rigid.weights)
    weights[np.arange(778), rigid.weights.argmax(1)] = 1.0  # rigid skinning keeps the tips on their bone
    rigid = dataclasses.replace(rigid, weights=weights)
    rng = np.random.default_rng(6)
    axes = synthetic_flexion_axes()
    poses = rotation_about(np.broadcast_to(axes, (50, 15, 3)), rng.uniform(0.0, 1.3, (50, 15)))
    hands = Hands(rigid, "right", 50, seed=7, hand_pose=poses)
    skeleton = h.HandSkeleton.calibrate(hands.joints, hands.global_orient, poses, hinge_center="identity")
    result = h.solve_ik(hands.joints, skeleton, prior="hinge")
    assert deg(result.hand_pose, poses).max() < 1e-4
    assert deg(result.global_orient, hands.global_orient).max() < 1e-4


# ----------------------------------------------------------------------------------------------
# The official example: calibrate on frames 0-12, solve frames 13-24 from joints_camspace.

TRAIN, TEST = slice(0, 13), slice(13, 25)


def example_errors(example_episode, prior, side="right"):
    right = example_episode["right"]
    joints, orient, pose = right["joints_camspace"], right["global_orient_camspace"], right["hand_pose"]
    if side == "left":  # the same clip mirrored, stored in VITRA's left-hand convention
        joints, orient = h.mirror_points(joints), h.mirror_rotations(orient)
    skeleton = h.HandSkeleton.calibrate(joints[TRAIN], orient[TRAIN], pose[TRAIN], side=side)
    result = h.solve_ik(joints[TEST], skeleton, side=side, prior=prior)
    return (
        deg(result.global_orient, orient[TEST]),
        deg(result.hand_pose, pose[TEST]),
        result,
        skeleton,
        joints,
    )


@pytest.mark.parametrize("prior", ["mean", "hinge"])
def test_example_ik_accuracy(example_episode, prior):
    wrist_err, finger_err, *_ = example_errors(example_episode, prior)
    assert np.median(wrist_err) <= 1.0
    assert np.median(finger_err) <= 5.0
    for finger, rows in h.HAND_POSE_FINGER_ROWS.items():
        assert np.median(finger_err[:, list(rows)]) <= 5.0, finger


def test_example_swing_only_cannot_reach_the_target(example_episode):
    _, finger_err, *_ = example_errors(example_episode, "swing")
    assert np.median(finger_err) > 5.0  # the annotation twists joints by up to ±12° (thumb -29°)


def test_example_default_prior_figures(example_episode):
    wrist_err, finger_err, *_ = example_errors(example_episode, h.DEFAULT_PRIOR)
    assert np.median(wrist_err) < 0.01
    assert np.median(finger_err) < 2.5  # measured 1.9°


def test_example_as_a_left_hand(example_episode):
    right_w, right_f, right_result, _, _ = example_errors(example_episode, "mean")
    left_w, left_f, left_result, skeleton, joints = example_errors(example_episode, "mean", side="left")
    np.testing.assert_allclose(left_f, right_f, atol=1e-6)
    np.testing.assert_allclose(left_w, right_w, atol=1e-4)
    np.testing.assert_allclose(left_result.hand_pose, right_result.hand_pose, atol=1e-9)
    np.testing.assert_allclose(left_result.global_orient, M @ right_result.global_orient @ M, atol=1e-9)
    fk = skeleton.forward(left_result.global_orient, left_result.hand_pose, left_result.wrist, side="left")
    assert np.abs(fk[:, KINEMATIC] - joints[TEST][:, KINEMATIC]).max() < 1e-6
