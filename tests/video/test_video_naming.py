"""The official video naming rules (dataset prefix → file name, clip_len parts) and our own rules."""

from __future__ import annotations

import pytest

from handvla.video import (
    OFFICIAL_VIDEO_RULES,
    VideoError,
    dataset_prefix,
    resolve_video_frame,
    video_file_name,
)


@pytest.mark.parametrize(
    ("prefix", "name"),
    [
        ("Ego4D", "abc.mp4"),
        ("EgoExo4D", "abc.mp4"),
        ("epic", "abc.MP4"),
        ("somethingsomethingv2", "abc.webm"),
    ],
)
def test_official_rules(prefix, name):
    assert video_file_name(prefix, "abc", 123) == (name, 123)


@pytest.mark.parametrize("prefix", sorted(OFFICIAL_VIDEO_RULES))
def test_clip_len_parts(prefix):
    # k = frame // clip_len + 1, frame inside the part = frame % clip_len; always .mp4
    assert video_file_name(prefix, "v", 0, clip_len=100) == ("v_part1.mp4", 0)
    assert video_file_name(prefix, "v", 99, clip_len=100) == ("v_part1.mp4", 99)
    assert video_file_name(prefix, "v", 100, clip_len=100) == ("v_part2.mp4", 0)
    assert video_file_name(prefix, "v", 1234, clip_len=100) == ("v_part13.mp4", 34)
    assert video_file_name(prefix, "v", 5, clip_len=1) == ("v_part6.mp4", 0)


def test_custom_rules():
    assert video_file_name("{video_name}.mp4", "x", 7) == ("x.mp4", 7)
    assert video_file_name("clips/{video_name}/p{part}.mkv", "x", 250, clip_len=100) == ("clips/x/p3.mkv", 50)
    with pytest.raises(ValueError, match="no \\{part\\} field"):
        video_file_name("{video_name}.mp4", "x", 7, clip_len=10)
    with pytest.raises(ValueError, match="needs clip_len"):
        video_file_name("{video_name}_{part}.mp4", "x", 7)
    with pytest.raises(ValueError, match="must use \\{video_name\\}"):
        video_file_name("{name}.mp4", "x", 7)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown dataset prefix 'ego4d'"):
        video_file_name("ego4d", "x", 0)  # prefixes are case-sensitive, as in the official code
    with pytest.raises(ValueError, match="non-negative"):
        video_file_name("Ego4D", "x", -1)
    with pytest.raises(ValueError, match="clip_len must be a positive"):
        video_file_name("Ego4D", "x", 3, clip_len=0)


def test_dataset_prefix():
    assert dataset_prefix("Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy") == "Ego4D"
    assert dataset_prefix("/data/ann/somethingsomethingv2_12345_ep_000001") == "somethingsomethingv2"
    assert dataset_prefix("epic_P01_01_ep_000002.npy") == "epic"
    with pytest.raises(ValueError, match="no"):
        dataset_prefix("noprefix.npy")


def test_resolve_video_frame(tmp_path):
    (tmp_path / "abc.MP4").write_bytes(b"x")
    (tmp_path / "abc_part3.mp4").write_bytes(b"x")
    assert resolve_video_frame(tmp_path, "epic", "abc", 42) == (tmp_path / "abc.MP4", 42)
    assert resolve_video_frame(tmp_path, "epic", "abc", 250, clip_len=100) == (tmp_path / "abc_part3.mp4", 50)
    assert resolve_video_frame(str(tmp_path), "{video_name}.MP4", "abc", 1) == (tmp_path / "abc.MP4", 1)


def test_missing_video_names_expected_path(tmp_path):
    with pytest.raises(VideoError, match="video file not found") as err:
        resolve_video_frame(tmp_path, "Ego4D", "zzz", 5)
    assert err.value.path == tmp_path / "zzz.mp4"
    assert str(tmp_path / "zzz.mp4") in str(err.value)
    with pytest.raises(VideoError, match="frame 250 is frame 50 of part 3") as err:
        resolve_video_frame(tmp_path, "Ego4D", "zzz", 250, clip_len=100)
    assert err.value.path == tmp_path / "zzz_part3.mp4"
    assert resolve_video_frame(tmp_path, "Ego4D", "zzz", 5, must_exist=False) == (tmp_path / "zzz.mp4", 5)
