"""What a visible body says about the hands of one image: which side each hand is, and where to look for
hands the palm detector missed.

The people of the image (`handvla.perception.body_pose.BodyNet`) give each forearm, elbow to wrist,
labelled left/right by the body, which does not depend on the hand network's handedness head:

* **side** (`body_sides`): a hand whose wrist lies within ``body_wrist`` forearm lengths of a visible
  pose wrist (visibility at least ``body_visibility``) takes that arm's side. Hands and pose wrists are
  paired one to one, nearest first, so two hands near one person's two wrists take one side each. The
  distance is relative to that forearm so that it holds at any image scale.
* **proposals** (`forearm_crops`): each arm of a person, whatever its visibility, whose wrist no hand
  holds gives crops for the hand landmark network beyond the wrist. The pose places a wrist it marks as
  hidden (holding something, turned away, behind the other arm) about where it is, and a crop is only a
  proposal that the landmark network must confirm, so visibility gates the side rule only. The crops are
  a small grid about the hand's expected place: centred ``forearm_reach`` forearm lengths from the wrist,
  ``forearm_crop`` forearm lengths square, turned by ``forearm_turns`` from the hand's direction (wrist to
  the pose's index and pinky knuckles, else the forearm's) so that the hand is about upright, as the
  network's aligned crops are. An adult hand is about 0.7 times as long as the forearm (wrist to middle
  fingertip against elbow to wrist), less where the hand is foreshortened, and the network reads a hand
  best in a crop about twice its length: the sides span hands of 0.45 to 0.7 forearm lengths, the reaches
  the hand's centre a little nearer and farther than half its length, and the turns a wrist bent either
  way or knuckles the pose misplaces.

Where no body is seen (egocentric views, mostly: the pose detector looks for a face and an upper body,
which the camera wearer's own hands lack) nothing changes: the hand network's side, voted with the
mirror image, decides (`handvla.perception.handedness`). The rules are off unless
`handvla.perception.search_config.HandSearchConfig.body` is set. Both rules work in the pixels of the
image as given; hands found in a mirrored pass are mapped back (their sides swapped) before they meet
the body, so a mirrored (selfie) image has every cue mirrored at once and sides stay anatomical.
"""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np

from handvla.hands.sides import Side
from handvla.perception.body_pose import Arm, Body
from handvla.perception.landmark_net import Crop
from handvla.perception.protocols import HandObservation
from handvla.perception.search_config import DEFAULT_SEARCH, HandSearchConfig


def _visible(body: Body, arm: Arm, config: HandSearchConfig) -> bool:
    """Whether ``arm`` of ``body`` is visible enough to decide: its network's threshold
    (``body.min_visibility``, else ``body_visibility``) and a forearm of some length."""
    threshold = config.body_visibility if body.min_visibility is None else body.min_visibility
    return arm.visibility >= threshold and arm.forearm > 0.0


def visible_arms(bodies: list[Body], config: HandSearchConfig = DEFAULT_SEARCH) -> list[tuple[Side, Arm]]:
    """The arms of ``bodies`` visible enough to decide (`_visible`), each with its body side."""
    return [(side, arm) for body in bodies for side, arm in body.arms.items() if _visible(body, arm, config)]


def same_person(one: Body, other: Body, config: HandSearchConfig = DEFAULT_SEARCH) -> bool:
    """Whether two bodies (of two pose networks) are one person: an arm of one side visible in both with
    the wrists within ``body_wrist`` forearm lengths (the longer forearm) of each other."""
    return any(
        twin is not None
        and _visible(one, arm, config)
        and _visible(other, twin, config)
        and np.linalg.norm(arm.wrist - twin.wrist) <= config.body_wrist * max(arm.forearm, twin.forearm)
        for side, arm in one.arms.items()
        for twin in [other.arms.get(side)]
    )


def _pairs(
    hands: list[HandObservation], arms: list[tuple[Side, Arm]], config: HandSearchConfig
) -> dict[int, int]:
    """Hand index -> arm index, one to one, nearest wrists first, within ``body_wrist`` forearm lengths."""
    distances = sorted(
        (float(np.linalg.norm(hand.keypoints_2d[0] - arm.wrist)) / arm.forearm, i, j)
        for i, hand in enumerate(hands)
        for j, (_, arm) in enumerate(arms)
    )
    paired: dict[int, int] = {}
    for distance, i, j in distances:
        if distance > config.body_wrist:
            break
        if i not in paired and j not in paired.values():
            paired[i] = j
    return paired


def body_sides(
    hands: list[HandObservation], bodies: list[Body], config: HandSearchConfig = DEFAULT_SEARCH
) -> list[HandObservation]:
    """``hands`` with the side of the body arm each one is paired with (module docstring); a hand whose
    side changes takes the arm's visibility as its score (the confidence in the new side), the others are
    kept as they are."""
    arms = visible_arms(bodies, config)
    out = list(hands)
    for i, j in _pairs(hands, arms, config).items():
        side, arm = arms[j]
        if hands[i].side != side:
            out[i] = replace(hands[i], side=side, score=arm.visibility)
    return out


def forearm_crops(
    bodies: list[Body], hands: list[HandObservation], config: HandSearchConfig = DEFAULT_SEARCH
) -> list[Crop]:
    """The crops beyond each wrist of ``bodies`` (any visibility) that no hand of ``hands`` is paired
    with (module docstring): ``len(forearm_turns) * len(forearm_reach) * len(forearm_crop)`` per arm."""
    arms = [(side, arm) for body in bodies for side, arm in body.arms.items() if arm.forearm > 0.0]
    held = set(_pairs(hands, arms, config).values())
    crops = []
    for j, (_, arm) in enumerate(arms):
        if j in held:
            continue
        direction = (arm.index + arm.pinky) / 2.0 - arm.wrist
        if np.linalg.norm(direction) < 1e-6:
            direction = arm.wrist - arm.elbow
        hand_angle = float(np.arctan2(direction[0], -direction[1]))
        for turn, reach, side in itertools.product(
            config.forearm_turns, config.forearm_reach, config.forearm_crop
        ):
            angle = hand_angle + float(np.radians(turn))
            centre = arm.wrist + reach * arm.forearm * np.array([np.sin(angle), -np.cos(angle)])
            crops.append(Crop((float(centre[0]), float(centre[1])), side * arm.forearm, angle))
    return crops
