import numpy as np
import pytest

from handvla.geometry import axis_angle_to_matrix, geodesic_angle, random_rotations
from handvla.hands import rotation_fit as rf


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_kabsch_recovers_rotation(rng):
    rest = rng.normal(size=(5, 3))
    R = random_rotations(50, rng)
    observed = np.einsum("nij,kj->nki", R, rest)
    np.testing.assert_allclose(rf.kabsch_rotation(rest, observed), R, atol=1e-12)
    noisy = observed + rng.normal(0.0, 1e-3, observed.shape)
    fit = rf.kabsch_rotation(rest, noisy)
    np.testing.assert_allclose(np.linalg.det(fit), 1.0)
    assert np.degrees(geodesic_angle(fit, R)).max() < 0.5
    # a mirrored point set still gives a proper rotation
    assert np.linalg.det(rf.kabsch_rotation(rest, observed * np.array([-1.0, 1.0, 1.0]))).min() > 0.999


def test_swing_is_minimal(rng):
    a, b = unit(rng.normal(size=(100, 3))), unit(rng.normal(size=(100, 3)))
    R = rf.swing_rotation(a, b)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, a), b, atol=1e-12)
    np.testing.assert_allclose(geodesic_angle(R, np.eye(3)), np.arccos(np.sum(a * b, -1)), atol=1e-7)
    np.testing.assert_allclose(rf.swing_rotation(a, a), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    flipped = rf.swing_rotation(a, -a)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", flipped, a), -a, atol=1e-12)


def test_closest_rotation_with_direction_is_optimal(rng):
    n = 40
    a, b = unit(rng.normal(size=(n, 3))), unit(rng.normal(size=(n, 3)))
    prior = random_rotations(n, rng)
    R = rf.closest_rotation_with_direction(a, b, prior)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, a), b, atol=1e-12)
    # brute force over the one-parameter family Rot(b, t) S
    thetas = np.linspace(-np.pi, np.pi, 3601)
    family = axis_angle_to_matrix(b[:, None] * thetas[None, :, None]) @ rf.swing_rotation(a, b)[:, None]
    best = geodesic_angle(family, prior[:, None]).min(axis=1)
    ours = geodesic_angle(R, prior)
    assert np.all(ours <= best + 1e-9)
    # a prior that already maps a onto b is returned unchanged
    exact = rf.closest_rotation_with_direction(a, np.einsum("nij,nj->ni", prior, a), prior)
    np.testing.assert_allclose(exact, prior, atol=1e-10)


def test_hinge_rotation(rng):
    n = 30
    axis = unit(rng.normal(size=(n, 3)))
    a = unit(rng.normal(size=(n, 3)))
    angle = rng.uniform(-2.5, 2.5, n)
    hinge = axis_angle_to_matrix(axis * angle[:, None])
    center = random_rotations(n, rng)
    b = np.einsum("nij,nj->ni", center @ hinge, a)
    np.testing.assert_allclose(rf.hinge_rotation(a, b, axis, center), center @ hinge, atol=1e-10)
    np.testing.assert_allclose(
        rf.hinge_rotation(a, np.einsum("nij,nj->ni", hinge, a), axis), hinge, atol=1e-10
    )


def test_means_and_axes(rng):
    R = random_rotations(1, rng)[0]
    np.testing.assert_allclose(rf.chordal_mean(np.stack([R] * 4)), R, atol=1e-12)
    small = axis_angle_to_matrix(rng.normal(0.0, 0.05, (200, 3))) @ R
    assert np.degrees(geodesic_angle(rf.chordal_mean(small), R)) < 1.0
    axis = unit(np.array([0.3, -0.2, 0.9]))
    angles = rng.uniform(0.1, 1.0, 20)
    about = axis_angle_to_matrix(axis * angles[:, None])
    np.testing.assert_allclose(rf.principal_rotation_axis(about), axis, atol=1e-12)
    np.testing.assert_allclose(rf.principal_rotation_axis(R @ about, center=R), axis, atol=1e-10)
    np.testing.assert_allclose(
        rf.rotation_about(axis * 3.0, 0.5), axis_angle_to_matrix(axis * 0.5), atol=1e-12
    )
