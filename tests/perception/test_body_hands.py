"""The body decides the side: the pose bundle assembled from the mediapipe wheel and run, a hand at a
pose wrist taking the body's side over its own label (mirrored images mirrored), and the forearm crops."""

from __future__ import annotations

import contextlib
import dataclasses
import zipfile

import numpy as np
import pytest
from test_image_hands import shared_file  # noqa: F401 - the fixture

import handvla.perception.hand_search as hand_search
from handvla.perception.body_hands import body_sides, forearm_crops
from handvla.perception.body_pose import (
    POSE_MEMBERS,
    Arm,
    Body,
    BodyNet,
    anchor_centres,
    pose_landmarker_model,
)
from handvla.perception.landmark_net import NetHand
from handvla.perception.mediapipe_hands import HandModelError, assemble_task_file, cache_dir
from handvla.perception.protocols import HandObservation
from handvla.perception.search_config import DEFAULT_SEARCH

WIDTH = 640


def _hand(wrist: tuple[float, float], side: str, score: float = 0.9) -> HandObservation:
    """A hand 60 px long pointing up from ``wrist``."""
    points = np.array(wrist) + np.stack([np.linspace(-20, 20, 21), -np.linspace(0, 60, 21)], axis=1)
    points[0] = wrist
    return HandObservation(side, score, points, np.zeros(21), np.zeros((21, 3)))


def _arm(wrist: tuple[float, float], elbow: tuple[float, float], visibility: float = 0.9) -> Arm:
    w, e = np.array(wrist, dtype=float), np.array(elbow, dtype=float)
    ahead = w + 0.3 * (w - e)
    return Arm(w, e, ahead + [5.0, 0.0], ahead - [5.0, 0.0], visibility)


def _person() -> Body:
    """A person facing the camera: the body's right arm on the image's left."""
    return Body(
        {"right": _arm((200.0, 300.0), (180.0, 400.0)), "left": _arm((440.0, 300.0), (460.0, 400.0))}, 0.9
    )


def _mirrored_hand(hand: HandObservation) -> HandObservation:
    points = hand.keypoints_2d.copy()
    points[:, 0] = WIDTH - points[:, 0]
    return dataclasses.replace(hand, keypoints_2d=points, side="left" if hand.side == "right" else "right")


def _mirrored_body(body: Body) -> Body:
    """The same person in the mirror image: every point mirrored, the body's sides swapped (the mirror image
    of a right arm is a left arm)."""

    def flip(arm: Arm) -> Arm:
        return Arm(*(np.array([WIDTH - p[0], p[1]]) for p in (arm.wrist, arm.elbow, arm.index, arm.pinky)),
                   arm.visibility)  # fmt: skip

    return Body({"left": flip(body.arms["right"]), "right": flip(body.arms["left"])}, body.score)


def test_the_body_overrides_a_wrong_hand_label():
    wrong = _hand((205.0, 290.0), "left", 0.95)  # at the body's right wrist, labelled left by the hand net
    right = _hand((440.0, 305.0), "left")  # at the left wrist, already left
    far = _hand((320.0, 100.0), "left")  # at no wrist: its own label stays
    out = body_sides([wrong, right, far], [_person()])
    assert [hand.side for hand in out] == ["right", "left", "left"]
    assert out[0].score == pytest.approx(0.9)  # the arm's visibility: the confidence in the new side
    assert out[1] is right and out[2] is far
    # mirrored: the hand and the body mirrored together give the mirrored sides
    mirrored = body_sides([_mirrored_hand(h) for h in (wrong, right, far)], [_mirrored_body(_person())])
    assert [hand.side for hand in mirrored] == ["left", "right", "right"]
    # without a body, or with the arm not visible, the hand's own side decides
    assert body_sides([wrong], []) == [wrong]
    hidden = Body(
        {side: dataclasses.replace(arm, visibility=0.2) for side, arm in _person().arms.items()}, 0.9
    )
    assert body_sides([wrong], [hidden]) == [wrong]


def test_two_hands_at_two_wrists_take_one_side_each():
    """Hands held together: both near both wrists, both labelled right; the nearest pairs win, one to one."""
    body = Body(
        {"right": _arm((300.0, 300.0), (280.0, 400.0)), "left": _arm((340.0, 300.0), (360.0, 400.0))}, 0.9
    )
    out = body_sides([_hand((302.0, 298.0), "right"), _hand((336.0, 301.0), "right")], [body])
    assert [hand.side for hand in out] == ["right", "left"]


def test_forearm_crops_lie_beyond_the_free_wrists():
    person = _person()
    held = [_hand((200.0, 300.0), "right")]
    crops = forearm_crops([person], held)  # only the left arm's: the right wrist holds a hand
    config = DEFAULT_SEARCH
    per_arm = len(config.forearm_turns) * len(config.forearm_reach) * len(config.forearm_crop)
    assert len(crops) == per_arm
    arm = person.arms["left"]
    forearm = arm.forearm
    towards = (arm.wrist - arm.elbow) / forearm  # the hand's direction here: the pose's knuckles ahead
    expected = {
        (round(turn), round(reach * forearm, 6), round(side * forearm, 6))
        for turn in config.forearm_turns
        for reach in config.forearm_reach
        for side in config.forearm_crop
    }
    got = set()
    for crop in crops:
        up = np.array([np.sin(crop.angle), -np.cos(crop.angle)])  # the crop's up, in the image
        turn = np.degrees(np.arctan2(towards[0] * up[1] - towards[1] * up[0], towards @ up))
        offset = np.array(crop.center) - arm.wrist
        assert offset @ up == pytest.approx(np.linalg.norm(offset))  # the centre lies along the crop's up
        got.add((round(turn), round(float(np.linalg.norm(offset)), 6), round(crop.side, 6)))
    assert got == expected
    assert len(forearm_crops([person], [])) == 2 * per_arm


def test_hidden_wrists_propose_crops_but_do_not_decide_sides():
    """An arm the pose marks hidden still proposes its crops (the landmark network must confirm them);
    only a visible arm decides a hand's side."""
    hidden = Body(
        {side: dataclasses.replace(arm, visibility=0.1) for side, arm in _person().arms.items()}, 0.9
    )
    assert len(forearm_crops([hidden], [])) == len(forearm_crops([_person()], []))
    held = forearm_crops([hidden], [_hand((200.0, 300.0), "left")])
    assert len(held) == len(forearm_crops([hidden], [])) // 2  # a hand at a hidden wrist holds it
    wrong = _hand((205.0, 290.0), "left")
    assert body_sides([wrong], [hidden]) == [wrong]


def test_the_search_gives_the_hand_at_a_pose_wrist_the_bodys_side(monkeypatch):
    """search_hands with a fake landmarker (one hand, labelled left, on the whole image), no hand in any
    crop and a fake pose (the body's right wrist at that hand's wrist): the hand comes back right; with the
    body off, left."""
    size = (480, WIDTH)
    hand = _hand((205.0, 290.0), "left", 0.95)

    @contextlib.contextmanager
    def fake_open(*args, **kwargs):
        yield object()

    def fake_run(landmarker, image, timestamp_ms=None):
        if image.shape[:2] != size:
            return []
        return [hand if image[0, 0, 0] == 0 else _mirrored_hand(hand)]  # the mirror image's pixel is marked

    class FakeNet:
        def __init__(self, model_path=None):
            pass

        def __call__(self, image, crop, mirror=False):
            return NetHand(np.zeros((21, 2)), np.zeros(21), np.zeros((21, 3)), 0.0, 0.5, crop)

    class FakeBodies:
        def __init__(self, model_path=None):
            pass

        def __call__(self, image, max_bodies=4, min_score=0.5):
            return [_person()]

    monkeypatch.setattr(hand_search, "open_landmarker", fake_open)
    monkeypatch.setattr(hand_search, "run_landmarker", fake_run)
    monkeypatch.setattr(hand_search, "LandmarkNet", FakeNet)
    monkeypatch.setattr(hand_search, "BodyNet", FakeBodies)
    image = np.zeros((*size, 3), dtype=np.uint8)
    image[0, -1] = 1
    on = dataclasses.replace(DEFAULT_SEARCH, body=True)
    for config in (on, dataclasses.replace(on, fast=True)):
        assert [h.side for h in hand_search.search_hands(image, config=config)] == ["right"]
        off = dataclasses.replace(config, body=False)
        assert [h.side for h in hand_search.search_hands(image, config=off)] == ["left"]


def test_pose_bundle_assembly(tmp_path):
    wheel = tmp_path / "mediapipe-0.10.21-cp311-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        for member in POSE_MEMBERS.values():
            z.writestr(member, member.encode())
    task = assemble_task_file(wheel, tmp_path / "pose_landmarker.task", POSE_MEMBERS)
    with zipfile.ZipFile(task) as z:
        assert sorted(z.namelist()) == ["pose_detector.tflite", "pose_landmarks_detector.tflite"]
        assert z.read("pose_detector.tflite") == POSE_MEMBERS["pose_detector.tflite"].encode()
    assert len(anchor_centres()) == 2254  # the detector's output rows


def _pose_model():
    if (
        not sorted(cache_dir().glob("mediapipe-0.10.*.whl"))
        and not (cache_dir() / "pose_landmarker.task").is_file()
    ):
        pytest.skip(f"no mediapipe 0.10.x wheel nor pose_landmarker.task in {cache_dir()}")
    try:
        return pose_landmarker_model(download=False)
    except HandModelError as err:
        pytest.skip(f"no pose landmarker model: {err}")


def test_the_pose_bundle_runs_and_finds_a_person():
    """The bundle assembled from the real wheel loads in the LiteRT interpreter: a blank image holds no
    body, and the landmark network reads any crop into 39 points with their visibilities."""
    _pose_model()
    net = BodyNet()
    assert net(np.zeros((240, 320, 3), dtype=np.uint8)) == []
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (300, 200, 3), dtype=np.uint8)
    points, visibility, presence = net.landmarks(
        noise, np.array([[100.0, 200.0], [100.0, 50.0], [100.0, 120.0], [100.0, 60.0]])
    )
    assert points.shape == (39, 2) and visibility.shape == (39,) and 0.0 <= presence <= 1.0


def test_the_pose_finds_the_person_of_a_photo(shared_file):  # noqa: F811
    """OneHand10K's 33.jpg: a woman facing the camera, her left hand at her chin; the pose finds her, with
    a visible left wrist on the annotated hand's box."""
    import json

    from handvla.inference.state_file import load_image

    _pose_model()
    path = shared_file("hand_images/onehand10k/33.jpg")
    data = json.loads((path.parent / "test_onehand10k.json").read_text())
    image_id = next(i["id"] for i in data["images"] if i["file_name"] == "33.jpg")
    x, y, w, h = next(a["bbox"] for a in data["annotations"] if a["image_id"] == image_id)
    (body,) = BodyNet()(np.asarray(load_image(path)[0]))
    arm = body.arms["left"]
    assert arm.visibility >= DEFAULT_SEARCH.body_visibility
    assert x - 0.25 * w <= arm.wrist[0] <= x + 1.25 * w and y - 0.25 * h <= arm.wrist[1] <= y + 1.25 * h
