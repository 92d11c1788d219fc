"""The small encoder and the frame-counter pattern."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from handvla.video import VideoError, VideoReader, VideoWriter, counter_frame, read_counter, write_video


def test_counter_pattern_round_trip():
    for index in (0, 1, 2, 255, 1000, 2**16 - 1):
        frame = counter_frame(index, 48, 64)
        assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
        assert read_counter(frame) == index
    assert read_counter(counter_frame(77, 9, 13)) == 77
    with pytest.raises(ValueError):
        counter_frame(2**16, 48, 64)
    with pytest.raises(ValueError):
        counter_frame(1, 4, 64)


@pytest.mark.parametrize(
    ("codec", "ext", "decoder"),
    [("libx264", "mp4", "h264"), ("mpeg4", "mp4", "mpeg4"), ("libvpx-vp9", "webm", "vp9")],
)
def test_write_and_read_back(tmp_path, codec, ext, decoder):
    path = write_video(tmp_path / f"v.{ext}", (counter_frame(i, 32, 48) for i in range(12)), 24, codec=codec)
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        assert container.streams.video[0].codec_context.name == decoder
    assert [read_counter(f) for f in frames] == list(range(12))


def test_gop_size_places_keyframes_exactly(tmp_path):
    path = write_video(tmp_path / "g.mp4", (counter_frame(i, 32, 48) for i in range(23)), 30, gop_size=5)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        keys = sorted(p.pts for p in container.demux(stream) if p.size and p.is_keyframe)
        assert [int(k * stream.time_base * 30 + Fraction(1, 2)) for k in keys] == [0, 5, 10, 15, 20]


def test_irregular_pts_and_rotation(tmp_path):
    pts = [0, 10, 60, 61, 200]
    path = write_video(
        tmp_path / "v.mp4",
        (counter_frame(i, 32, 48) for i in range(5)),
        30,
        pts=pts,
        time_base=Fraction(1, 1000),
        rotation=-90,
    )
    with VideoReader(path) as reader:
        np.testing.assert_allclose(reader.timestamps, np.array(pts) / 1000, atol=1e-4)
        assert reader.rotation == -90


def test_odd_size_uses_yuv444(tmp_path):
    path = write_video(tmp_path / "odd.mp4", (counter_frame(i, 45, 67) for i in range(4)), 30)
    with av.open(str(path)) as container:
        assert container.streams.video[0].codec_context.pix_fmt == "yuv444p"


def test_writer_errors(tmp_path):
    with VideoWriter(tmp_path / "e.mp4") as writer:
        with pytest.raises(ValueError, match="uint8"):
            writer.write(np.zeros((8, 8, 3), np.float32))
        writer.write(counter_frame(0, 16, 16))
        with pytest.raises(ValueError, match="is \\(8, 8\\)"):
            writer.write(np.zeros((8, 8, 3), np.uint8))
        with pytest.raises(ValueError, match="pts must increase"):
            writer.write(counter_frame(1, 16, 16), pts=0)
        assert writer.frames_written == 1
    with pytest.raises(VideoError, match="unavailable"):
        write_video(tmp_path / "x.mp4", [counter_frame(0, 16, 16)], codec="no-such-codec")
    with pytest.raises(VideoError, match="cannot be created"):
        VideoWriter(tmp_path / "missing_dir" / "x.mp4")
