import dataclasses

import numpy as np
import pytest
import torch

from handvla import hands as h
from handvla.geometry import random_rotations

M = np.diag([-1.0, 1.0, 1.0])


def reference_lbs(model: h.ManoModel, betas, hand_pose):
    """Plain numpy MANO with identity global orientation, 4x4 transforms (an independent check)."""
    v_shaped = model.v_template + model.shapedirs @ betas
    rest = model.J_regressor @ v_shaped
    v_posed = v_shaped + model.posedirs @ (hand_pose - np.eye(3)).reshape(-1)
    local = [np.eye(4)]
    for j in range(1, 16):
        t = np.eye(4)
        t[:3, :3] = hand_pose[j - 1]
        t[:3, 3] = rest[j] - rest[h.MANO_PARENTS[j]]
        local.append(t)
    world = [np.eye(4)]
    world[0][:3, 3] = rest[0]
    for j in range(1, 16):
        world.append(world[h.MANO_PARENTS[j]] @ local[j])
    skin = []
    for j in range(16):
        a = world[j].copy()
        a[:3, 3] -= a[:3, :3] @ rest[j]
        skin.append(a)
    blended = np.einsum("vj,jab->vab", model.weights, np.stack(skin))
    vertices = np.einsum("vab,vb->va", blended[:, :3, :3], v_posed) + blended[:, :3, 3]
    joints = np.stack([w[:3, 3] for w in world])
    return vertices, np.concatenate([joints, vertices[list(h.MANO_TIP_VERTEX_IDS)]])


@pytest.fixture
def params():
    rng = np.random.default_rng(3)
    n = 4
    return {
        "betas": rng.normal(0.0, 1.0, (n, 10)),
        "global_orient": random_rotations(n, rng),
        "hand_pose": h.sample_hand_pose(rng, n),
        "wrist": rng.normal(0.0, 0.3, (n, 3)),
    }


def run(layer: h.ManoLayer, p: dict) -> tuple[np.ndarray, np.ndarray]:
    out = layer(**{k: torch.as_tensor(v) for k, v in p.items()})
    return out.vertices.detach().numpy(), out.joints.detach().numpy()


def test_rest_pose_reproduces_template(synthetic_model):
    assert np.abs(synthetic_model.hands_mean).max() > 0.05  # and it is not added
    out = h.ManoLayer(synthetic_model, dtype=torch.float64)()
    np.testing.assert_allclose(out.vertices[0].numpy(), synthetic_model.v_template, atol=1e-12)
    ext = np.concatenate([synthetic_model.rest_joints(), synthetic_model.rest_tips()])
    np.testing.assert_allclose(out.joints[0].numpy(), h.mano_ext_to_openpose(ext), atol=1e-12)
    left = h.ManoLayer(synthetic_model, side="left", dtype=torch.float64)()
    np.testing.assert_allclose(left.vertices[0].numpy(), synthetic_model.v_template @ M, atol=1e-12)


def test_matches_reference_lbs(synthetic_model, params):
    vertices, joints = run(h.ManoLayer(synthetic_model, dtype=torch.float64), params)
    for b in range(len(vertices)):
        ref_v, ref_j = reference_lbs(synthetic_model, params["betas"][b], params["hand_pose"][b])
        R, w = params["global_orient"][b], params["wrist"][b]
        np.testing.assert_allclose(vertices[b], (ref_v - ref_j[0]) @ R.T + w, atol=1e-12)
        np.testing.assert_allclose(
            joints[b], h.mano_ext_to_openpose((ref_j - ref_j[0]) @ R.T + w), atol=1e-12
        )


def test_float32_default(synthetic_model, params):
    v32, j32 = run(h.ManoLayer(synthetic_model), params)
    v64, _ = run(h.ManoLayer(synthetic_model, dtype=torch.float64), params)
    assert v32.dtype == np.float32 and v32.shape == (4, 778, 3) and j32.shape == (4, 21, 3)
    np.testing.assert_allclose(v32, v64, atol=1e-5)


def test_wrist_is_the_wrist_joint_and_rotation_is_about_it(synthetic_model, params):
    layer = h.ManoLayer(synthetic_model, dtype=torch.float64)
    vertices, joints = run(layer, params)
    np.testing.assert_allclose(joints[:, 0], params["wrist"], atol=1e-12)
    turn = random_rotations(4, np.random.default_rng(9))
    shift = np.array([0.1, -0.2, 0.3])
    moved = {**params, "global_orient": turn @ params["global_orient"], "wrist": params["wrist"] + shift}
    v2, j2 = run(layer, moved)
    w = params["wrist"][:, None]
    np.testing.assert_allclose(v2, np.einsum("bij,bvj->bvi", turn, vertices - w) + w + shift, atol=1e-12)
    np.testing.assert_allclose(j2, np.einsum("bij,bvj->bvi", turn, joints - w) + w + shift, atol=1e-12)


def test_left_is_the_mirrored_right(synthetic_model, params):
    right = h.ManoLayer(synthetic_model, side="right", dtype=torch.float64)
    left = h.ManoLayer(synthetic_model, side="left", dtype=torch.float64)
    assert right.is_right and not left.is_right
    v_r, j_r = run(right, params)
    mirrored = {**params, "global_orient": M @ params["global_orient"] @ M, "wrist": params["wrist"] @ M}
    v_l, j_l = run(left, mirrored)
    np.testing.assert_allclose(v_l, v_r @ M, atol=1e-12)
    np.testing.assert_allclose(j_l, j_r @ M, atol=1e-12)
    np.testing.assert_array_equal(left.faces.numpy(), synthetic_model.faces[:, [0, 2, 1]])

    def normals(v, f):
        return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])

    # re-wound faces keep the normals pointing the mirrored way (outward stays outward)
    n_r = normals(v_r[0], right.faces.numpy())
    n_l = normals(v_l[0], left.faces.numpy())
    np.testing.assert_allclose(n_l, n_r @ M, atol=1e-15)


def test_shape_and_pose_blend_shapes(synthetic_model, params):
    layer = h.ManoLayer(synthetic_model, dtype=torch.float64)
    betas = params["betas"][:1]
    out = layer(betas=torch.as_tensor(betas))
    np.testing.assert_allclose(
        out.vertices[0].numpy() - out.joints[0, 0].numpy(),
        synthetic_model.shaped_vertices(betas[0]) - synthetic_model.rest_joints(betas[0])[0],
        atol=1e-12,
    )
    rest = synthetic_model.rest_joints(betas[0])
    assert np.linalg.norm(rest - synthetic_model.rest_joints()) > 1e-3  # betas move the joints

    flat = h.ManoLayer(
        dataclasses.replace(synthetic_model, posedirs=np.zeros_like(synthetic_model.posedirs)),
        dtype=torch.float64,
    )
    v, j = run(layer, params)
    v0, j0 = run(flat, params)
    tips = [4, 8, 12, 16, 20]
    kinematic = [k for k in range(21) if k not in tips]
    np.testing.assert_allclose(j[:, kinematic], j0[:, kinematic], atol=1e-12)  # joints: no correctives
    assert 1e-4 < np.abs(v - v0).max() < 0.01  # vertices (and the tips) move by millimetres
    assert np.abs(j[:, tips] - j0[:, tips]).max() > 1e-5


def test_gradients_flow(synthetic_model, params):
    layer = h.ManoLayer(synthetic_model, dtype=torch.float64)
    inputs = {k: torch.tensor(v, requires_grad=True) for k, v in params.items()}
    out = layer(**inputs)
    (out.vertices.square().sum() + out.joints.square().sum()).backward()
    for name, tensor in inputs.items():
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all(), name
        assert tensor.grad.abs().max() > 0, name


def test_bad_inputs(synthetic_model):
    with pytest.raises(ValueError, match="side"):
        h.ManoLayer(synthetic_model, side="both")
    with pytest.raises(ValueError, match="hand_pose"):
        h.ManoLayer(synthetic_model)(hand_pose=torch.zeros(2, 16, 3, 3))
