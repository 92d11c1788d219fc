import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handvla import geometry as g


@pytest.fixture
def rotations() -> np.ndarray:
    return g.random_rotations(64, np.random.default_rng(0)).reshape(4, 16, 3, 3)


def test_euler_matches_scipy_lowercase_xyz(rotations):
    euler = g.matrix_to_euler_xyz(rotations)
    assert euler.shape == (4, 16, 3)
    expected = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_euler("xyz").reshape(4, 16, 3)
    np.testing.assert_array_equal(euler, expected)
    # lowercase 'xyz' is extrinsic: R = Rz(c) Ry(b) Rx(a)
    a, b, c = euler[0, 0]
    rx = Rotation.from_euler("x", a).as_matrix()
    ry = Rotation.from_euler("y", b).as_matrix()
    rz = Rotation.from_euler("z", c).as_matrix()
    np.testing.assert_allclose(rz @ ry @ rx, rotations[0, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("forward", "backward"),
    [
        (g.matrix_to_euler_xyz, g.euler_xyz_to_matrix),
        (g.matrix_to_axis_angle, g.axis_angle_to_matrix),
        (g.matrix_to_quat_xyzw, g.quat_xyzw_to_matrix),
        (g.matrix_to_6d_rows, g.rotation_6d_rows_to_matrix),
        (g.matrix_to_6d_cols, g.rotation_6d_cols_to_matrix),
    ],
)
def test_round_trips(rotations, forward, backward):
    np.testing.assert_allclose(backward(forward(rotations)), rotations, atol=1e-10)


def test_axis_angle_and_quaternion_agree_with_scipy(rotations):
    flat = rotations.reshape(-1, 3, 3)
    np.testing.assert_allclose(
        g.matrix_to_axis_angle(rotations).reshape(-1, 3), Rotation.from_matrix(flat).as_rotvec(), atol=1e-12
    )
    q = g.matrix_to_quat_xyzw(flat)
    # scalar last: the identity is (0, 0, 0, 1)
    np.testing.assert_allclose(g.matrix_to_quat_xyzw(np.eye(3)), [0, 0, 0, 1])
    np.testing.assert_allclose(g.quat_xyzw_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_6d_layouts_differ_and_are_named(rotations):
    R = rotations[0, 0]
    np.testing.assert_array_equal(g.matrix_to_6d_rows(R), np.concatenate([R[0], R[1]]))
    np.testing.assert_array_equal(g.matrix_to_6d_cols(R), np.concatenate([R[:, 0], R[:, 1]]))
    noisy = g.matrix_to_6d_rows(R) + 1e-3 * np.random.default_rng(1).standard_normal(6)
    assert g.orthonormality_error(g.rotation_6d_rows_to_matrix(noisy)) < 1e-12


def test_geodesic_angle(rotations):
    axis = np.array([0.0, 0.6, 0.8])
    R1 = rotations.reshape(-1, 3, 3)
    R2 = R1 @ g.axis_angle_to_matrix(0.3 * axis)
    np.testing.assert_allclose(g.geodesic_angle(R1, R2), 0.3, atol=1e-7)
    np.testing.assert_allclose(g.geodesic_angle(R1, R1), 0.0, atol=1e-12)
    tiny = R1 @ g.axis_angle_to_matrix(1e-9 * axis)
    np.testing.assert_allclose(g.geodesic_angle(R1, tiny), 1e-9, rtol=1e-5)
    near_pi = R1 @ g.axis_angle_to_matrix((np.pi - 1e-4) * axis)
    np.testing.assert_allclose(g.geodesic_angle(R1, near_pi), np.pi - 1e-4, rtol=1e-6)


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.matrix_to_euler_xyz(np.zeros((4, 3)))
