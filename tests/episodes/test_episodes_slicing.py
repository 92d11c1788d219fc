import numpy as np
import pytest

from handvla.episodes.consistency import consistency_problems
from handvla.episodes.motion import camera_motion
from handvla.episodes.npy_io import read_episode, write_episode
from handvla.episodes.slicing import slice_episode
from handvla.episodes.synthetic import make_synthetic_episode


def test_slice_keeps_frames_consistent_and_recomputes_statistics(tmp_path):
    episode = make_synthetic_episode(40, seed=1, both_hands=True)
    part = slice_episode(episode, 10, 30, "right")
    assert part.num_frames == 20 and part.anno_type == "right" and part.caption_status == "pending"
    np.testing.assert_array_equal(part.extrinsics, episode.extrinsics[10:30])
    np.testing.assert_array_equal(part.right.joints_worldspace, episode.right.joints_worldspace[10:30])
    np.testing.assert_array_equal(part.left.kept_frames, episode.left.kept_frames[10:30])
    assert part.total_transl_dist == pytest.approx(camera_motion(episode.extrinsics[10:30]).path_length_m)
    assert consistency_problems(part) == []
    back = read_episode(write_episode(tmp_path / "p.npy", part))
    assert back.caption_status == "pending" and back.num_frames == 20


def test_slice_bounds():
    episode = make_synthetic_episode(10, seed=0)
    with pytest.raises(ValueError, match="outside"):
        slice_episode(episode, 5, 11, "right")
    with pytest.raises(ValueError, match="anno_type"):
        slice_episode(episode, 0, 5, "middle")


def test_slice_of_the_official_example(example_episode_path):
    episode = read_episode(example_episode_path)
    part = slice_episode(episode, 5, 20, "right")
    assert part.right.kept.all() and consistency_problems(part) == []
