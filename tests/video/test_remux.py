import numpy as np
import pytest

from handvla.video.errors import VideoError
from handvla.video.reader import VideoReader
from handvla.video.remux import place_video
from handvla.video.writer import write_video


def test_place_video_links_remuxes_and_refuses(tmp_path):
    frames = [np.full((32, 48, 3), 20 * k, np.uint8) for k in range(6)]
    write_video(tmp_path / "a.mp4", frames, fps=10)
    assert place_video(tmp_path / "a.mp4", tmp_path / "out/a.MP4") == "linked"
    assert place_video(tmp_path / "a.mp4", tmp_path / "out/a.MP4") == "present"  # the same link again
    assert place_video(tmp_path / "a.mp4", tmp_path / "out/a.webm") == "remuxed"  # H.264 in Matroska
    with VideoReader(tmp_path / "a.mp4") as src, VideoReader(tmp_path / "out/a.webm") as dst:
        assert dst.codec == src.codec and len(dst) == len(src) == 6
        for k in range(6):
            np.testing.assert_array_equal(dst.frame(k), src.frame(k))
    assert not list((tmp_path / "out").glob(".*"))  # no temporary file left
    with pytest.raises(VideoError, match=r"a\.webm: already exists"):
        place_video(tmp_path / "a.mp4", tmp_path / "out/a.webm")
    with pytest.raises(VideoError, match=r"no container known for the extension '\.avi'"):
        place_video(tmp_path / "a.mp4", tmp_path / "out/a.avi")
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(VideoError, match=r"junk\.mp4: cannot open"):
        place_video(tmp_path / "junk.mp4", tmp_path / "out/junk.webm")
