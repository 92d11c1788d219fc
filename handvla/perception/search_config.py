"""The thresholds of the single-image hand search (`handvla.perception.hand_search`) as one frozen value.

`HandSearchConfig` holds every constant of the search, with the values the search has always used as its
defaults (`DEFAULT_SEARCH`); `FAST_SEARCH` is the bulk-image preset (``fast``: one pass per detector).
`search_config` builds one from the flags of a hands estimator spec (``mediapipe?fast&same_hand=0.4``,
the ``NAME[:ARGUMENT][?FLAG&...]`` syntax of `handvla.perception.estimators`; `search_config_from_spec`
parses the whole spec), so a threshold can be tried from the command line
(``handvla hands --hands 'mediapipe?partner_apart=0.9'``) without editing the code. The video path's
``--hands mediapipe`` (``motion``, ``process``) does not run this search and takes none of these flags;
its ``--hands mediapipe+handtrack`` (the proposal step, `handvla.perception.hand_tracks.add_births`)
reads the second detector's crops with these thresholds and takes these flags (and ``every=N``).
Sizes are relative to a hand's keypoint box (its longer side) unless a field says pixels.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class HandSearchConfig:
    """Every threshold of `handvla.perception.hand_search.search_hands` (its module docstring says where
    each one acts).

    Attributes:
        max_hands: hands per landmarker call, every pass.
        same_hand: two readings are one hand when the wrist or palm centre of one lies within this many
            hand sizes of the other's (step 3).
        tile_scales: tile sides as fractions of the image's short side (steps 2 and 5).
        tile_overlap: fraction of a tile shared with the next one.
        merge_iou: keypoint-box IoU from which two readings are one hand (steps 3-4).
        verify_crop: side of the verification crop over the candidate's box (step 4).
        candidate_confidence: detection confidence of the extra passes, at most the user's (step 2).
        part_size: a reading smaller than this fraction of a hand it lies in is a piece of it (step 4).
        verify_side_score: voted side probability a re-detection or a scan reading needs (steps 4-5).
        scan_presence: landmark-network presence from which a window is followed (step 5).
        accept_presence: presence a settled re-read needs (steps 4-5).
        refine_steps: re-reads in aligned crops when following a reading (step 5).
        min_hand_px: hands whose box's longer side is under this many pixels are dropped (step 7).
        partner: run the partner search (step 6) when one hand is kept. Off by default (``?partner=on``):
            it recovers one hand of the tuning split and none of the test split's.
        partner_turns: turns in degrees of the partner crops (step 6).
        partner_crop: partner crop side over the kept hand's aligned crop (step 6).
        partner_apart: wrist and palm distance, in hand sizes, a partner keeps from the kept hand (step 6).
        fast: only the full frame and its mirror image (the side vote): no turns, tiles, verification,
            scan, partner or forearm search, the bulk-image preset (the body still decides the sides).
        body: run the body pose (`handvla.perception.body_hands`): a visible body decides the side of
            the hand at its wrist, and its forearms propose crops for hands the detector missed. On by
            default (``?body=off`` turns it off): it finds hands on three sources of the benchmark's
            test split that the hand detector alone misses (the figures are in the project's results).
        max_bodies: people read per image.
        body_score: pose detection and presence probability a person needs (MediaPipe's default).
        body_visibility: visibility a pose wrist and elbow need to count (MediaPipe's drawing default).
        body_wrist: a hand's wrist within this many forearm lengths of a pose wrist is that arm's hand.
        forearm_reach: centres of the forearm crops beyond the wrist, in forearm lengths (about half a
            hand).
        forearm_crop: sides of the forearm crops, in forearm lengths (about twice a hand's length).
        forearm_turns: turns in degrees of the forearm crops from the hand's direction.
        movenet: also read the people with MoveNet MultiPose (`handvla.perception.movenet`: up to six
            people, where the BlazePose detector finds one or two); a person both networks find counts
            once (BlazePose's). Off by default (``?movenet=on``; ``?body=off&movenet=on`` for MoveNet
            alone).
        movenet_score: person score a MoveNet person needs (TensorFlow.js pose-detection's default).
        movenet_keypoint: keypoint score a MoveNet wrist and elbow need to count (the score from which
            that package trusts a keypoint).
        handtrack: run the second hand detector (`handvla.perception.handtrack`, trained apart from
            MediaPipe): its boxes that hold no hand found so far become crops (one per turn of
            ``handtrack_turns``) read as the scan's windows are (step 5's rules). Off by default; the
            ``mediapipe+handtrack`` spec (or ``?handtrack=on``) turns it on.
        handtrack_score: score (its best hand class) a detector box needs.
        handtrack_crop: side of a detector box's crop over the box's longer side.
        handtrack_turns: turns in degrees of each box's crop (the box says nothing of the hand's
            direction; the landmark network reads a hand best upright).
    """

    max_hands: int = 4
    same_hand: float = 0.3
    tile_scales: tuple[float, ...] = (0.75, 0.5)
    tile_overlap: float = 0.5
    merge_iou: float = 0.3
    verify_crop: float = 2.0
    candidate_confidence: float = 0.1
    part_size: float = 0.5
    verify_side_score: float = 0.8
    scan_presence: float = 0.5
    accept_presence: float = 0.9
    refine_steps: int = 4
    min_hand_px: float = 24.0
    partner: bool = False
    partner_turns: tuple[float, ...] = (90.0, 180.0, 270.0)
    partner_crop: float = 1.5
    partner_apart: float = 0.75
    fast: bool = False
    body: bool = True
    max_bodies: int = 4
    body_score: float = 0.5
    body_visibility: float = 0.5
    body_wrist: float = 0.5
    forearm_reach: tuple[float, ...] = (0.2, 0.5)
    forearm_crop: tuple[float, ...] = (0.9, 1.4)
    forearm_turns: tuple[float, ...] = (-45.0, 0.0, 45.0)
    movenet: bool = False
    movenet_score: float = 0.25
    movenet_keypoint: float = 0.2
    handtrack: bool = False
    handtrack_score: float = 0.3
    handtrack_crop: float = 1.6
    handtrack_turns: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)


DEFAULT_SEARCH = HandSearchConfig()
FAST_SEARCH = HandSearchConfig(fast=True)
#: The estimator names of a single-image search spec and the config each one starts from.
SEARCH_ESTIMATORS = {"mediapipe": DEFAULT_SEARCH, "mediapipe+handtrack": HandSearchConfig(handtrack=True)}
#: The config the video path's proposals (``motion --hands mediapipe+handtrack``) start from: the body
#: pose is off there unless ``?body=on`` (in video the tracks carry a found hand from frame to frame).
PROPOSAL_SEARCH = HandSearchConfig(handtrack=True, body=False)


def _value(name: str, field_type: object, text: str) -> object:
    """``text`` as the value of the field ``name`` of type ``field_type`` (its annotation, a string)."""
    try:
        if field_type == "int":
            return int(text)
        if field_type == "float":
            return float(text)
        if field_type == "bool":
            if text.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError(text)
            return text.lower() in ("true", "1", "yes", "on")
        return tuple(float(part) for part in text.split(",") if part)
    except ValueError:
        raise ValueError(f"{name}={text!r}: expected {field_type}") from None


def search_config(flags: Iterable[str], base: HandSearchConfig = DEFAULT_SEARCH) -> HandSearchConfig:
    """``base`` changed by the flags of a hands spec: ``fast`` (sets `HandSearchConfig.fast`) and
    ``FIELD=VALUE`` for any field (tuples comma-separated: ``tile_scales=0.75,0.5``); `ValueError` naming
    the known fields for anything else."""
    fields = {f.name: f.type for f in dataclasses.fields(HandSearchConfig)}
    changes: dict[str, object] = {}
    for flag in flags:
        name, sep, text = flag.partition("=")
        if not sep and name == "fast":
            changes["fast"] = True
        elif sep and name in fields:
            changes[name] = _value(name, fields[name], text)
        else:
            raise ValueError(f"unknown hand search flag {flag!r} (known: fast, {'=, '.join(fields)}=)")
    return dataclasses.replace(base, **changes)


def search_config_from_spec(text: str) -> HandSearchConfig:
    """The search config of a ``handvla hands --hands`` spec: ``mediapipe`` or ``mediapipe+handtrack``
    (`HandSearchConfig.handtrack` on) with the flags of `search_config` (``mediapipe?fast``,
    ``mediapipe+handtrack?body=on&same_hand=0.4``); the spec syntax is
    `handvla.perception.estimators.EstimatorSpec`'s. `handvla.perception.estimators.EstimatorError` for
    another estimator, an argument or a flag `search_config` does not know."""
    from handvla.perception.protocols import EstimatorError, EstimatorSpec

    spec = EstimatorSpec.parse("hands", text)
    if spec.name not in SEARCH_ESTIMATORS or spec.argument is not None:
        raise EstimatorError(
            f"--hands {text!r}: single images are searched with mediapipe[?FLAG&...] or "
            "mediapipe+handtrack[?FLAG&...] only"
        )
    try:
        return search_config(sorted(spec.flags), SEARCH_ESTIMATORS[spec.name])
    except ValueError as err:
        raise EstimatorError(f"--hands {text!r}: {err}") from None
