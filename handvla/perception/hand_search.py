"""Single-image hand search beyond one palm-detector pass: tiles, rotations, the mirror image, verified.

MediaPipe's palm detector sees the whole image at 192x192; it misses hands that fill the frame side on,
hands that hold things, fists, and hands cut by the border. Its landmark model is much more robust once
it is given a crop that holds the hand. `search_hands` therefore runs, on one RGB image, the steps below;
their thresholds (``max_hands``, ``same_hand``, ...) are the fields of a frozen
`handvla.perception.search_config.HandSearchConfig`, whose defaults are the values it was tuned with. With
``fast`` only step 1 runs (one pass of the detector on the frame and one on its mirror image), for bulk
images.

1. **the full frame** (and its mirror image for the side vote, `handvla.perception.handedness`), up to
   ``max_hands`` hands per landmarker call (here and in every pass). The landmarker may report one hand
   two or three times, under either label, when it holds several hands: its hands are made distinct by
   the merge rule of step 3, the most confident kept. The search goes on whatever this finds: a third
   hand, or a small one, is only found by the passes that follow.
2. **Extra passes**, each one landmarker call: the mirror image (when the full frame found
   nothing, so it was not run yet), the two 90° rotations (hands entering from the bottom or the sides
   of egocentric views are then upright), and overlapping square tiles at ``tile_scales`` of the short
   side with ``tile_overlap`` (zoomed in: a small or partly hidden hand fills more of the detector's
   input). Every hand found is mapped back to the image's pixels.
3. **Merge**: two readings are one hand when their keypoint boxes overlap (IoU >= ``merge_iou``) or when
   the wrist or the palm centre (wrist and four MCPs) of one lies within ``same_hand`` times the other's
   size of the other's (a hand read again under the other label, shifted along its forearm or with its
   fingers renamed, can overlap its first reading less than that IoU; two hands cannot share a wrist
   or a palm). Candidates are merged, the most confident kept; a candidate that is a hand already kept
   is that hand.
4. **Verify** each new hand with the landmark model itself: a square crop centred on its keypoint box,
   ``verify_crop`` times the box's longer side, is searched again (and its mirror image, for the side
   vote). The hand is kept when a hand is found there whose box overlaps the candidate's
   (IoU >= ``merge_iou``) and whose side the crop and its mirror image agree on (voted probability >=
   ``verify_side_score``: the views of a real hand agree, those of hand-like texture, a face or a printed
   photo, need not), and when the landmark network, read in crops aligned on that re-detection, settles
   on a hand (the test of step 5: presence at least ``accept_presence`` on the most self-consistent of its
   re-reads; shiny kitchen fittings pass the landmarker's own checks and fail this one). That
   re-detection, fitted in a crop that frames the hand, replaces the candidate. A candidate the model
   does not find again when it is framed is dropped, and so is one that
   is a piece of a hand already kept (half of its box inside that hand's, less than ``part_size`` of its
   size: a finger read as a small hand). This is what keeps the extra passes from inventing hands, and
   why they may look for candidates at a lower confidence (``candidate_confidence``) than the one the
   full frame and the verification use.
5. **Landmark scan**: the palm detector never fires on
   some hands (fists, hands side on), which the landmark network reads well once a crop frames them
   (`handvla.perception.landmark_net`). The network reads `scan_crops` (the whole image and the tiles,
   upright); a window whose presence is at least ``scan_presence`` is re-read ``refine_steps`` + 1 times,
   each time in the crop aligned on the previous reading (as MediaPipe's tracking does), and the
   re-read that moves least under its own next re-read (the most self-consistent one; a fist's re-reads
   can drift down the forearm) is kept if its presence is at least ``accept_presence``. Such readings,
   the most self-consistent first, become hands when they overlap no hand kept so far (nor are a piece of
   one) and when the same crop mirrored is read as a hand too (presence at least ``scan_presence``) of the
   mirrored side (voted probability at least ``verify_side_score``).
6. **Partner** (``partner``, off by default: it recovers one hand of the tuning split and none of the
   held-out photos), when exactly one hand is kept: hands clasped, interlocked or
   folded into each other hide the second hand from the palm detector, and the upright crops of steps 2
   and 5 frame both at once, which the network reads as the hand already found. The other hand of such a
   pair points another way, so the network reads `partner_crops` of the kept hand (its aligned crop,
   ``partner_crop`` times larger, turned by each of ``partner_turns``), follows every present reading to a
   settled hand as in step 5, and keeps the most self-consistent one that is a partner (`is_partner`)
   and whose mirrored crop agrees on its side (as in step 5). A partner is of the other side, not a
   piece of the kept hand, and has both its wrist and the centre of its palm (wrist and four MCPs) at
   least ``partner_apart`` times the kept hand's size from the kept hand's: a re-read of the kept
   hand under the other label keeps one of the two where it was (its wrist when the fingers are
   renamed, its palm when the wrist slides up the forearm), while two hands have two palms and the
   wrists of a clasp sit on either side of it. A partner may overlap the kept hand: that is what the
   other steps' overlap rule cannot let through.
7. **Size**: a hand whose keypoint box is under ``min_hand_px`` on its longer side is dropped wherever it
   was found (before it can block another reading): the zoomed tiles make the detector fire on
   blobs of a few pixels, and a hand that small gives no usable keypoints anyway. At the end a hand that
   is a piece of another hand kept (step 4's rule, whichever of the two was found first) is dropped too:
   on a hand that fills the image the full frame's palm detector can fire on its curled fingers alone,
   and the scan then finds the whole hand.
8. **Body** (``body``, on by default; `handvla.perception.body_hands`): the people of the image
   (`handvla.perception.body_pose`, one pose pass; with ``movenet`` also those of
   `handvla.perception.movenet`, one pass for up to six people) propose, before step 6, a small grid of
   crops beyond each wrist that no hand holds, read as the scan's windows are (step 5's rules); and at
   the end each hand whose wrist lies at a visible pose wrist takes that arm's side, whatever the hand
   network said. With no body in view (egocentric images) the sides stay those of the mirror vote. Mirrored
   passes are mapped back to the image before this step, so the body's sides and the hands' are those
   of one view.
9. **Second detector** (``handtrack``, off by default; the ``mediapipe+handtrack`` spec): the boxes of
   `handvla.perception.handtrack` (an SSD detector trained apart from MediaPipe) that hold no hand's palm
   centre propose, before step 6, crops ``handtrack_crop`` times their longer side, one per turn of
   ``handtrack_turns``, read as the scan's windows are (step 5's rules). One detector pass (a small
   SSD at 320 px, far cheaper than a landmarker call) plus a scan window's cost per crop.

Cost per image, in landmarker calls (each one palm detection plus one landmark pass per hand, about as
fast as a full-frame call on these input sizes, since MediaPipe resizes every input): 2 for the full
frame and its mirror image, 1 more for the mirror image at candidate confidence when those found
nothing, 2 rotations, the tiles (``ceil`` of the tile count per
scale along each side, about 3x3 + 2x2 on a 4:3 image) + 2 per merged candidate (and ``refine_steps`` +
2 network passes per re-detected one), then the scan: one
landmark-network pass per scan window, ``refine_steps`` + 2 per window that holds a hand, one per mirror
check (a network pass costs a fraction of a landmarker call: no palm detection), and for the partner
search one pass per turn and ``refine_steps`` + 2 per turn that holds a hand. The body adds one pose
detector pass and one pose landmark pass per person, and each forearm crop (12 per free wrist by
default) costs what a scan window does.
With ``fast``: the 2 calls of the full frame and its mirror image (and the body's passes when it is on).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from handvla.perception.body_hands import body_sides, forearm_crops, same_person
from handvla.perception.body_pose import Body, BodyNet
from handvla.perception.handedness import box_iou, mirror_vote, palm_centre, unmirror
from handvla.perception.handtrack import handtrack_crops
from handvla.perception.landmark_net import Crop, LandmarkNet, NetHand, aligned_crop
from handvla.perception.mediapipe_hands import (
    HandModelError,
    crop_square,
    open_landmarker,
    run_landmarker,
    shifted,
    warn_missing_model,
)
from handvla.perception.movenet import shared_movenet
from handvla.perception.protocols import HandObservation
from handvla.perception.search_config import DEFAULT_SEARCH, HandSearchConfig


def _unrotated(obs: HandObservation, quarter_turns: int, size: tuple[int, int]) -> HandObservation:
    """A hand found in ``np.rot90(image, quarter_turns)`` (1: counter-clockwise, 3: clockwise), in the
    pixels of ``image`` of ``size = (height, width)``."""
    h, w = size
    x, y = obs.keypoints_2d[:, 0], obs.keypoints_2d[:, 1]
    back = np.stack([w - y, x], axis=1) if quarter_turns == 1 else np.stack([y, h - x], axis=1)
    return replace(obs, keypoints_2d=back)


def _voted(landmarker, image: np.ndarray) -> list[HandObservation]:
    """Hands of ``image`` with their sides voted with its mirror image."""
    hands = run_landmarker(landmarker, image)
    if hands:
        mirrored = run_landmarker(landmarker, np.ascontiguousarray(image[:, ::-1]))
        hands = mirror_vote(hands, mirrored, image.shape[1])
    return hands


def tile_windows(
    size: tuple[int, int], scale: float, overlap: float = DEFAULT_SEARCH.tile_overlap
) -> list[tuple[int, int, int]]:
    """Square tiles ``(x0, y0, side)`` of ``scale`` times the short side of an image of ``(height, width)``,
    stepping by ``(1 - overlap)`` of a tile and ending flush with the right and bottom borders."""
    h, w = size
    side = max(1, int(round(min(h, w) * scale)))
    step = max(1, int(round(side * (1.0 - overlap))))

    def starts(length: int) -> list[int]:
        last = max(length - side, 0)
        return sorted({*range(0, last + 1, step), last})

    return [(x, y, side) for y in starts(h) for x in starts(w)]


def _verify(
    landmarker, image: np.ndarray, candidate: HandObservation, config: HandSearchConfig
) -> HandObservation | None:
    """The candidate found again in a crop framing it (module docstring, step 4), or None."""
    lo, hi = candidate.keypoints_2d.min(0), candidate.keypoints_2d.max(0)
    side = int(np.ceil(config.verify_crop * max(float((hi - lo).max()), 8.0)))
    x0, y0 = (np.round((lo + hi) / 2.0) - side // 2).astype(int)
    found = [shifted(h, x0, y0) for h in _voted(landmarker, crop_square(image, int(x0), int(y0), side))]
    ious = [box_iou(h.keypoints_2d, candidate.keypoints_2d) for h in found]
    if not ious or max(ious) < config.merge_iou:
        return None
    best = found[int(np.argmax(ious))]
    return best if best.score >= config.verify_side_score else None


def _overlaps(
    points: np.ndarray, hands: list[HandObservation], config: HandSearchConfig = DEFAULT_SEARCH
) -> bool:
    """Whether the keypoints ``points`` ``(21, 2)`` are one of ``hands``: box IoU >= ``merge_iou``, or the
    wrist or the palm centre within ``same_hand`` times that hand's size of its own (step 3)."""
    return any(
        box_iou(points, h.keypoints_2d) >= config.merge_iou or _apart(points, h) < config.same_hand
        for h in hands
    )


def _distinct(
    hands: list[HandObservation],
    known: Sequence[HandObservation] = (),
    config: HandSearchConfig = DEFAULT_SEARCH,
) -> list[HandObservation]:
    """``hands``, most confident first, less those that are (`_overlaps`) one of ``known`` or of a more
    confident one kept."""
    kept: list[HandObservation] = []
    for hand in sorted(hands, key=lambda h: -h.score):
        if not _overlaps(hand.keypoints_2d, list(known) + kept, config):
            kept.append(hand)
    return kept


def _apart(points: np.ndarray, hand: HandObservation) -> float:
    """The smaller of the wrist and the palm-centre distances between the keypoints ``points`` ``(21, 2)``
    and ``hand``'s, over ``hand``'s size."""
    wrist = np.linalg.norm(points[0] - hand.keypoints_2d[0])
    centre = np.linalg.norm(palm_centre(points) - palm_centre(hand.keypoints_2d))
    return float(min(wrist, centre)) / max(_hand_side(hand), 1e-9)


def _part_of(
    points: np.ndarray, hands: list[HandObservation], config: HandSearchConfig = DEFAULT_SEARCH
) -> bool:
    """Whether the keypoints ``points`` ``(21, 2)`` are a piece of one of ``hands`` (module docstring,
    step 4): at least half of their box inside that hand's, and its longer side under ``part_size`` of that
    hand's."""
    lo, hi = points.min(0), points.max(0)
    area = max(float(np.prod(hi - lo)), 1e-9)
    for hand in hands:
        hlo, hhi = hand.keypoints_2d.min(0), hand.keypoints_2d.max(0)
        inside = float(np.prod(np.clip(np.minimum(hi, hhi) - np.maximum(lo, hlo), 0.0, None))) / area
        if inside >= 0.5 and (hi - lo).max() < config.part_size * (hhi - hlo).max():
            return True
    return False


def without_pieces(hands: Sequence[HandObservation], config: HandSearchConfig) -> list[HandObservation]:
    """``hands`` in their order less those that are a piece (`_part_of`) of a larger one kept (step 7)."""
    kept: list[HandObservation] = []
    for hand in sorted(hands, key=_hand_side, reverse=True):
        if not _part_of(hand.keypoints_2d, kept, config):
            kept.append(hand)
    kept_ids = {id(hand) for hand in kept}
    return [hand for hand in hands if id(hand) in kept_ids]


def scan_crops(size: tuple[int, int], config: HandSearchConfig = DEFAULT_SEARCH) -> list[Crop]:
    """The windows of the landmark scan on an image of ``(height, width)``: the whole image (a square of its
    longer side about its centre) and the tiles of `tile_windows` at ``tile_scales``, each upright."""
    h, w = size
    crops = [Crop((w / 2.0, h / 2.0), float(max(h, w)))]
    for scale in config.tile_scales:
        crops += [
            Crop((x0 + side / 2.0, y0 + side / 2.0), float(side))
            for x0, y0, side in tile_windows(size, scale, config.tile_overlap)
        ]
    return crops


def _settled(
    net: LandmarkNet, image: np.ndarray, reading: NetHand, config: HandSearchConfig
) -> tuple[NetHand, float] | None:
    """A scan reading followed to a hand (module docstring, step 5): ``(reading, drift)`` for the most
    self-consistent of ``refine_steps`` re-reads in aligned crops (``drift``: mean keypoint move to its own
    next re-read over the hand's size), or None when none is present enough."""
    readings = [reading]
    for _ in range(config.refine_steps + 1):
        readings.append(net(image, aligned_crop(readings[-1].keypoints_2d)))
    best: tuple[NetHand, float] | None = None
    for current, following in itertools.pairwise(readings[1:]):
        if current.presence < config.accept_presence:
            continue
        size = max(float(np.ptp(current.keypoints_2d, axis=0).max()), 1e-9)
        drift = float(np.linalg.norm(following.keypoints_2d - current.keypoints_2d, axis=1).mean()) / size
        if best is None or drift < best[1]:
            best = (current, drift)
    return best


def _net_hand(
    net: LandmarkNet, image: np.ndarray, reading: NetHand, config: HandSearchConfig
) -> HandObservation | None:
    """A settled reading as a hand when its mirror image is a hand too and the two agree on its side."""
    mirrored = net(image, reading.crop, mirror=True)
    if mirrored.presence < config.scan_presence:
        return None
    right = (reading.right + 1.0 - mirrored.right) / 2.0
    vote = max(right, 1.0 - right)
    if vote < config.verify_side_score:
        return None
    return HandObservation(
        side="right" if right >= 0.5 else "left",
        score=float(min(reading.presence, vote)),
        keypoints_2d=reading.keypoints_2d,
        keypoints_z=reading.keypoints_z - reading.keypoints_z[0],
        world=reading.world,
    )


def scan_hands(
    image: np.ndarray,
    hands: list[HandObservation],
    model_path: str | Path | None = None,
    config: HandSearchConfig = DEFAULT_SEARCH,
) -> list[HandObservation]:
    """The hands the landmark network finds on its own in `scan_crops` of ``image`` beyond ``hands``
    (module docstring, step 5), the most self-consistent readings first."""
    return _scan(LandmarkNet(model_path), image, hands, config)


def _scan(
    net: LandmarkNet, image: np.ndarray, hands: list[HandObservation], config: HandSearchConfig
) -> list[HandObservation]:
    """`scan_hands` with an open network."""
    return read_crops(net, image, scan_crops(image.shape[:2], config), hands, config)


def read_crops(
    net: LandmarkNet,
    image: np.ndarray,
    crops: Sequence[Crop],
    hands: list[HandObservation],
    config: HandSearchConfig,
) -> list[HandObservation]:
    """The hands the landmark network settles on in ``crops`` of ``image`` beyond ``hands`` (step 5's
    rules: followed, not one of the known hands nor a piece of one, the mirrored crop agreeing on the
    side), the most self-consistent readings first."""
    settled: list[tuple[NetHand, float]] = []
    for crop in crops:
        reading = net(image, crop)
        if (
            reading.presence >= config.scan_presence
            and (result := _settled(net, image, reading, config)) is not None
        ):
            settled.append(result)
    found: list[HandObservation] = []
    for reading, _ in sorted(settled, key=lambda pair: pair[1]):
        known = hands + found
        if _overlaps(reading.keypoints_2d, known, config) or _part_of(reading.keypoints_2d, known, config):
            continue
        hand = _net_hand(net, image, reading, config)
        if hand is not None:
            found.append(hand)
    return found


def partner_crops(hand: HandObservation, config: HandSearchConfig = DEFAULT_SEARCH) -> list[Crop]:
    """The crops where the partner of ``hand`` is looked for (module docstring, step 6): its aligned crop
    ``partner_crop`` times larger, turned by each of ``partner_turns`` degrees."""
    base = aligned_crop(hand.keypoints_2d)
    return [
        Crop(base.center, base.side * config.partner_crop, base.angle + np.radians(turn))
        for turn in config.partner_turns
    ]


def is_partner(
    side: str, points: np.ndarray, hand: HandObservation, config: HandSearchConfig = DEFAULT_SEARCH
) -> bool:
    """Whether a reading of ``side`` at keypoints ``points`` ``(21, 2)`` px may be the other hand of a pair
    with ``hand`` (module docstring, step 6)."""
    if side == hand.side or _part_of(points, [hand], config):
        return False
    return _apart(points, hand) >= config.partner_apart


def _partner(
    net: LandmarkNet, image: np.ndarray, hand: HandObservation, config: HandSearchConfig = DEFAULT_SEARCH
) -> HandObservation | None:
    """The partner of ``hand`` (module docstring, step 6), or None."""
    settled: list[tuple[NetHand, float]] = []
    for crop in partner_crops(hand, config):
        reading = net(image, crop)
        if (
            reading.presence >= config.scan_presence
            and (result := _settled(net, image, reading, config)) is not None
        ):
            settled.append(result)
    for reading, _ in sorted(settled, key=lambda pair: pair[1]):
        side = "right" if reading.right >= 0.5 else "left"
        if not is_partner(side, reading.keypoints_2d, hand, config):
            continue
        found = _net_hand(net, image, reading, config)
        if found is not None and found.side == side:
            return found
    return None


def search_hands(
    image_rgb: np.ndarray,
    model_path: str | Path | None = None,
    confidence: float = 0.3,
    config: HandSearchConfig = DEFAULT_SEARCH,
) -> list[HandObservation]:
    """Every hand of one RGB ``(H, W, 3)`` uint8 image, two of one side included (module docstring);
    pixels of that image."""
    image = np.ascontiguousarray(image_rgb, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
    bodies = find_bodies(image, config)
    with open_landmarker(model_path, confidence, num_hands=config.max_hands) as landmarker:
        found = large_enough(_voted(landmarker, image), config)
        hands = _distinct(found, config=config)
        if config.fast:
            return body_sides(hands, bodies, config)
        net = LandmarkNet(model_path)
        hands += _extra_passes(landmarker, net, image, hands, model_path, confidence, config)
    hands = large_enough(hands, config)  # a verified re-read may shrink
    found = _scan(net, image, hands, config)
    hands += large_enough(found, config)
    if bodies:
        crops = forearm_crops(bodies, hands, config)
        hands += large_enough(read_crops(net, image, crops, hands, config), config)
    if config.handtrack:
        crops = handtrack_crops(image, hands, config)
        hands += large_enough(read_crops(net, image, crops, hands, config), config)
    if config.partner and len(hands) == 1:
        partner = _partner(net, image, hands[0], config)
        hands += large_enough([partner] if partner is not None else [], config)
    return body_sides(without_pieces(hands, config), bodies, config)


def find_bodies(image: np.ndarray, config: HandSearchConfig, blazepose: BodyNet | None = None) -> list[Body]:
    """The people of ``image`` for the body rules (step 8): BlazePose's (``blazepose``, else one opened
    here) when ``body`` is on, then MoveNet's when ``movenet`` is (those at none of BlazePose's wrists);
    a missing model skips its network with a warning, once per process, saying why."""
    bodies: list[Body] = []
    if config.body:
        try:
            net = blazepose if blazepose is not None else BodyNet()
            bodies = net(image, config.max_bodies, config.body_score)
        except HandModelError as err:
            warn_missing_model("the body pose", str(err))
    if config.movenet:
        try:
            people = shared_movenet()(
                image, min_score=config.movenet_score, keypoint_score=config.movenet_keypoint
            )
        except HandModelError as err:
            warn_missing_model("MoveNet", str(err))
            people = []
        bodies += [person for person in people if not any(same_person(person, b, config) for b in bodies)]
    return bodies


def _extra_passes(
    landmarker,
    net: LandmarkNet,
    image: np.ndarray,
    hands: list[HandObservation],
    model_path: str | Path | None,
    confidence: float,
    config: HandSearchConfig,
) -> list[HandObservation]:
    """The new hands of steps 2-4 beyond the full frame's ``hands``: the candidates of the mirror image
    (when ``hands`` is empty), the turns and the tiles, merged and verified."""
    size = image.shape[:2]
    seeker_confidence = min(confidence, config.candidate_confidence)
    candidates: list[HandObservation] = []
    with open_landmarker(model_path, seeker_confidence, num_hands=config.max_hands) as seeker:
        if not hands:
            mirrored = run_landmarker(seeker, np.ascontiguousarray(image[:, ::-1]))
            candidates += [unmirror(h, size[1]) for h in mirrored]
        for turns in (1, 3):
            rotated = np.ascontiguousarray(np.rot90(image, turns))
            candidates += [_unrotated(h, turns, size) for h in run_landmarker(seeker, rotated)]
        for scale in config.tile_scales:
            for x0, y0, side in tile_windows(size, scale, config.tile_overlap):
                tile = np.ascontiguousarray(image[y0 : y0 + side, x0 : x0 + side])
                candidates += [shifted(h, x0, y0) for h in run_landmarker(seeker, tile)]
    candidates = large_enough(candidates, config)
    new: list[HandObservation] = []
    for candidate in _distinct(candidates, hands, config):
        verified = _verify(landmarker, image, candidate, config)
        known = hands + new
        if (
            verified is None
            or _overlaps(verified.keypoints_2d, known, config)
            or _part_of(verified.keypoints_2d, known, config)
        ):
            continue
        if _settled(net, image, net(image, aligned_crop(verified.keypoints_2d)), config) is not None:
            new.append(verified)
    return new


def _hand_side(hand: HandObservation) -> float:
    """The longer side of the hand's keypoint box, pixels."""
    return float(np.ptp(hand.keypoints_2d, axis=0).max())


def large_enough(hands: Sequence[HandObservation], config: HandSearchConfig) -> list[HandObservation]:
    """``hands`` whose keypoint box's longer side is at least ``min_hand_px`` (step 7)."""
    return [hand for hand in hands if _hand_side(hand) >= config.min_hand_px]
