import json

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from handvla.cli import app
from handvla.data.demo_videos import make_video_dataset
from handvla.data.export_official import export_official
from handvla.data.sources import open_sources
from handvla.video.reader import VideoReader


def _decode(path):
    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


def _export(tmp_path, pattern, codec, *options):
    make_video_dataset(
        tmp_path / "d", num_episodes=2, num_frames=12, name="kitchen", video_pattern=pattern, codec=codec
    )
    result = CliRunner().invoke(
        app, ["episodes", "export-official", str(tmp_path / "d"), str(tmp_path / "root"), *options]
    )
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize(
    "pattern, codec, name, folder, prefix, ext, how",
    [
        ("{video_name}.mp4", "libx264", "ego4d_other", "Ego4D_root", "Ego4D", ".mp4", "linked"),
        ("{video_name}.MP4", "libx264", "ego4d_other", "Ego4D_root", "Ego4D", ".mp4", "linked"),
        (
            "{video_name}.MP4",
            "libx264",
            "ego4d_cooking_and_cleaning",
            "Ego4D_root",
            "Ego4D",
            ".mp4",
            "linked",
        ),
        ("{video_name}.mp4", "libx264", "epic", "Epic-Kitchen_root", "epic", ".MP4", "linked"),
        ("{video_name}.MP4", "libx264", "egoexo4d", "EgoExo4D_root", "Ego4D", ".mp4", "linked"),
        (
            "{video_name}.MP4",
            "libx264",
            "ssv2",
            "Somethingsomething-v2_root",
            "somethingsomethingv2",
            ".webm",
            "re-muxed",
        ),
        ("{video_name}.webm", "libvpx-vp9", "ego4d_other", "Ego4D_root", "Ego4D", ".mp4", "re-muxed"),
        ("{video_name}.webm", "libvpx-vp9", "epic", "Epic-Kitchen_root", "epic", ".MP4", "re-muxed"),
        (
            "{video_name}.webm",
            "libvpx-vp9",
            "ssv2",
            "Somethingsomething-v2_root",
            "somethingsomethingv2",
            ".webm",
            "linked",
        ),
    ],
)
def test_export_official_names_and_videos(tmp_path, pattern, codec, name, folder, prefix, ext, how):
    output = _export(tmp_path, pattern, codec, "--official-name", name)
    assert f"(2 {how}" in output or f"2 {how})" in output, output
    ann = tmp_path / "root" / "Annotation" / name
    names = sorted(p.name for p in (ann / "episodic_annotations").iterdir())
    assert names == [f"{prefix}_vid0_ep_000000.npy", f"{prefix}_vid1_ep_000001.npy"]
    with np.load(ann / "episode_frame_index.npz", allow_pickle=False) as index:
        assert list(index["index_to_episode_id"]) == [f"{prefix}_vid0_ep_000000", f"{prefix}_vid1_ep_000001"]
    stats = json.loads((tmp_path / f"root/Annotation/statistics/{name}_angle_statistics.json").read_text())
    assert len(stats["state_right"]["mean"]) == 61 and len(stats["action_left"]["std"]) == 51
    videos = tmp_path / "root" / "Video" / folder
    assert sorted(p.name for p in videos.iterdir()) == [f"vid0{ext}", f"vid1{ext}"]
    for n in range(2):
        source = tmp_path / "d" / "videos" / pattern.format(video_name=f"vid{n}")
        placed = videos / f"vid{n}{ext}"
        assert placed.is_symlink() == (how == "linked")
        ours, theirs = _decode(source), _decode(placed)
        assert len(ours) == len(theirs) > 0
        for a, b in zip(ours, theirs, strict=True):
            np.testing.assert_array_equal(a, b)
        with VideoReader(source) as r, VideoReader(placed) as s:  # random access by index too
            for k in (len(ours) - 1, 0, len(ours) // 2):
                np.testing.assert_array_equal(r.frame(k), s.frame(k))
    # our reader reads the official layout back, the videos from the name's official folder
    (mine,) = open_sources(tmp_path / "d")
    (exported,) = open_sources(tmp_path / "root")
    np.testing.assert_array_equal(mine.index.index_frame_pair, exported.index.index_frame_pair)
    eid, episode, frame = exported.sample(3)
    path, inner = exported.video_frame(eid, episode, frame)
    assert path == videos / f"{episode.video_name}{ext}" and inner == int(episode.video_decode_frame[frame])


def test_export_official_default_name_and_refusals(tmp_path):
    output = _export(tmp_path, "{video_name}.MP4", "libx264")
    assert "ego4d_other" in output
    assert (tmp_path / "root/Annotation/ego4d_other/episode_frame_index.npz").is_file()
    assert (tmp_path / "root/Annotation/statistics/ego4d_other_angle_statistics.json").is_file()
    assert (tmp_path / "root/Video/Ego4D_root/vid0.mp4").resolve() == (
        tmp_path / "d/videos/vid0.MP4"
    ).resolve()
    # a staging folder left behind by a crash is not read as a dataset
    (tmp_path / "root/Annotation/.ego4d_other.0123.tmp/episodic_annotations").mkdir(parents=True)
    (exported,) = open_sources(tmp_path / "root")
    assert exported.name == "ego4d-other" and len(exported) > 0
    # exporting again over the same name is refused (it may be official data), nothing is touched
    again = CliRunner().invoke(
        app, ["episodes", "export-official", str(tmp_path / "d"), str(tmp_path / "root")]
    )
    assert again.exit_code != 0 and "already exists" in again.output and "Traceback" not in again.output
    unknown = CliRunner().invoke(
        app,
        [
            "episodes",
            "export-official",
            str(tmp_path / "d"),
            str(tmp_path / "r2"),
            "--official-name",
            "handvla",
        ],
    )
    assert unknown.exit_code != 0 and "ego4d_other" in unknown.output
    with pytest.raises(ValueError, match="unknown official dataset name 'kitchen'"):
        export_official(tmp_path / "d", tmp_path / "r3", "kitchen")
    # a video file of another origin at the target is refused, and no annotation folder is left
    (tmp_path / "r4/Video/Epic-Kitchen_root").mkdir(parents=True)
    (tmp_path / "r4/Video/Epic-Kitchen_root/vid1.MP4").write_bytes(b"someone else's video")
    with pytest.raises(ValueError, match=r"vid1\.MP4: already exists"):
        export_official(tmp_path / "d", tmp_path / "r4", "epic")
    assert not (tmp_path / "r4/Annotation/epic").exists()
    assert list((tmp_path / "r4/Annotation").iterdir()) == []
