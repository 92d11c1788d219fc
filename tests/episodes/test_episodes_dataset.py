"""Dataset directories and the frame index."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from handvla.episodes import (
    DatasetDir,
    DatasetError,
    DatasetInfo,
    EpisodeFileError,
    FrameIndex,
    FrameIndexError,
    VideoSource,
    build_frame_index,
    episode_id,
    frame_index_from_episodes,
    make_provenance,
    make_synthetic_episode,
    parse_episode_id,
    read_frame_index,
    sample_frames,
    validate_dataset_name,
    write_frame_index,
)
from handvla.episodes.dataset_dir import append_manifest, read_manifest


@pytest.fixture
def dataset(tmp_path: Path) -> DatasetDir:
    info = DatasetInfo(
        name="test-set", videos=VideoSource("../videos", "{video_name}.MP4"), provenance=make_provenance()
    )
    ds = DatasetDir.create(tmp_path / "ds", info)
    ds.write_episode(make_synthetic_episode(10, seed=0, video_name="P01_01"), 0)
    ds.write_episode(make_synthetic_episode(6, seed=1, video_name="P01_01", unkept_frames=[2]), 1)
    ds.write_episode(make_synthetic_episode(5, seed=2, video_name="vid", caption_status="pending"), 0)
    ds.write_episode(make_synthetic_episode(4, seed=3, video_name="vid", caption_status="none"), 1)
    return ds


def test_names_and_ids():
    assert validate_dataset_name("Ego4D") == "Ego4D"
    for bad in ("", "a_b", "-a", "a/b", "a b"):
        with pytest.raises(DatasetError, match="invalid dataset name"):
            validate_dataset_name(bad)
    assert episode_id("Ego4D", "03cc_49", 7) == "Ego4D_03cc_49_ep_000007"
    assert parse_episode_id("Ego4D_03cc_49_ep_000007") == ("Ego4D", "03cc_49", "000007")
    assert parse_episode_id("Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example")[2] == "example"
    for bad in ("Ego4D", "Ego4D_video", "_v_ep_1", "Ego4D_v_ep_"):
        with pytest.raises(DatasetError):
            parse_episode_id(bad)
    with pytest.raises(DatasetError, match="invalid video name"):
        episode_id("x", "a/b", 0)


def test_dataset_json_round_trip(dataset: DatasetDir):
    text = (dataset.root / "dataset.json").read_text()
    data = json.loads(text)
    assert data["name"] == "test-set" and data["format_version"] == 1
    assert data["videos"] == {"directory": "../videos", "pattern": "{video_name}.MP4"}
    assert data["provenance"]["tool"] == "handvla"
    opened = DatasetDir.open(dataset.root)
    assert opened.info == dataset.info
    assert opened.video_path("P01_01") == dataset.root / "../videos" / "P01_01.MP4"
    absolute = DatasetInfo(name="x", videos=VideoSource("/data/videos"))
    assert DatasetDir(dataset.root, absolute).video_path("v") == Path("/data/videos/v.mp4")
    with pytest.raises(DatasetError, match="already exists"):
        DatasetDir.create(dataset.root, dataset.info)
    DatasetDir.create(dataset.root, dataset.info, exist_ok=True)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("not json", "not valid JSON"),
        ("[]", "the file must be a JSON object, got an array"),
        ("{}", "missing field 'name'"),
        ('{"name": 3}', "field 'name' must be a string, got an integer"),
        ('{"name": "a", "videos": "abc"}', "field 'videos' must be an object, got a string"),
        ('{"name": "a", "videos": {"directory": 7}}', "field 'videos.directory' must be a string, got an"),
        ('{"name": "a", "videos": {"directory": ""}}', "videos.directory must be a non-empty string"),
        ('{"name": "a", "format_version": "1"}', "field 'format_version' must be an integer, got a string"),
        ('{"name": "a", "format_version": true}', "field 'format_version' must be an integer, got a boolean"),
        ('{"name": "a", "provenance": null}', "field 'provenance' must be an object, got null"),
        ('{"name": "a", "video": {}}', "unknown field 'video'"),
        ('{"name": "a_b"}', "invalid dataset name"),
        ('{"name": "a", "format_version": 99}', "not supported"),
        ('{"name": "a", "format": "other"}', "not 'handvla-dataset'"),
        ('{"name": "a", "videos": {"pattern": "{name}.mp4"}}', "not a pattern of"),
        ('{"name": "a", "videos": {"pattern": "x.mp4"}}', "must contain"),
        ('{"name": "a", "videos": {"size": 3}}', "unknown field 'videos.size'"),
        ('{"name": "a", "provenance": ' + "[" * 100_000, "nested too deeply"),
        ('{"name": "a", "provenance": {"n": ' + "9" * 5000 + "}}", "a number too long to read"),
        (b'{"name": "caf\xe9"}', "not UTF-8 text"),
    ],
)
def test_bad_dataset_json(tmp_path: Path, content: str | bytes, message: str):
    path = tmp_path / "dataset.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(DatasetError) as info:
        DatasetDir.open(tmp_path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_dataset(tmp_path: Path):
    with pytest.raises(DatasetError, match=r"no dataset.json"):
        DatasetDir.open(tmp_path)
    with pytest.raises(DatasetError, match="no episodic_annotations"):
        build_frame_index(tmp_path)


def test_listing(dataset: DatasetDir):
    assert dataset.episode_ids() == [
        "test-set_P01_01_ep_000000",
        "test-set_P01_01_ep_000001",
        "test-set_vid_ep_000000",
        "test-set_vid_ep_000001",
    ]
    assert dataset.read_episode("test-set_vid_ep_000000").caption_status == "pending"


def test_sample_rule():
    episode = make_synthetic_episode(8, seed=0, unkept_frames=[3])
    # main hand kept at f and f + 1, f + 1 < T
    assert sample_frames(episode).tolist() == [0, 1, 4, 5, 6]
    assert sample_frames(episode).dtype == np.int64
    left_main = make_synthetic_episode(8, seed=0, anno_type="left", both_hands=False)
    assert sample_frames(left_main).tolist() == list(range(7))
    assert sample_frames(make_synthetic_episode(1, seed=0)).size == 0


def test_build_and_read_frame_index(dataset: DatasetDir):
    index = build_frame_index(dataset.root)
    assert index.index_to_episode_id.tolist() == dataset.episode_ids()
    # 9 (T=10) + 3 (T=6, frame 2 unkept: 0, 3, 4) + 0 (pending) + 3 (caption_status "none", T=4)
    assert len(index) == 15
    assert index.samples_per_episode().tolist() == [9, 3, 0, 3]
    assert index.sample(9) == ("test-set_P01_01_ep_000001", 0)
    with np.load(dataset.frame_index_path, allow_pickle=False) as data:
        assert set(data.files) == {"index_frame_pair", "index_to_episode_id"}
        assert data["index_frame_pair"].dtype == np.int64 and data["index_frame_pair"].shape == (15, 2)
        assert data["index_to_episode_id"].dtype.kind == "U"
    again = read_frame_index(dataset.root)
    np.testing.assert_array_equal(again.index_frame_pair, index.index_frame_pair)
    np.testing.assert_array_equal(again.index_to_episode_id, index.index_to_episode_id)


def test_an_na_episode_is_listed_without_samples(dataset: DatasetDir):
    na = make_synthetic_episode(7, seed=4, video_name="vid", caption_status="na")
    assert na.is_captioned and not na.is_trainable and sample_frames(na).size == 0
    dataset.write_episode(na, 2)
    index = build_frame_index(dataset.root)
    assert index.index_to_episode_id.tolist()[-1] == "test-set_vid_ep_000002"
    assert index.samples_per_episode().tolist() == [9, 3, 0, 3, 0] and len(index) == 15


def test_index_of_an_invalid_episode_names_it(dataset: DatasetDir):
    bad = dataset.episodes_dir / "test-set_bad_ep_000000.npy"
    bad.write_bytes(b"not an episode")
    with pytest.raises(EpisodeFileError, match=r"test-set_bad_ep_000000.npy: not a .npy file"):
        build_frame_index(dataset.root)


def test_empty_index(tmp_path: Path):
    index = frame_index_from_episodes([])
    assert (
        len(index) == 0
        and index.index_frame_pair.shape == (0, 2)
        and index.index_to_episode_id.dtype.kind == "U"
    )
    path = write_frame_index(tmp_path / "i.npz", index)
    assert len(read_frame_index(path)) == 0


def test_bad_frame_indexes(tmp_path: Path):
    with pytest.raises(FrameIndexError, match="no such file"):
        read_frame_index(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(FrameIndexError, match="not a readable frame index"):
        read_frame_index(tmp_path / "junk.npz")
    np.savez(
        tmp_path / "objects.npz",
        index_frame_pair=np.zeros((1, 2), dtype=np.int64),
        index_to_episode_id=np.array(["a"], dtype=object),
    )
    with pytest.raises(FrameIndexError, match=r"objects.npz: not a readable frame index"):
        read_frame_index(tmp_path / "objects.npz")  # an object array needs pickle: refused
    np.savez(tmp_path / "missing.npz", index_frame_pair=np.zeros((1, 2), dtype=np.int64))
    with pytest.raises(FrameIndexError, match=r"missing arrays \['index_to_episode_id'\]"):
        read_frame_index(tmp_path / "missing.npz")
    with pytest.raises(FrameIndexError, match="outside the index"):
        FrameIndex(np.array([[1, 0]]), np.array(["a"]))
    with pytest.raises(FrameIndexError, match="unicode"):
        FrameIndex(np.zeros((0, 2), dtype=np.int64), np.array([b"a"]))
    assert zipfile.is_zipfile(
        write_frame_index(tmp_path / "ok.npz", FrameIndex(np.array([[0, 3]]), np.array(["a"])))
    )


def test_manifest(dataset: DatasetDir):
    assert dataset.read_manifest() == []
    dataset.append_manifest({"video": "P01_01", "status": "ok", "seconds": 1.5})
    dataset.append_manifest({"video": "vid", "status": "error", "error": "decode\nfailed"})
    with open(dataset.manifest_path, "a") as f:
        f.write('{"video": "torn')  # a crash mid-append
    records = read_manifest(dataset.manifest_path)
    assert [r["video"] for r in records] == ["P01_01", "vid"]
    assert records[1]["error"] == "decode\nfailed"
    append_manifest(dataset.manifest_path, {"video": "next"})  # starts a new line after the torn one
    assert [r["video"] for r in read_manifest(dataset.manifest_path)] == ["P01_01", "vid", "next"]
    with open(dataset.manifest_path, "ab") as f:
        f.write('{"video": "caf\u00e9'.encode()[:-1])  # torn inside a multi-byte character
    append_manifest(dataset.manifest_path, {"video": "last"})
    assert [r["video"] for r in read_manifest(dataset.manifest_path)] == ["P01_01", "vid", "next", "last"]
    for line, message in (("[1, 2]", "expected a JSON object"), ("[" * 100_000, "nested too deeply")):
        dataset.manifest_path.write_text('{"video": "a"}\n' + line + "\n")
        with pytest.raises(DatasetError) as info:
            read_manifest(dataset.manifest_path)
        assert str(info.value).startswith(f"{dataset.manifest_path}:2: ") and message in str(info.value)


def test_a_locked_dataset_refuses_a_second_holder_until_the_first_exits(tmp_path: Path):
    import os
    import subprocess
    import sys

    from handvla.episodes.dataset_dir import DatasetBusyError, lock_dataset

    root = tmp_path / "ds"
    with lock_dataset(root, "process"):
        with pytest.raises(DatasetBusyError) as info:
            with lock_dataset(root, "caption"):
                pass
        assert str(info.value).startswith(f"{root}: in use by `handvla process` (pid {os.getpid()} on ")
    with lock_dataset(root, "caption"):  # released on exit
        pass
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from handvla.episodes.dataset_dir import lock_dataset\n"
         f"with lock_dataset({str(root)!r}, 'process'):\n print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(DatasetBusyError, match=f"pid {holder.pid} on "):
            with lock_dataset(root, "caption"):
                pass
    finally:
        holder.kill()  # killed, not released: the kernel drops the lock
        holder.wait()
        holder.stdin.close()
        holder.stdout.close()
    with lock_dataset(root, "caption"):
        pass
