import numpy as np
import pytest

from handvla.data.sources import SourceError, open_sources
from handvla.episodes.demo import make_demo_dataset
from handvla.episodes.frame_index import sample_frames


def test_dataset_directory_source(tmp_path):
    make_demo_dataset(tmp_path / "d", num_episodes=3, num_frames=16)
    (source,) = open_sources(tmp_path / "d")
    assert len(source) == len(source.index) > 0
    eid, episode, frame = source.sample(0)
    assert frame in sample_frames(episode)
    assert source.episode(eid) is episode  # cached
    with pytest.raises(ValueError, match="no video"):
        source.video_frame(eid, episode, frame)


def test_official_root_layout(tmp_path, example_episode_path):
    ann = tmp_path / "Annotation" / "ego4d_other" / "episodic_annotations"
    ann.mkdir(parents=True)
    (ann / example_episode_path.name).symlink_to(example_episode_path)
    video_dir = tmp_path / "Video" / "Ego4D_root"
    video_dir.mkdir(parents=True)
    video = example_episode_path.parent / "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4"
    (video_dir / video.name).symlink_to(video)
    (source,) = open_sources(tmp_path)
    assert source.name == "ego4d-other" and len(source) == 24
    eid, episode, frame = source.sample(3)
    path, inner = source.video_frame(eid, episode, frame)
    assert path == video_dir / video.name and inner == int(episode.video_decode_frame[frame])
    np.testing.assert_array_equal(source.index.index_frame_pair[:, 1], np.arange(24))


def test_bad_paths(tmp_path):
    with pytest.raises(SourceError, match="not a directory"):
        open_sources(tmp_path / "nope")
    with pytest.raises(SourceError, match="no episodes"):
        open_sources(tmp_path)
