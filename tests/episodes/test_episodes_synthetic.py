"""Synthetic episodes: valid, consistent, deterministic, hand-sized."""

from __future__ import annotations

import numpy as np
import pytest

from handvla.episodes import consistency_problems, make_synthetic_episode, sample_frames, values_equal
from handvla.episodes.synthetic import toy_hand_joints
from handvla.geometry import world_to_camera


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("anno_type", ["left", "right"])
def test_synthetic_episodes_are_consistent(seed: int, anno_type: str):
    episode = make_synthetic_episode(24, seed, anno_type=anno_type, both_hands=seed % 2 == 0, drop_prob=0.1)
    assert consistency_problems(episode) == []
    for side in ("left", "right"):
        hand = episode.hand(side)
        kept = hand.kept
        np.testing.assert_array_equal(hand.transl_worldspace[kept], hand.joints_worldspace[kept, 0])
        np.testing.assert_allclose(
            hand.joints_camspace[kept],
            world_to_camera(hand.joints_worldspace[kept], episode.extrinsics[kept]),
            atol=1e-6,
        )
        np.testing.assert_allclose(
            hand.global_orient_camspace,
            episode.extrinsics[:, :3, :3] @ hand.global_orient_worldspace,
            atol=1e-12,
        )


def test_deterministic_in_seed():
    a = make_synthetic_episode(16, seed=4, both_hands=True)
    b = make_synthetic_episode(16, seed=4, both_hands=True)
    c = make_synthetic_episode(16, seed=5, both_hands=True)
    assert values_equal(a.to_dict(), b.to_dict())
    assert not values_equal(a.to_dict(), c.to_dict())


def test_motion_is_plausible():
    episode = make_synthetic_episode(60, seed=2, both_hands=True)
    camera_step = episode.total_transl_dist / 59
    assert 0.001 < camera_step < 0.03  # m per frame, a head camera
    assert 0.1 < episode.total_rotvec_degree / 59 < 4  # degrees per frame
    assert 0.002 < episode.avg_speed < 0.05  # wrist m per frame
    depth = episode.main_hand.joints_camspace[:, 0, 2]
    assert (depth > 0.05).all()  # the hand stays in front of the camera


def test_hand_is_hand_sized():
    joints = toy_hand_joints(np.broadcast_to(np.eye(3), (15, 3, 3)))
    reach = np.linalg.norm(joints - joints[0], axis=-1)
    assert 0.15 < reach[12] < 0.22  # wrist to middle fingertip
    assert 0.08 < reach[9] < 0.11  # wrist to middle knuckle
    bones = np.linalg.norm(np.diff(joints[9:13], axis=0), axis=-1)
    assert (bones > 0.015).all() and (bones < 0.05).all()
    left = toy_hand_joints(np.broadcast_to(np.eye(3), (15, 3, 3)), side="left")
    np.testing.assert_array_equal(left, joints * [-1, 1, 1])


def test_options():
    episode = make_synthetic_episode(20, seed=1, unkept_frames=[0, 7], first_frame=100, video_name="clip")
    assert episode.video_name == "clip"
    assert episode.video_decode_frame.tolist() == list(range(100, 120))
    assert not episode.kept("right")[[0, 7]].any() and episode.kept("right").sum() == 18
    assert not episode.kept("left").any()
    assert sample_frames(episode).tolist() == [f for f in range(19) if f not in (0, 6, 7)]
    assert episode.captions("left")[0].start == episode.captions("left")[0].end == 0
    pending = make_synthetic_episode(8, seed=1, caption_status="pending")
    assert pending.text == {"left": [], "right": []} and sample_frames(pending).size == 0
    with pytest.raises(ValueError, match="num_frames"):
        make_synthetic_episode(0)
