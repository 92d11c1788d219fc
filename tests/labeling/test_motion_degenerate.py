"""Motion labeling never fails a video for a degenerate geometry: generated clips that give the camera
estimators nothing or too little to work with still give a valid episode, with the fallback noted."""

from __future__ import annotations

import numpy as np
import pytest
from hand_model import needs_model

from handvla.episodes import check_episode_file, write_episode
from handvla.labeling import MotionOptions, label_motion
from handvla.video.writer import write_video

H, W = 120, 160


def _texture(seed: int, height: int, width: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (height // 4 + 1, width // 4 + 1, 3), dtype=np.uint8)
    return np.kron(small, np.ones((4, 4, 1), np.uint8))[:height, :width]


def _pan(seed: int, n: int, step: int = 3) -> list[np.ndarray]:
    scene = _texture(seed, H, W + step * n)
    return [np.ascontiguousarray(scene[:, step * t : step * t + W]) for t in range(n)]


def _moving_block_on_still_background(n: int) -> list[np.ndarray]:
    """A still background with a large textured block sliding across it (someone moving in front of a
    fixed camera)."""
    background, block = _texture(1, H, W), _texture(2, 60, 50)
    frames = []
    for t in range(n):
        f = background.copy()
        x = 5 + 8 * t
        f[30:90, x : x + 50] = block[:, : min(50, W - x)]
        frames.append(f)
    return frames


CLIPS = {
    "textureless": lambda: [np.full((H, W, 3), 128, np.uint8)] * 12,
    "repeated_frames": lambda: [_texture(3, H, W)] * 12,
    "two_frames": lambda: _pan(4, 2),
    "one_huge_jump": lambda: _pan(5, 6) + _pan(6, 6),
    "people_no_camera_motion": lambda: _moving_block_on_still_background(12),
}


@needs_model
@pytest.mark.parametrize("force_moving", [None, True], ids=["decided", "forced_moving"])
@pytest.mark.parametrize("name", list(CLIPS))
def test_degenerate_clip_gives_a_valid_episode(tmp_path, name, force_moving):
    frames = CLIPS[name]()
    video = write_video(tmp_path / f"{name}.mp4", frames, fps=30.0)
    res = label_motion(video, MotionOptions(force_moving=force_moving))
    ep = res.episode
    assert ep.num_frames == len(frames)
    assert np.isfinite(ep.extrinsics).all() and np.isfinite(res.K_work).all()
    write_episode(tmp_path / "ep.npy", ep)
    check = check_episode_file(tmp_path / "ep.npy")
    assert check.valid, check.problems
    if force_moving and name in ("textureless", "repeated_frames"):  # nothing an SfM could use
        assert any("SfM failed" in note for note in res.notes), res.notes
    if name == "people_no_camera_motion" and force_moving is None:
        assert not res.motion.moving  # the moving block is not camera motion
