"""The multi-pass single-image hand search: tile layout, the rotation mapping back to the image, the
piece-of-a-hand rule, the partner rule and crops, and no invented hands on images without hands."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from hand_model import needs_model

from handvla.hands.joints import OPENPOSE_PALM
from handvla.perception.hand_search import (
    _distinct,
    _part_of,
    _unrotated,
    is_partner,
    partner_crops,
    search_hands,
    tile_windows,
    without_pieces,
)
from handvla.perception.handedness import box_iou
from handvla.perception.landmark_net import aligned_crop
from handvla.perception.protocols import HandObservation
from handvla.perception.search_config import DEFAULT_SEARCH

MERGE_IOU = DEFAULT_SEARCH.merge_iou
PARTNER_CROP = DEFAULT_SEARCH.partner_crop
PARTNER_TURNS = DEFAULT_SEARCH.partner_turns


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


def test_a_piece_found_before_its_hand_is_dropped_at_the_end():
    """The full frame may read a hand's curled fingers as a small hand before the scan finds the whole
    one: the piece goes whichever came first; hands alike in size and hands apart stay, in their order."""
    big = _hand([[0.0, 0.0], [100.0, 120.0]])
    fingertip = _hand([[80.0, 90.0], [95.0, 115.0]])
    twin = _hand([[10.0, 20.0], [110.0, 130.0]], side="left")
    apart = _hand([[200.0, 200.0], [215.0, 225.0]])
    assert without_pieces([fingertip, apart, big, twin], DEFAULT_SEARCH) == [apart, big, twin]
    assert without_pieces([big, fingertip], DEFAULT_SEARCH) == [big]
    assert without_pieces([], DEFAULT_SEARCH) == []


def _open_hand(wrist: tuple[float, float], side: str, length: float = 100.0) -> HandObservation:
    """21 keypoints of a flat hand pointing up from ``wrist``: five fingers of four joints each."""
    points = [wrist]
    for finger in range(5):
        x = wrist[0] + (finger - 2) * 0.2 * length
        points += [(x, wrist[1] - length * (0.4 + 0.15 * k)) for k in range(4)]
    return _hand(np.array(points), side)


def test_a_partner_is_the_other_side_with_its_own_wrist():
    kept = _open_hand((100.0, 300.0), "left")
    clasped = _open_hand((170.0, 260.0), "right")  # overlapping, wrist and palm 0.95 hand sizes away
    relabelled = _open_hand((100.0, 365.0), "right")  # the kept hand read again, wrist down the forearm
    relabelled.keypoints_2d[1:] = kept.keypoints_2d[1:] + [5.0, 0.0]  # ... with its fingers where they were
    renamed = _open_hand((100.0, 300.0), "right")  # the kept hand read again, fingers moved, wrist kept
    renamed.keypoints_2d[1:] += [80.0, 0.0]
    finger = _open_hand((75.0, 250.0), "right", length=30.0)  # small, inside the kept hand
    assert is_partner("right", clasped.keypoints_2d, kept)
    assert not is_partner("left", clasped.keypoints_2d, kept)
    assert not is_partner("right", relabelled.keypoints_2d, kept)
    assert not is_partner("right", renamed.keypoints_2d, kept)
    assert not is_partner("right", finger.keypoints_2d, kept)


def test_a_hand_read_again_off_its_first_reading_is_merged_into_it():
    first = replace(_open_hand((100.0, 300.0), "right", length=50.0), score=0.99)  # a fist, say
    spread = first.keypoints_2d.copy()  # the same palm, with long fingers and under the other label
    fingers = [k for k in range(21) if k not in OPENPOSE_PALM]
    spread[fingers] = first.keypoints_2d[0] + 3.0 * (spread[fingers] - first.keypoints_2d[0])
    again = replace(_hand(spread, "left"), score=0.9)
    beside = replace(_open_hand((160.0, 300.0), "left", length=50.0), score=0.8)  # another hand, touching
    assert box_iou(again.keypoints_2d, first.keypoints_2d) < MERGE_IOU  # the IoU alone keeps both
    assert box_iou(beside.keypoints_2d, first.keypoints_2d) < MERGE_IOU
    assert _distinct([beside, again, first]) == [first, beside]
    assert _distinct([beside, again], known=[first]) == [beside]


def test_partner_crops_turn_the_kept_hands_crop_about_its_centre():
    hand = _open_hand((100.0, 300.0), "left")
    base = aligned_crop(hand.keypoints_2d)
    crops = partner_crops(hand)
    assert len(crops) == len(PARTNER_TURNS)
    for crop, turn in zip(crops, PARTNER_TURNS, strict=True):
        assert crop.center == base.center
        assert np.isclose(crop.side, PARTNER_CROP * base.side)
        assert np.isclose(np.degrees(crop.angle - base.angle), turn)


@needs_model
def test_no_hands_invented_on_images_without_hands():
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    flat = np.full((300, 200, 3), 90, dtype=np.uint8)
    stripes = np.zeros((360, 480, 3), dtype=np.uint8)
    stripes[:, ::16] = 255
    for image in (noise, flat, stripes):
        assert search_hands(image) == []
