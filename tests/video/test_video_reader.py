"""VideoReader on generated videos: random access equals sequential decoding, seeking, cache, errors."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from handvla.video import VideoError, VideoReader, read_counter

VFR_PTS = np.cumsum([0, *([10, 50, 20, 33, 7, 90] * 5)])[:30]

# name -> (frames, writer kwargs incl. height/width)
CASES: dict[str, tuple[int, dict]] = {
    "gop10.mp4": (40, {"gop_size": 10}),
    "intra.mp4": (20, {"gop_size": 1}),
    "single_key.mp4": (45, {"gop_size": 1000}),
    "open_gop.mp4": (40, {"gop_size": 8, "open_gop": True}),
    "odd_size.mp4": (30, {"gop_size": 7, "height": 45, "width": 67}),
    "small_frames.mp4": (12, {"gop_size": 5, "height": 16, "width": 24}),
    "three.mp4": (3, {}),
    "one.mp4": (1, {}),
    "no_bframes.mp4": (25, {"gop_size": 6, "bframes": 0}),
    "mpeg4.mp4": (30, {"codec": "mpeg4", "gop_size": 6, "bframes": 2}),
    "vp9.webm": (24, {"codec": "libvpx-vp9", "gop_size": 9}),
    "mpeg4.avi": (20, {"codec": "mpeg4", "gop_size": 4}),
    "vfr.mp4": (30, {"gop_size": 6, "pts": VFR_PTS, "time_base": Fraction(1, 1000)}),
    "faststart.mp4": (30, {"gop_size": 10, "faststart": True}),
    "raw.h264": (20, {"gop_size": 5}),  # no timestamps at all: counting index
}


@pytest.fixture(params=sorted(CASES))
def case(request, make_video) -> tuple[Path, int]:
    n, kwargs = CASES[request.param]
    return make_video(request.param, n, **kwargs), n


def test_random_access_equals_sequential(case, decode_all):
    path, n = case
    reference = decode_all(path)
    assert len(reference) == n
    assert [read_counter(f) for f in reference] == list(range(n))
    order = np.random.default_rng(0).permutation(np.concatenate([np.arange(n), np.arange(n)]))
    with VideoReader(path, cache_size=0) as reader:
        assert reader.num_frames == n
        for i in order:
            frame = reader.frame(int(i))
            assert frame.dtype == np.uint8 and frame.flags["C_CONTIGUOUS"]
            np.testing.assert_array_equal(frame, reference[i], err_msg=f"frame {i}")


def test_batch_equals_sequential(case, decode_all):
    path, n = case
    reference = np.stack(decode_all(path))
    rng = np.random.default_rng(1)
    indices = rng.integers(0, n, size=2 * n)
    with VideoReader(path, cache_size=0) as reader:
        batch = reader.frames(indices)
        assert batch.shape == (len(indices), *reference.shape[1:])
        np.testing.assert_array_equal(batch, reference[indices])
        np.testing.assert_array_equal(reader.frames(np.arange(n)), reference)
        assert reader.frames([]).shape == (0, *reference.shape[1:])


def test_iteration_decodes_once(case, decode_all):
    path, n = case
    reference = decode_all(path)
    with VideoReader(path) as reader:
        frames = list(reader)
        assert reader.stats.seeks == 1
        assert reader.stats.decoded == n
    assert len(frames) == n
    for got, want in zip(frames, reference, strict=True):
        np.testing.assert_array_equal(got, want)


def test_keyframe_index(make_video):
    with VideoReader(make_video("gop10.mp4", *CASES["gop10.mp4"][:1], **CASES["gop10.mp4"][1])) as reader:
        assert reader.index.keyframes.tolist() == [0, 10, 20, 30]
        assert reader.index.keyframe_at_or_before(19) == 10
        assert reader.index.keyframe_at_or_before(20) == 20
    with VideoReader(make_video("intra.mp4", 20, gop_size=1)) as reader:
        assert reader.index.keyframes.tolist() == list(range(20))
    with VideoReader(make_video("single_key.mp4", 45, gop_size=1000)) as reader:
        assert reader.index.keyframes.tolist() == [0]


def test_seeks_only_when_it_pays(make_video):
    path = make_video("gop10.mp4", 40, gop_size=10)
    with VideoReader(path, cache_size=0) as reader:
        reader.frame(3)
        assert (reader.stats.seeks, reader.stats.decoded) == (1, 4)
        reader.frame(8)  # same GOP, forward: keep decoding
        assert (reader.stats.seeks, reader.stats.decoded) == (1, 9)
        reader.frame(9)
        reader.frame(10)  # the keyframe is the next frame: keep decoding
        assert (reader.stats.seeks, reader.stats.decoded) == (1, 11)
        reader.frame(12)
        reader.frame(25)  # a keyframe (20) lies ahead: seek to it
        assert (reader.stats.seeks, reader.stats.decoded) == (2, 13 + 6)
        reader.frame(24)  # backwards: seek again
        assert reader.stats.seeks == 3
        assert read_counter(reader.frame(39)) == 39


def test_batch_decodes_each_gop_once(make_video):
    path = make_video("gop10.mp4", 40, gop_size=10)
    with VideoReader(path, cache_size=0) as reader:
        batch = reader.frames([35, 2, 17, 5, 39, 2])
        assert [read_counter(f) for f in batch] == [35, 2, 17, 5, 39, 2]
        assert reader.stats.seeks == 3  # GOPs starting at 0, 10 and 30
        assert reader.stats.decoded == 6 + 8 + 10  # 0..5, 10..17, 30..39
        assert reader.stats.converted == 5


def test_cache(make_video):
    path = make_video("gop10.mp4", 40, gop_size=10)
    with VideoReader(path, cache_size=2) as reader:
        first = reader.frame(5)
        decoded = reader.stats.decoded
        first[:] = 0  # returned arrays are copies: the cache is unharmed
        again = reader.frame(5)
        assert reader.stats.cache_hits == 1 and reader.stats.decoded == decoded
        assert read_counter(again) == 5
        reader.frame(6)
        reader.frame(7)  # evicts 5 (least recently used)
        reader.frame(5)
        assert reader.stats.cache_hits == 1
        reader.frame(7)
        assert reader.stats.cache_hits == 2
        batch = reader.frames([7, 7, 5])
        assert reader.stats.cache_hits == 4
        assert [read_counter(f) for f in batch] == [7, 7, 5]
    with VideoReader(path, cache_size=0) as reader:
        reader.frame(5)
        reader.frame(5)
        assert reader.stats.cache_hits == 0


def test_negative_index_and_getitem(make_video):
    path = make_video("gop10.mp4", 40, gop_size=10)
    with VideoReader(path) as reader:
        assert read_counter(reader.frame(-1)) == 39
        assert read_counter(reader[-40]) == 0
        assert len(reader) == 40


def test_metadata(make_video):
    with VideoReader(make_video("gop10.mp4", 40, gop_size=10)) as reader:
        info = reader.info
        assert (info.num_frames, info.height, info.width) == (40, 48, 64)
        assert info.fps == pytest.approx(30.0)
        assert info.duration == pytest.approx(40 / 30, abs=1e-3)
        assert info.codec == "h264" and info.rotation == 0 and info.keyframes == 4
        assert not info.variable_frame_rate
        np.testing.assert_allclose(reader.timestamps, np.arange(40) / 30, atol=1e-3)
        assert reader.frame_shape == (48, 64, 3)


def test_variable_frame_rate_indexes_by_order(make_video):
    path = make_video("vfr.mp4", 30, **CASES["vfr.mp4"][1])
    with VideoReader(path) as reader:
        assert reader.info.variable_frame_rate
        np.testing.assert_allclose(reader.timestamps, VFR_PTS / 1000, atol=1e-3)
        # time * fps arithmetic would pick other frames; decode order does not
        assert [read_counter(reader.frame(i)) for i in (29, 6, 5, 0, 13)] == [29, 6, 5, 0, 13]


def test_stream_without_frame_count(make_video):
    path = make_video("vp9.webm", 24, codec="libvpx-vp9", gop_size=9)
    with av.open(str(path)) as container:
        assert container.streams.video[0].frames == 0
    with VideoReader(path) as reader:
        assert reader.num_frames == 24
        assert reader.index.keyframes.tolist() == [0, 9, 18]


def test_stream_without_timestamps(make_video):
    path = make_video("raw.h264", 20, gop_size=5)
    with VideoReader(path) as reader:
        assert not reader.index.seekable
        assert reader.num_frames == 20
        assert reader.duration > 0
        assert [read_counter(reader.frame(i)) for i in (7, 3, 19, 0)] == [7, 3, 19, 0]


def test_resize_on_decode(make_video):
    path = make_video("gop10.mp4", 40, gop_size=10)
    with VideoReader(path, size=(24, 40), interpolation="AREA") as reader:
        frame = reader.frame(13)
        assert frame.shape == (24, 40, 3) == reader.frame_shape
        assert frame.flags["C_CONTIGUOUS"]
        assert read_counter(frame) == 13
        assert reader.frames([1, 2]).shape == (2, 24, 40, 3)
    with pytest.raises(ValueError, match="size"):
        VideoReader(path, size=(0, 10))


def test_rotation(make_video):
    path = make_video("rot90.mp4", 6, rotation=90)
    with VideoReader(path) as reader:  # default: stored orientation, like decord
        assert reader.rotation == 90
        assert reader.frame(2).shape == (48, 64, 3)
        assert read_counter(reader.frame(2)) == 2
    with VideoReader(path, apply_rotation=True) as reader:
        assert reader.frame_shape == (64, 48, 3)
        frame = reader.frame(4)
        assert frame.shape == (64, 48, 3) and frame.flags["C_CONTIGUOUS"]
        assert read_counter(np.rot90(frame, k=-1)) == 4  # displayed = stored turned 90° counter-clockwise
    with VideoReader(path, apply_rotation=True, size=(32, 20)) as reader:
        assert reader.frame(1).shape == (32, 20, 3)


# ---------------------------------------------------------------------------- errors


def test_missing_and_non_files(tmp_path):
    with pytest.raises(VideoError, match="does not exist") as err:
        VideoReader(tmp_path / "nope.mp4")
    assert str(tmp_path / "nope.mp4") in str(err.value)
    with pytest.raises(VideoError, match="not a regular file"):
        VideoReader(tmp_path)
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(VideoError, match="empty"):
        VideoReader(tmp_path / "empty.mp4")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n" * 100)
    with pytest.raises(VideoError, match="cannot be opened as a video") as err:
        VideoReader(text)
    assert err.value.path == text
    assert isinstance(err.value, ValueError)


def test_audio_only_file(tmp_path):
    path = tmp_path / "audio.m4a"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("aac", rate=16000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        frame.sample_rate, frame.pts = 16000, 0
        for packet in [*stream.encode(frame), *stream.encode()]:
            container.mux(packet)
    with pytest.raises(VideoError, match="no video stream"):
        VideoReader(path)


def test_truncated_files(make_video, tmp_path):
    data = make_video("gop10.mp4", 40, gop_size=10).read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])  # index (moov) at the end is lost
    with pytest.raises(VideoError, match="cannot be opened"):
        VideoReader(cut)

    data = make_video("faststart.mp4", 30, gop_size=10, faststart=True).read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # index intact, frames missing
    with (
        VideoReader(cut) as reader,
        pytest.raises(VideoError, match="truncated file: the header declares 30"),
    ):
        reader.frame(0)

    cut.write_bytes(data[:-40])  # only the last frame's data is cut
    with VideoReader(cut, retries=2) as reader:
        assert read_counter(reader.frame(5)) == 5
        with pytest.raises(VideoError, match=r"decoding frame 29 failed \(after 2 retries\)") as err:
            reader.frame(29)
        assert str(cut) in str(err.value)
        assert reader.stats.retries == 2
        assert read_counter(reader.frame(6)) == 6  # still usable afterwards


def test_out_of_range_and_bad_index(make_video):
    with VideoReader(make_video("three.mp4", 3)) as reader:
        for bad in (3, -4, 100):
            with pytest.raises(
                VideoError, match=f"frame index {bad} out of range \\(the video has 3 frames\\)"
            ):
                reader.frame(bad)
        with pytest.raises(VideoError, match="out of range"):
            reader.frames([0, 3])
        with pytest.raises(VideoError, match="must be an integer"):
            reader.frame("x")  # type: ignore[arg-type]


def test_closed_reader(make_video):
    reader = VideoReader(make_video("three.mp4", 3))
    reader.frame(0)
    reader.close()
    with pytest.raises(VideoError, match="closed"):
        reader.frame(1)


def test_transient_errors_are_retried(make_video, monkeypatch):
    path = make_video("gop10.mp4", 40, gop_size=10)
    reader = VideoReader(path)
    original = VideoReader._start_decoder
    failures = iter([True, True])

    def flaky(self, target):
        if next(failures, False):
            raise av.error.InvalidDataError(1094995529, "simulated")
        return original(self, target)

    monkeypatch.setattr(VideoReader, "_start_decoder", flaky)
    assert read_counter(reader.frame(17)) == 17
    assert reader.stats.retries == 2
    reader.close()


def test_threading_off_gives_same_frames(make_video):
    path = make_video("open_gop.mp4", 40, gop_size=8, open_gop=True)
    with VideoReader(path, threads=1, cache_size=0) as one, VideoReader(path, cache_size=0) as auto:
        for i in (33, 7, 8, 0, 39, 16, 15):
            np.testing.assert_array_equal(one.frame(i), auto.frame(i))


def test_seek_lands_on_the_keyframe(case):
    path, _ = case
    with VideoReader(path, cache_size=0) as reader:
        for k in reader.index.keyframes[::-1]:  # backwards, so every access seeks
            before = reader.stats.decoded
            assert read_counter(reader.frame(int(k))) == k
            assert reader.stats.decoded - before == 1, f"seek for keyframe {k} decoded extra frames"
