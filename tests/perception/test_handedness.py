import math

import numpy as np
import pytest

from handvla.perception.handedness import box_iou, mirror_vote, unmirror
from handvla.perception.protocols import HandObservation

WIDTH = 640


def _hand(side, score, x0, seed=0):
    rng = np.random.default_rng(seed)
    keypoints = np.array([x0, 200.0]) + rng.uniform(0, 100, (21, 2))
    return HandObservation(side, score, keypoints, rng.normal(size=21), rng.normal(size=(21, 3)))


def _mirrored(obs, side, score):
    """``obs`` as seen in the mirrored image, labelled ``side`` there, fingers named in reverse."""
    rng = np.random.default_rng(1)
    keypoints = obs.keypoints_2d[::-1].copy()
    keypoints[:, 0] = WIDTH - keypoints[:, 0]
    return HandObservation(side, score, keypoints, rng.normal(size=21), rng.normal(size=(21, 3)))


def test_unmirror_and_box_iou():
    obs = _hand("right", 0.9, 100.0)
    back = unmirror(obs, WIDTH)
    assert back.side == "left" and back.score == 0.9
    np.testing.assert_allclose(back.keypoints_2d[:, 0], WIDTH - obs.keypoints_2d[:, 0])
    np.testing.assert_allclose(back.world, obs.world * [-1, 1, 1])
    assert box_iou(obs.keypoints_2d, obs.keypoints_2d) == pytest.approx(1.0)
    assert box_iou(obs.keypoints_2d, obs.keypoints_2d + 500) == 0.0


def test_the_mirror_outvotes_a_weak_label():
    obs = _hand("right", 0.6, 100.0)
    mirrored = _mirrored(obs, "right", 0.9)  # the mirror's "Right" is a left hand here
    (out,) = mirror_vote([obs], [mirrored], WIDTH)
    logit = 0.5 * (math.log(0.6 / 0.4) + math.log(0.1 / 0.9))
    assert out.side == "left" and out.score == pytest.approx(1 / (1 + math.exp(logit)))
    # the landmarks of the view that named the side, back in this image
    np.testing.assert_allclose(out.keypoints_2d, obs.keypoints_2d[::-1])
    np.testing.assert_allclose(out.world, mirrored.world * [-1, 1, 1])


def test_agreeing_views_and_hands_without_a_twin():
    obs = _hand("right", 0.9, 100.0)
    (out,) = mirror_vote([obs], [_mirrored(obs, "left", 0.8)], WIDTH)
    logit = 0.5 * (math.log(0.9 / 0.1) + math.log(0.8 / 0.2))
    assert out.side == "right" and out.score == pytest.approx(1 / (1 + math.exp(-logit)))
    assert out.keypoints_2d is obs.keypoints_2d
    far = _mirrored(_hand("left", 0.9, 400.0), "right", 0.99)
    assert mirror_vote([obs], [far], WIDTH) == [obs]
    assert mirror_vote([obs], [], WIDTH) == [obs]
