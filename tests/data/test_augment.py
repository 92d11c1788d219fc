import cv2
import numpy as np
import pytest

from handvla.data.augment import AugmentConfig, augment_sample
from handvla.data.color import color_jitter, names_a_colour
from handvla.data.human_sample import HumanSample
from handvla.data.label_transform import flip_instruction, flip_sample, swap_left_right_words
from handvla.data.virtual_camera import (
    VirtualCameraConfig,
    normalized_intrinsics,
    sample_centre,
    sample_virtual_camera,
    trajectory_box,
    warp_image,
)
from handvla.geometry import euler_xyz_to_matrix, intrinsics_matrix, project, random_rotations

K_SRC = intrinsics_matrix(218.3, 223.2, 240.0, 184.0)  # the example clip at 480x368
SIZE = (368, 480)


def _sample(rng: np.random.Generator, image: np.ndarray | None = None) -> HumanSample:
    actions = rng.normal(0, 0.05, (16, 102))
    state = rng.normal(0, 0.3, 122)
    state[[2, 63]] = 0.5  # depth
    return HumanSample(
        instruction="Left hand: Hold the left lid. Right hand: Turn the knob upright.",
        action_list=actions,
        action_mask=np.tile([True, False], (16, 1)),
        current_state=state,
        current_state_mask=np.array([True, False]),
        fov=np.zeros(2, np.float32),
        intrinsics=K_SRC.copy(),
        image=image,
    )


def _trajectory(rng: np.random.Generator, spread: float) -> np.ndarray:
    start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.5])
    return start + np.cumsum(rng.normal(0, spread, (20, 3)), axis=0) * [1, 1, 0.2]


def test_words_and_instruction_flip():
    assert swap_left_right_words("Put the Left cup right of the upright leftover") == (
        "Put the Right cup left of the upright leftover"
    )
    text = "Left hand: Hold the left lid. Right hand: None."
    assert flip_instruction(text) == "Left hand: None. Right hand: Hold the right lid."
    assert flip_instruction(flip_instruction(text)) == text


def test_flip_twice_is_identity():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (368, 480, 3), dtype=np.uint8)
    s = _sample(rng, image)
    f = flip_sample(s)
    np.testing.assert_array_equal(f.action_mask[:, 1], s.action_mask[:, 0])
    np.testing.assert_allclose(f.current_state[61:64], s.current_state[0:3] * [-1, 1, 1])
    np.testing.assert_array_equal(f.current_state[61 + 6 : 122], s.current_state[6:61])  # fingers, β
    ff = flip_sample(f)
    np.testing.assert_allclose(ff.action_list, s.action_list, atol=1e-12)
    np.testing.assert_allclose(ff.current_state, s.current_state, atol=1e-12)
    np.testing.assert_array_equal(ff.image, s.image)
    np.testing.assert_allclose(ff.intrinsics, s.intrinsics)
    assert ff.instruction == s.instruction


def test_flipped_rotation_is_mirror_conjugated():
    s = _sample(np.random.default_rng(1))
    f = flip_sample(s)
    M = np.diag([-1.0, 1, 1])
    R = euler_xyz_to_matrix(s.current_state[3:6])
    np.testing.assert_allclose(euler_xyz_to_matrix(f.current_state[64:67]), M @ R @ M, atol=1e-12)


@pytest.mark.parametrize("seed", range(12))
def test_a_point_drawn_in_the_image_is_where_its_label_projects(seed):
    rng = np.random.default_rng(seed)
    X = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.7)])
    image = np.zeros((*SIZE, 3), dtype=np.uint8)
    u, v = project(X, K_SRC) - 0.5  # continuous coordinate -> array index
    image[int(round(v)) - 1 : int(round(v)) + 2, int(round(u)) - 1 : int(round(u)) + 2] = 255
    traj = np.stack([X, X + [0.05, 0.02, 0.0]])
    cam = sample_virtual_camera(K_SRC, SIZE, traj, rng)
    warped = warp_image(image, K_SRC, cam)
    assert warped.shape == (*cam.size, 3)
    expected = project(cam.R_final @ X, cam.K) - 0.5
    gray = warped.astype(float).sum(-1)
    assert gray.max() > 200, "the point left the view"
    ys, xs = np.nonzero(gray > 0.5 * gray.max())
    found = np.array([xs.mean(), ys.mean()])
    assert np.linalg.norm(found - expected) < 2.0


@pytest.mark.parametrize("seed", range(30))
def test_trajectory_stays_in_the_crop(seed):
    rng = np.random.default_rng(100 + seed)
    traj = _trajectory(rng, 0.01)
    cam = sample_virtual_camera(K_SRC, SIZE, traj, rng, VirtualCameraConfig(inplane_max_deg=0.0))
    uv = project(traj @ cam.R_final.T, cam.K)
    height, width = cam.size
    assert np.all((uv >= -1.0) & (uv <= [width + 1.0, height + 1.0]))
    # the view never leaves the source image
    assert 224 == height and width >= 224


@pytest.mark.parametrize("seed", range(20))
def test_roll_keeps_most_of_the_trajectory_box(seed):
    rng = np.random.default_rng(200 + seed)
    traj = _trajectory(rng, 0.01)
    cam = sample_virtual_camera(K_SRC, SIZE, traj, rng)
    box = trajectory_box(traj, normalized_intrinsics(K_SRC, SIZE))
    corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[0], box[3]], [box[2], box[3]]]) * SIZE[::-1]
    rays = np.concatenate([corners, np.ones((4, 1))], 1) @ np.linalg.inv(K_SRC).T
    uv = project(rays @ cam.R_final.T, cam.K)
    lo, hi = uv.min(0), uv.max(0)
    inside = np.prod(np.clip(np.minimum(hi, cam.size[::-1]) - np.maximum(lo, 0), 0, None))
    assert inside / np.prod(hi - lo) >= 0.95 - 1e-6


@pytest.mark.parametrize("seed", range(6))
def test_augment_sample_state_projects_onto_the_hand_in_the_image(seed):
    rng = np.random.default_rng(seed)
    s = _sample(rng, np.zeros((*SIZE, 3), np.uint8))
    X = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.5])
    s.current_state[0:3] = X  # the kept (left) hand's wrist
    u, v = np.round(project(X, K_SRC) - 0.5).astype(int)
    s.image[v - 1 : v + 2, u - 1 : u + 2] = 255
    out = augment_sample(s, np.stack([X, X + 0.02]), rng, AugmentConfig(state_mask_prob=0.0, color_prob=0.0))
    assert out.image.shape[0] == 224 and out.fov.dtype == np.float32
    side = 1 if out.current_state_mask[1] else 0  # a flip moves the hand to the right slot
    assert out.current_state_mask[side] and not out.current_state_mask[1 - side]
    expected = project(out.current_state[61 * side : 61 * side + 3], out.intrinsics) - 0.5
    gray = out.image.astype(float).sum(-1)
    ys, xs = np.nonzero(gray > 0.5 * gray.max())
    assert np.linalg.norm([xs.mean() - expected[0], ys.mean() - expected[1]]) < 2.0
    # translations keep their length under a rotation of the camera
    np.testing.assert_allclose(
        np.linalg.norm(out.action_list[:, 51 * side : 51 * side + 3], axis=1),
        np.linalg.norm(s.action_list[:, 0:3], axis=1),
    )


def test_state_dropout():
    rng = np.random.default_rng(6)
    out = augment_sample(_sample(rng), _trajectory(rng, 0.01), rng, AugmentConfig(state_mask_prob=1.0))
    assert not out.current_state_mask.any() and not out.current_state.any()


def test_colour_words_restrict_the_hue():
    assert names_a_colour("Pick up the Red cup.") and not names_a_colour("Pick up the credit card.")
    image = np.zeros((8, 8, 3), np.uint8)
    image[..., 0] = 200  # pure red
    hues = []
    for seed in range(30):
        out = color_jitter(image, "Pick up the red cup.", np.random.default_rng(seed))
        hues.append(cv2.cvtColor(out, cv2.COLOR_RGB2HSV)[0, 0, 0])
    hues = np.array(hues, float)
    assert np.all(np.minimum(hues, 180 - hues) <= 0.04 * 180 + 1)


def test_random_rotation_helper_is_proper():
    assert np.allclose(np.linalg.det(random_rotations(3, np.random.default_rng(0))), 1.0)


def test_centre_is_uniform_in_image_coordinates_and_clamped_to_the_nearest_bound():
    fov_src, fov_tgt = np.radians(100.0), np.radians(50.0)
    focal = 0.5 / np.tan(fov_src / 2)  # normalised, centred principal point
    valid = 0.5 + focal * np.tan(np.array([-0.5, 0.5]) * (fov_src - fov_tgt))
    rng = np.random.default_rng(0)
    small_box = np.array([0.49, 0.51])  # fits anywhere: the whole valid range is allowed
    draws = np.array([sample_centre(fov_src, fov_tgt, focal, 0.5, small_box, rng) for _ in range(4000)])
    assert draws.min() >= valid[0] and draws.max() <= valid[1]
    quarters = np.histogram(draws, bins=4, range=tuple(valid))[0] / len(draws)
    np.testing.assert_allclose(quarters, 0.25, atol=0.03)  # flat in coordinates, not in angle
    # a box far to the right of where the axis may go: the right bound, not the box centre
    far = np.array([0.97, 0.99])
    half = np.tan(fov_tgt / 2) * focal
    assert far[1] - half > valid[1]
    assert sample_centre(fov_src, fov_tgt, focal, 0.5, far, rng) == valid[1]
    assert sample_centre(fov_src, fov_tgt, focal, 0.5, 1.0 - far[::-1], rng) == valid[0]
    # a box wider than the view: the needed range is reversed and sampled between its ends
    wide = np.array([0.5 - 1.5 * half, 0.5 + 1.5 * half])
    lo, hi = wide[1] - half, wide[0] + half
    assert hi < lo and valid[0] < hi and lo < valid[1]
    draws = [sample_centre(fov_src, fov_tgt, focal, 0.5, wide, rng) for _ in range(200)]
    assert min(draws) >= hi and max(draws) <= lo and max(draws) - min(draws) > 0.5 * (lo - hi)


BROKEN_CAMERA = AugmentConfig(camera=VirtualCameraConfig(aspect_range=(1.0, np.inf)), state_mask_prob=0.0)
"""An aspect range no draw can come from (numpy refuses the infinite range): every camera fails."""


def test_a_failed_virtual_camera_falls_back_to_the_centre_crop():
    rng = np.random.default_rng(8)
    image = rng.integers(0, 255, (*SIZE, 3), dtype=np.uint8)
    s = _sample(rng, image)
    out = augment_sample(s, _trajectory(rng, 0.01), rng, BROKEN_CAMERA)
    assert out.augment_fallback
    np.testing.assert_array_equal(out.image, image[:, 56:424])  # the centred 368 x 368 square
    np.testing.assert_array_equal(out.intrinsics, intrinsics_matrix(218.3, 223.2, 184.0, 184.0))
    np.testing.assert_allclose(out.fov, 2 * np.arctan(368 / (2 * np.array([218.3, 223.2]))), rtol=1e-6)
    for name in ("action_list", "action_mask", "current_state", "current_state_mask", "instruction"):
        np.testing.assert_array_equal(getattr(out, name), getattr(s, name))  # labels untouched, no flip
    # without an image the square is that of the 2cx x 2cy frame
    bare = augment_sample(_sample(rng), _trajectory(rng, 0.01), rng, BROKEN_CAMERA)
    assert bare.augment_fallback and bare.image is None
    np.testing.assert_array_equal(bare.intrinsics, out.intrinsics)
    # trajectories no camera can be fitted to fall back under the official parameters too
    for trajectory in (np.zeros((0, 3)), np.full((5, 3), np.nan)):
        assert augment_sample(s, trajectory, rng).augment_fallback
    assert not augment_sample(s, _trajectory(rng, 0.01), rng).augment_fallback
    # the state dropout still applies after a fallback
    dropped = augment_sample(
        s, _trajectory(rng, 0.01), rng, AugmentConfig(camera=BROKEN_CAMERA.camera, state_mask_prob=1.0)
    )
    assert dropped.augment_fallback and not dropped.current_state_mask.any()
