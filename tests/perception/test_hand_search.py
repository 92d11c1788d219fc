"""The multi-pass single-image hand search: tile layout, the rotation mapping back to the image, the
piece-of-a-hand rule, and no invented hands on images without hands."""

from __future__ import annotations

import numpy as np
from hand_model import needs_model

from handvla.perception.hand_search import _part_of, _unrotated, search_hands, tile_windows
from handvla.perception.protocols import HandObservation


def _hand(points: np.ndarray, side: str = "right") -> HandObservation:
    return HandObservation(side, 0.9, np.asarray(points, dtype=np.float64), np.zeros(len(points)),
                           np.zeros((len(points), 3)))  # fmt: skip


def test_tiles_cover_the_image_and_end_at_its_borders():
    for h, w in ((480, 640), (334, 512), (224, 224), (1707, 1280)):
        for scale in (0.75, 0.5):
            tiles = tile_windows((h, w), scale)
            side = tiles[0][2]
            assert side == round(min(h, w) * scale)
            covered = np.zeros((h, w), dtype=bool)
            for x, y, s in tiles:
                assert 0 <= x <= w - s and 0 <= y <= h - s
                covered[y : y + s, x : x + s] = True
            assert covered.all()


def test_rotated_detections_map_back_to_the_image():
    rng = np.random.default_rng(0)
    h, w = 30, 50
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    # pixel centres (x + 0.5, y + 0.5) in the edge convention MediaPipe's normalised coordinates use
    ys, xs = rng.integers(0, h, 10), rng.integers(0, w, 10)
    for turns in (1, 3):
        rotated = np.rot90(image, turns)
        # where those pixels went in the rotated image
        marks = np.zeros((h, w), dtype=np.int64)
        marks[ys, xs] = np.arange(1, 11)
        rot_marks = np.rot90(marks, turns)
        r_ys, r_xs = np.nonzero(rot_marks)
        order = np.argsort(rot_marks[r_ys, r_xs])
        pts = np.stack([r_xs[order] + 0.5, r_ys[order] + 0.5], axis=1)
        back = _unrotated(_hand(pts), turns, (h, w)).keypoints_2d
        np.testing.assert_allclose(back, np.stack([xs + 0.5, ys + 0.5], axis=1))
        assert rotated.shape[:2] == (w, h)


def test_a_small_hand_inside_a_kept_hand_is_a_piece_of_it():
    big = _hand([[0.0, 0.0], [100.0, 120.0]])
    fingertip = _hand([[80.0, 90.0], [95.0, 115.0]])
    twin = _hand([[10.0, 20.0], [110.0, 130.0]], side="left")  # interlocked hands: alike in size
    apart = _hand([[200.0, 200.0], [215.0, 225.0]])
    assert _part_of(fingertip.keypoints_2d, [big])
    assert not _part_of(twin.keypoints_2d, [big])
    assert not _part_of(apart.keypoints_2d, [big])


@needs_model
def test_no_hands_invented_on_images_without_hands():
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    flat = np.full((300, 200, 3), 90, dtype=np.uint8)
    stripes = np.zeros((360, 480, 3), dtype=np.uint8)
    stripes[:, ::16] = 255
    for image in (noise, flat, stripes):
        assert search_hands(image) == []
