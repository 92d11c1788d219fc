import numpy as np

from handvla import hands as h
from handvla.hands.synthetic import SYNTHETIC_BONE_LENGTHS, synthetic_rest_skeleton


def test_keys_shapes_dtypes(synthetic_model):
    arrays = synthetic_model.to_arrays()
    expected = {
        "v_template": ((778, 3), np.float64),
        "f": ((1538, 3), np.uint32),
        "shapedirs": ((778, 3, 10), np.float64),
        "posedirs": ((778, 3, 135), np.float64),
        "J_regressor": ((16, 778), np.float64),
        "weights": ((778, 16), np.float64),
        "kintree_table": ((2, 16), np.int64),
        "J": ((16, 3), np.float64),
        "hands_mean": ((45,), np.float64),
        "hands_components": ((45, 45), np.float64),
    }
    for key, (shape, dtype) in expected.items():
        assert arrays[key].shape == shape and arrays[key].dtype == dtype, key


def test_hand_shaped_template(synthetic_model):
    joints = synthetic_model.rest_joints()
    rest, tips = synthetic_rest_skeleton()
    np.testing.assert_allclose(joints, rest, atol=1e-12)
    np.testing.assert_allclose(synthetic_model.rest_tips(), tips, atol=1e-12)  # tip ids at the fingertips
    ext = np.concatenate([joints, tips])
    for f, finger in enumerate(h.FINGERS):
        chain = [0, *h.MANO_FINGER_JOINTS[finger], 16 + f]
        lengths = np.linalg.norm(np.diff(ext[chain], axis=0), axis=1)
        np.testing.assert_allclose(lengths, SYNTHETIC_BONE_LENGTHS[finger], atol=1e-12)
    # MANO's canonical layout: fingers toward -x, index to pinky toward -z
    assert np.all(tips[1:, 0] < joints[0, 0] - 0.12)
    assert joints[1, 2] > joints[4, 2] > joints[10, 2] > joints[7, 2]
    # every vertex lies near the skeleton (within the palm/finger radius)
    v = synthetic_model.v_template
    assert np.linalg.norm(v - synthetic_model.weights @ joints, axis=1).max() < 0.08


def test_weights_regressor_and_faces(synthetic_model):
    m = synthetic_model
    np.testing.assert_allclose(m.weights.sum(1), 1.0)
    np.testing.assert_allclose(m.J_regressor.sum(1), 1.0)
    assert (m.weights >= 0).all() and (m.J_regressor >= 0).all()
    assert len(np.unique(np.sort(m.faces, axis=1), axis=0)) == len(m.faces)
    assert set(np.unique(m.faces)) == set(range(778))  # every vertex is on the mesh
    # smooth skinning: some vertices blend two bones
    assert ((m.weights > 0).sum(1) >= 2).sum() > 100


def test_blend_shapes_are_small(synthetic_model):
    m = synthetic_model
    assert 0 < np.abs(m.shapedirs).max() < 0.01
    assert 0 < np.abs(m.posedirs).max() < 0.01
    np.testing.assert_allclose(m.hands_components @ m.hands_components.T, np.eye(45), atol=1e-12)


def test_deterministic(synthetic_model):
    again = h.make_synthetic_mano(np.random.default_rng(0))
    np.testing.assert_array_equal(again.shapedirs, synthetic_model.shapedirs)
    np.testing.assert_array_equal(again.v_template, synthetic_model.v_template)


def test_sampled_poses_are_rotations():
    pose = h.sample_hand_pose(np.random.default_rng(0), 8)
    assert pose.shape == (8, 15, 3, 3)
    np.testing.assert_allclose(
        pose @ np.swapaxes(pose, -1, -2), np.broadcast_to(np.eye(3), pose.shape), atol=1e-12
    )
