import numpy as np
import pytest
import torch

from handvla import hands as h
from handvla.geometry import random_rotations
from handvla.hands.rotation_fit import rotation_about
from handvla.hands.synthetic import synthetic_flexion_axes

M = np.diag([-1.0, 1.0, 1.0])
TIPS = [4, 8, 12, 16, 20]
KINEMATIC = [k for k in range(21) if k not in TIPS]


def posed(model, side, n=30, seed=0, betas=None, hand_pose=None):
    rng = np.random.default_rng(seed)
    betas = rng.normal(0.0, 1.0, 10) if betas is None else betas
    R = random_rotations(n, rng)
    pose = h.sample_hand_pose(rng, n) if hand_pose is None else hand_pose
    wrist = rng.normal(0.0, 0.3, (n, 3))
    layer = h.ManoLayer(model, side=side, dtype=torch.float64)
    out = layer(
        torch.as_tensor(np.repeat(betas[None], n, 0)),
        torch.as_tensor(R),
        torch.as_tensor(pose),
        torch.as_tensor(wrist),
    )
    return betas, R, pose, wrist, out.joints.numpy()


@pytest.mark.parametrize("side", ["right", "left"])
def test_from_mano_forward_matches_the_layer(synthetic_model, side):
    betas, R, pose, wrist, joints = posed(synthetic_model, side)
    skeleton = h.HandSkeleton.from_mano(synthetic_model, betas)
    fk = skeleton.forward(R, pose, wrist, side=side)
    np.testing.assert_allclose(fk[:, KINEMATIC], joints[:, KINEMATIC], atol=1e-12)
    assert np.abs(fk[:, TIPS] - joints[:, TIPS]).max() < 3e-3  # rigid tips vs skinned vertices
    rest = skeleton.forward(np.eye(3)[None], np.broadcast_to(np.eye(3), (1, 15, 3, 3)), np.zeros((1, 3)))
    ext = np.concatenate([synthetic_model.rest_joints(betas), synthetic_model.rest_tips(betas)])
    np.testing.assert_allclose(rest[0], h.mano_ext_to_openpose(ext - ext[0]), atol=1e-12)


@pytest.mark.parametrize("side", ["right", "left"])
def test_calibration_on_synthetic_frames(synthetic_model, side):
    betas, R, pose, _, joints = posed(synthetic_model, side)
    offsets = h.bone_offsets(joints, R, pose, side=side)
    assert offsets.shape == (30, 20, 3)
    assert np.abs(offsets[:, :15] - offsets[:1, :15]).max() < 1e-12  # exactly constant
    assert 1e-6 < np.abs(offsets[:, 15:] - offsets[:1, 15:]).max() < 3e-3  # skinned tips wobble
    valid = np.ones(30, dtype=bool)
    valid[::3] = False
    skeleton = h.HandSkeleton.calibrate(joints, R, pose, side=side, valid=valid)
    np.testing.assert_allclose(
        skeleton.offsets[:15], h.HandSkeleton.from_mano(synthetic_model, betas).offsets[:15]
    )
    assert skeleton.mean_pose.shape == (15, 3, 3) and skeleton.hinge_axes.shape == (15, 3)
    np.testing.assert_allclose(np.linalg.norm(skeleton.hinge_axes, axis=1), 1.0)


def test_hinge_axes_are_recovered(synthetic_model):
    rng = np.random.default_rng(1)
    axes = synthetic_flexion_axes()
    angles = rng.uniform(0.0, 1.2, (40, 15))
    pose = rotation_about(np.broadcast_to(axes, (40, 15, 3)), angles)
    _, R, pose, _, joints = posed(synthetic_model, "right", n=40, hand_pose=pose)
    skeleton = h.HandSkeleton.calibrate(joints, R, pose, hinge_center="identity")
    np.testing.assert_allclose(skeleton.hinge_axes, axes, atol=1e-10)
    np.testing.assert_allclose(skeleton.hinge_center, np.broadcast_to(np.eye(3), (15, 3, 3)))


def test_mirroring_helpers():
    R = random_rotations(3, np.random.default_rng(0))
    p = np.arange(9.0).reshape(3, 3)
    np.testing.assert_allclose(h.mirror_rotations(R), M @ R @ M)
    np.testing.assert_allclose(h.mirror_points(p), p @ M)
    joints, orient = h.to_right_hand(p, R, "left")
    np.testing.assert_allclose(joints, p @ M)
    np.testing.assert_allclose(orient, M @ R @ M)
    with pytest.raises(ValueError, match="side"):
        h.to_right_hand(p, R, "up")


# ----------------------------------------------------------------------------------------------
# The official example (real MANO output): the annotation is exactly MANO-consistent.

REST_BONE_MM = {  # cpu_motion_feasibility.md §3, base bone to tip
    "thumb": (40.9, 34.0, 29.6, 38.4),
    "index": (95.2, 35.9, 24.8, 27.9),
    "middle": (99.2, 35.1, 26.1, 28.8),
    "ring": (89.5, 31.7, 28.2, 28.3),
    "pinky": (85.9, 23.8, 21.7, 24.2),
}


def test_example_offsets_are_constant(example_episode):
    right = example_episode["right"]
    offsets = h.bone_offsets(
        right["joints_worldspace"], right["global_orient_worldspace"], right["hand_pose"]
    )
    spread = np.abs(offsets - offsets.mean(axis=0)).max(axis=(0, 2))
    assert spread[:15].max() < 1e-7  # float round-off: 16 kinematic joints
    assert 1e-5 < spread[15:].max() < 2e-3  # fingertips are skinned vertices
    skeleton = h.HandSkeleton.calibrate(
        right["joints_camspace"],
        right["global_orient_camspace"],
        right["hand_pose"],
        valid=right["kept_frames"] > 0,
    )
    lengths = np.linalg.norm(skeleton.offsets, axis=1) * 1000.0
    for f, finger in enumerate(h.FINGERS):
        rows = [j - 1 for j in h.MANO_FINGER_JOINTS[finger]] + [15 + f]
        np.testing.assert_allclose(lengths[rows], REST_BONE_MM[finger], atol=0.06)
    fk = skeleton.forward(right["global_orient_camspace"], right["hand_pose"], right["joints_camspace"][:, 0])
    assert np.abs(fk[:, KINEMATIC] - right["joints_camspace"][:, KINEMATIC]).max() < 1e-6
    assert np.abs(fk[:, TIPS] - right["joints_camspace"][:, TIPS]).max() < 2e-3


def test_example_as_a_left_hand_gives_the_same_skeleton(example_episode):
    right = example_episode["right"]
    joints, orient, pose = right["joints_camspace"], right["global_orient_camspace"], right["hand_pose"]
    as_right = h.HandSkeleton.calibrate(joints, orient, pose)
    as_left = h.HandSkeleton.calibrate(h.mirror_points(joints), h.mirror_rotations(orient), pose, side="left")
    np.testing.assert_allclose(as_left.offsets, as_right.offsets, atol=1e-12)
    np.testing.assert_allclose(as_left.mean_pose, as_right.mean_pose, atol=1e-12)
