"""Properties of the official example as our loader sees it (skipped without ../shared/data).

The same properties are checked on generated episodes in test_episodes_synthetic.py and
test_episodes_npy_io.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handvla.episodes import (
    camera_motion,
    consistency_problems,
    hand_motion_maxima,
    read_episode,
    sample_frames,
)
from handvla.geometry import world_to_camera


@pytest.fixture
def example(example_episode_path: Path):
    return read_episode(example_episode_path)


def test_wrist_is_the_first_joint(example):
    for side in ("left", "right"):
        hand = example.hand(side)
        np.testing.assert_allclose(hand.transl_worldspace, hand.joints_worldspace[:, 0], atol=1e-7)


def test_camera_space_joints(example):
    for side in ("left", "right"):
        hand = example.hand(side)
        expected = world_to_camera(hand.joints_worldspace, example.extrinsics)
        assert hand.joints_camspace.dtype == np.float32
        np.testing.assert_allclose(hand.joints_camspace, expected, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(
            hand.global_orient_camspace,
            example.extrinsics[:, :3, :3] @ hand.global_orient_worldspace,
            atol=1e-12,
        )
    assert consistency_problems(example) == []


def test_fields(example):
    assert example.num_frames == 25 and example.anno_type == "right" and example.caption_status is None
    assert example.kept("right").all() and not example.kept("left").any()
    assert example.main_caption == "Pick up the spray bottle."
    assert example.captions("right")[0].rephrasings[1] == " Grasp the spray bottle"
    assert example.extra == {} and example.left.extra == {}
    assert example.left.max_translation_movement is None
    assert sample_frames(example).tolist() == list(range(24))


def test_stored_statistics_are_what_we_compute(example):
    motion = camera_motion(example.extrinsics)
    assert motion.total_rotation_deg == pytest.approx(example.total_rotvec_degree, abs=1e-5)
    assert motion.path_length_m == pytest.approx(example.total_transl_dist, abs=1e-6)
    maxima = hand_motion_maxima(example.right)
    assert maxima.translation == pytest.approx(example.right.max_translation_movement, abs=1e-9)
    assert maxima.wrist_rotation == pytest.approx(example.right.max_wrist_rotation_movement, abs=1e-6)
    assert maxima.finger_rotation == pytest.approx(example.right.max_finger_joint_angle_movement, abs=1e-6)
    assert hand_motion_maxima(example.left).translation is None
