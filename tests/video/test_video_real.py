"""VideoReader on the real test clips (in ../shared/data; skipped when absent).

Frames are compared by hash against a plain sequential PyAV decode, to keep memory small for the
1080p clip.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import av
import numpy as np
import pytest

from handvla.video import VideoReader

# relpath -> (frames, height, width, fps, random batches covering all frames, random single reads)
CLIPS = {
    "vitra_example/03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4": (25, 368, 480, 30.0, 1, 25),
    "hawor_kitchen/video_0.mp4": (121, 1080, 1920, 30.0, 2, 3),
    "static_bimanual/human-web.mp4": (203, 468, 680, 10.0, 2, 4),
}


def _digest(frame: np.ndarray) -> str:
    assert frame.dtype == np.uint8
    return hashlib.blake2b(frame.tobytes(), digest_size=16).hexdigest() + str(frame.shape)


def _sequential_digests(path: Path) -> list[str]:
    with av.open(str(path)) as container:
        container.streams.video[0].thread_type = "AUTO"
        return [_digest(f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]


@pytest.mark.parametrize("relpath", sorted(CLIPS))
def test_real_clip_random_access_equals_sequential(relpath, shared_file):
    path = shared_file(relpath)
    n, height, width, fps, n_batches, n_single = CLIPS[relpath]
    reference = _sequential_digests(path)
    assert len(reference) == n
    rng = np.random.default_rng(0)
    with VideoReader(path, cache_size=0) as reader:
        assert (reader.num_frames, reader.height, reader.width) == (n, height, width)
        assert reader.fps == pytest.approx(fps)
        assert reader.duration == pytest.approx(n / fps, abs=1e-3)
        # every frame, in a random order, in batches (each batch decodes a GOP once)
        order = rng.permutation(n)
        for chunk in np.array_split(order, n_batches):
            batch = reader.frames(chunk)
            assert [_digest(f) for f in batch] == [reference[i] for i in chunk]
        # single random reads (each seeks to its keyframe and decodes forward)
        for i in rng.choice(n, size=n_single, replace=False):
            frame = reader.frame(int(i))
            assert frame.flags["C_CONTIGUOUS"]  # PyAV's own arrays are not, for these widths
            assert _digest(frame) == reference[i], f"frame {i}"
