import json

import numpy as np
from typer.testing import CliRunner

from handvla.cli import app
from handvla.data.demo_videos import make_video_dataset
from handvla.data.sources import open_sources


def test_export_official_round_trip(tmp_path):
    make_video_dataset(tmp_path / "d", num_episodes=2, num_frames=12, name="kitchen")
    result = CliRunner().invoke(
        app, ["episodes", "export-official", str(tmp_path / "d"), str(tmp_path / "root")]
    )
    assert result.exit_code == 0, result.output
    ann = tmp_path / "root" / "Annotation" / "kitchen"
    names = sorted(p.name for p in (ann / "episodic_annotations").iterdir())
    assert names == ["Ego4D_vid0_ep_000000.npy", "Ego4D_vid1_ep_000001.npy"]
    assert (tmp_path / "root" / "Video" / "Ego4D_root" / "vid0.mp4").resolve().is_file()
    with np.load(ann / "episode_frame_index.npz", allow_pickle=False) as index:
        assert list(index["index_to_episode_id"]) == ["Ego4D_vid0_ep_000000", "Ego4D_vid1_ep_000001"]
    stats = json.loads((tmp_path / "root/Annotation/statistics/kitchen_angle_statistics.json").read_text())
    assert len(stats["state_right"]["mean"]) == 61
    # our reader reads the official layout back, videos included
    (ours,) = open_sources(tmp_path / "d")
    (theirs,) = open_sources(tmp_path / "root")
    np.testing.assert_array_equal(ours.index.index_frame_pair, theirs.index.index_frame_pair)
    eid, episode, frame = theirs.sample(3)
    path, inner = theirs.video_frame(eid, episode, frame)
    assert path.name == f"{episode.video_name}.mp4" and inner == int(episode.video_decode_frame[frame])
