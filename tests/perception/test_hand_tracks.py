import numpy as np

from handvla.perception.hand_tracks import follow_tracks, link_tracks, stable_sides
from handvla.perception.handedness import palm_centre
from handvla.perception.protocols import HandObservation


def _hand(x: float, y: float, side: str, score: float = 0.9) -> HandObservation:
    """A 60 px hand whose palm centre is near (x, y)."""
    offsets = np.random.default_rng(0).uniform(-30, 30, (21, 2))
    return HandObservation(side, score, offsets + [x, y], np.zeros(21), np.zeros((21, 3)))


def _two_hands_moving(T: int = 12) -> list[list[HandObservation]]:
    """The right hand moves right from x=300, the left one left from x=200; MediaPipe's order varies."""
    frames = []
    for t in range(T):
        hands = [_hand(300 + 4 * t, 200, "right"), _hand(200 - 4 * t, 210, "left")]
        frames.append(hands[::-1] if t % 2 else hands)
    return frames


def test_a_swapped_pair_of_labels_does_not_swap_the_hands():
    frames = _two_hands_moving()
    for t in (5, 6):  # both labels flipped for two frames
        frames[t] = [HandObservation("left" if h.side == "right" else "right", 0.6, h.keypoints_2d,
                                     h.keypoints_z, h.world) for h in frames[t]]  # fmt: skip
    out = stable_sides(frames)
    for t, hands in enumerate(out):
        assert set(hands) == {"left", "right"}
        assert hands["right"].keypoints_2d[:, 0].mean() > hands["left"].keypoints_2d[:, 0].mean(), t
        np.testing.assert_allclose(hands["right"].keypoints_2d.mean(0)[0], 300 + 4 * t, atol=15)


def test_one_mislabelled_frame_of_a_single_hand_keeps_its_side():
    frames = [[_hand(100 + 5 * t, 100, "left" if t == 3 else "right")] for t in range(10)]
    out = stable_sides(frames)
    assert all(set(hands) == {"right"} for hands in out)


def test_tracks_break_on_jumps_and_long_gaps():
    frames = [[_hand(100, 100, "right")], [_hand(104, 100, "right")], [_hand(600, 400, "left")]]
    assert link_tracks(frames) == [[(0, 0), (1, 0)], [(2, 0)]]  # a jump of ~500 px starts a new track
    gap = [[_hand(100, 100, "right")], *([[]] * 3), [_hand(110, 100, "right")]]
    assert len(link_tracks(gap, max_gap=5)) == 1 and len(link_tracks(gap, max_gap=2)) == 2
    out = stable_sides(frames)
    assert set(out[2]) == {"left"}  # a new track keeps its own label


def test_two_tracks_claiming_one_side_keep_the_more_confident():
    frames = [[_hand(100, 100, "right", 0.95), _hand(400, 100, "right", 0.7)] for _ in range(4)]
    out = stable_sides(frames)
    assert all(set(h) == {"right"} and h["right"].score == 0.95 for h in out)


def _crop_finder(truth: dict[int, HandObservation], calls: list[int] | None = None):
    """A crop search that finds the true hand of a frame when its palm centre is inside the window."""

    def detect_crop(t: int, window: np.ndarray) -> list[HandObservation]:
        if calls is not None:
            calls.append(t)
        hand = truth.get(t)
        if hand is None:
            return []
        x, y = palm_centre(hand.keypoints_2d)
        inside = window[0] <= x <= window[2] and window[1] <= y <= window[3]
        return [hand] if inside else []

    return detect_crop


def test_a_track_is_followed_through_the_frames_the_detector_loses():
    T = 14
    truth = {t: _hand(100 + 6 * t, 200, "right") for t in range(T)}
    lost = {0, 1, 5, 6, 7, 11, 12, 13}  # before its first, inside a gap, after its last detection
    frames = [[] if t in lost else [truth[t]] for t in range(T)]
    followed = follow_tracks(frames, _crop_finder(truth))
    assert all(len(hands) == 1 for hands in followed)
    assert len(link_tracks(followed)) == 1
    out = stable_sides(followed)
    assert all(set(hands) == {"right"} for hands in out)


def test_the_search_invents_no_hand():
    """Only tracks the detector started are followed: an empty clip stays empty (no crop is searched),
    and a hand elsewhere than the prediction is not taken."""
    calls: list[int] = []
    truth = {t: _hand(500, 400, "left") for t in range(8)}  # a hand the detector never saw
    assert follow_tracks([[] for _ in range(8)], _crop_finder(truth, calls)) == [[] for _ in range(8)]
    assert calls == []
    frames = [[_hand(100, 100, "right")], [], []]
    followed = follow_tracks(frames, _crop_finder({1: _hand(400, 400, "right"), 2: _hand(100, 100, "right")}))
    assert [len(h) for h in followed] == [1, 0, 0]  # the far hand is refused, and the track dies there


def test_a_track_stops_after_max_follow_frames():
    truth = {t: _hand(100 + 2 * t, 100, "right") for t in range(20)}
    frames = [[truth[0]]] + [[] for _ in range(19)]
    followed = follow_tracks(frames, _crop_finder(truth), max_follow=5)
    assert [len(h) for h in followed] == [1] * 5 + [0] * 15


def test_a_hand_back_after_a_gap_keeps_its_identity():
    """Hidden for 4 frames (neither the detector nor the crop search finds it), then back with two
    frames labelled "left" at low confidence: one track, one side."""
    seen = [_hand(100 + 3 * t, 100, "right", 0.95) for t in range(5)]
    back = [_hand(130 + 3 * t, 100, "left" if t < 2 else "right", 0.6) for t in range(5)]
    frames = [[h] for h in seen] + [[] for _ in range(4)] + [[h] for h in back]
    followed = follow_tracks(frames, lambda t, window: [])
    assert len(link_tracks(followed)) == 1
    out = stable_sides(followed)
    assert [set(h) for h in out] == [{"right"}] * 5 + [set()] * 4 + [{"right"}] * 5
