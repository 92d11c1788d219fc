"""Captioning pieces without a server: overlays, reply parsing, merging, settings, episode text."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from handvla.episodes.synthetic import make_synthetic_episode
from handvla.labeling.caption import (
    CaptionMotion,
    SegmentCaption,
    SegmentOutcome,
    VLMSettings,
    VLMSettingsError,
    episode_text,
    fill_episode_captions,
    merge_adjacent,
    parse_instruction,
    parse_rephrasings,
    request_key,
    resolve_vlm_settings,
    sample_frames,
    segment_images,
)
from handvla.labeling.caption.client import image_part, parse_retry_after, reply_content
from handvla.labeling.caption.prompts import instruction_messages
from handvla.labeling.caption.render import gradient_colors, overlay_frame
from handvla.labeling.caption.settings import ENV_VARS

H, W, T = 120, 160, 40


def _motion(kept=None) -> CaptionMotion:
    t = np.linspace(0, 1, T)
    palm = np.stack([-0.15 + 0.3 * t, 0.05 * np.sin(4 * t), np.full(T, 0.6)], axis=1)
    joints = np.repeat(palm[:, None], 21, axis=1)
    K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])
    kept = np.ones(T, bool) if kept is None else kept
    return CaptionMotion(np.broadcast_to(np.eye(4), (T, 4, 4)), K, {"right": joints}, {"right": kept})


def test_sample_frames():
    assert sample_frames(0, 8) == list(range(8))
    assert sample_frames(10, 80) == [10, 20, 30, 40, 49, 59, 69, 79]
    assert len(sample_frames(3, 5)) == 8 and set(sample_frames(3, 5)) == {3, 4}
    with pytest.raises(ValueError):
        sample_frames(5, 5)


def test_overlay_draws_the_future_palm_trajectory_in_time_colours():
    motion = _motion()
    black = np.zeros((H, W, 3), np.uint8)
    image = overlay_frame(black, motion, "right", 0, T)
    assert image.shape == (H, W, 3) and not black.any()  # input untouched
    # palm at u = 80 + 150 * x / 0.6: from 42.5 (blue, now) to 117.5 (red, end)
    left, right = image[:, 40:55].reshape(-1, 3), image[:, 105:120].reshape(-1, 3)
    assert left[:, 2].max() > 150 and left[:, 2].max() > left[:, 0].max()  # blue near the start
    assert right[:, 0].max() > 100 and right[:, 0].max() > right[:, 2].max()  # red near the end
    # from a later frame only the remaining trajectory is drawn
    later = overlay_frame(black, motion, "right", 30, T)
    assert not later[:, :94].any() and later[:, 94:].any()


def test_overlay_breaks_at_unkept_frames_and_skips_points_behind_the_camera():
    kept = np.ones(T, bool)
    kept[15:25] = False
    black = np.zeros((H, W, 3), np.uint8)
    broken = overlay_frame(black, _motion(kept), "right", 0, T)
    full = overlay_frame(black, _motion(), "right", 0, T)
    u_gap = int(80 + 150 * (-0.15 + 0.3 * 20 / 39) / 0.6)
    assert full[:, u_gap].any() and not broken[:, u_gap - 2 : u_gap + 3].any()
    motion = _motion()
    motion.joints["right"][:, :, 2] = -0.5  # behind the camera
    assert not overlay_frame(black, motion, "right", 0, T).any()


def test_segment_images_resize_and_encode():
    frames = np.full((T, 480, 640, 3), 90, np.uint8)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    motion = _motion()
    motion = CaptionMotion(motion.extrinsics, K, motion.joints, motion.kept)
    jpegs = segment_images(frames, motion, "right", 4, 36, max_side=320)
    assert len(jpegs) == 8 and all(j[:3] == b"\xff\xd8\xff" for j in jpegs)
    decoded = cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (240, 320, 3) and decoded.std() > 1
    pngs = segment_images(lambda i: frames[i], motion, "right", 4, 36, count=3, max_side=None, fmt="png")
    assert len(pngs) == 3 and all(p.startswith(b"\x89PNG") for p in pngs)
    with pytest.raises(ValueError, match="outside"):
        segment_images(frames, motion, "right", 30, 50)
    with pytest.raises(ValueError, match="no motion for the left hand"):
        segment_images(frames, motion, "left", 0, 10)


def test_intrinsics_rescaled_to_decoded_frames():
    episode = make_synthetic_episode(10, image_size=(1080, 1440))
    motion = CaptionMotion.from_episode(episode)
    assert motion.intrinsics_size == (1080, 1440)
    K = motion.intrinsics_for((540, 720))
    np.testing.assert_allclose(K[:2], episode.intrinsics[:2] / 2)
    assert motion.intrinsics_for((1080, 1440)) is motion.intrinsics


def test_gradient_colours_run_blue_to_red():
    colors = gradient_colors(10)
    assert colors.shape == (10, 3) and colors[0, 2] > colors[0, 0] and colors[-1, 0] > colors[-1, 2]


@pytest.mark.parametrize(
    ("reply", "expected"),
    [
        ("Pick up the cup.", "Pick up the cup."),
        ('  "Pick up the cup."\n', "Pick up the cup."),
        ("Instruction: Open   the drawer.", "Open the drawer."),
        ("**Wipe the table.**", "Wipe the table."),
        ("```\nStir the soup.\n```", "Stir the soup."),
        ("N/A", None),
        ("n/a.", None),
        ('"N/A"', None),
        ("N/A - the hand is idle.", None),
    ],
)
def test_parse_instruction(reply, expected):
    assert parse_instruction(reply) == expected


def test_parse_instruction_empty():
    with pytest.raises(ValueError, match="empty"):
        parse_instruction("  \n ")


VARIANTS = ["Grab the cup", "Take the cup", "Lift the cup", "Pick the cup up", "Get the cup"]


@pytest.mark.parametrize(
    "reply",
    [
        json.dumps(VARIANTS),
        "```json\n" + json.dumps(VARIANTS) + "\n```",
        "Sure! Here they are: " + json.dumps(VARIANTS) + " Hope this helps.",
        json.dumps({"rephrasings": VARIANTS}),
        "Here are five:\n" + "\n".join(f"{i}. {v}" for i, v in enumerate(VARIANTS, 1)),
        "\n".join(f'{i}) "{v}"' for i, v in enumerate(VARIANTS, 1)),
        "\n".join(f"- {v}" for v in VARIANTS),
        "\n".join(f"* {v}" for v in [*VARIANTS, "Grab the cup"]),  # duplicates dropped
        "\n".join(VARIANTS),
    ],
)
def test_parse_rephrasings(reply):
    assert parse_rephrasings(reply) == VARIANTS


def test_parse_rephrasings_truncates_and_fails_when_empty():
    assert parse_rephrasings(json.dumps([*VARIANTS, "Seize the cup"])) == VARIANTS
    with pytest.raises(ValueError, match="no rephrasings"):
        parse_rephrasings("```\n\n```")


def test_merge_adjacent():
    caps = [
        SegmentCaption("right", 20, 30, "Put the cup down."),
        SegmentCaption("right", 0, 10, "Pick up the cup.", ("a",)),
        SegmentCaption("right", 10, 20, "pick up the  CUP"),
        SegmentCaption("left", 0, 10, "Pick up the cup."),  # other hand: never merged across sides
        SegmentCaption("left", 12, 20, "Pick up the cup."),  # a gap: not adjacent
        SegmentCaption("right", 30, 40, "Put the cup down"),
    ]
    assert merge_adjacent(caps) == [
        SegmentCaption("left", 0, 10, "Pick up the cup."),
        SegmentCaption("left", 12, 20, "Pick up the cup."),
        SegmentCaption("right", 0, 20, "Pick up the cup.", ("a",)),
        SegmentCaption("right", 20, 40, "Put the cup down."),
    ]
    assert merge_adjacent(caps, max_gap=2)[0] == SegmentCaption("left", 0, 20, "Pick up the cup.")


def test_request_key_covers_model_messages_images_and_params():
    a = instruction_messages([b"\xff\xd8\xff1"], "left")
    b = instruction_messages([b"\xff\xd8\xff2"], "left")
    assert request_key("m", a, {}) == request_key("m", json.loads(json.dumps(a)), {})
    assert len({request_key("m", a, {}), request_key("m", b, {}), request_key("n", a, {}),
                request_key("m", a, {"temperature": 1})}) == 4  # fmt: skip
    assert image_part(b"\x89PNG\r\n\x1a\nxx")["image_url"]["url"].startswith("data:image/png;base64,")


def test_reply_content_and_retry_after():
    assert reply_content({"choices": [{"message": {"content": [{"type": "text", "text": "hi"}]}}]}) == "hi"
    with pytest.raises(Exception, match="malformed"):
        reply_content({"error": "x"})
    assert parse_retry_after("3") == 3.0 and parse_retry_after(None) is None
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0 and parse_retry_after("soon") is None


def test_settings_precedence(tmp_path):
    env = {
        ENV_VARS["base_url"]: "http://env/v1",
        ENV_VARS["model"]: "env-model",
        ENV_VARS["api_key"]: "env-key",
    }
    assert resolve_vlm_settings(env={}) is None
    assert resolve_vlm_settings(env=env) == VLMSettings("http://env/v1", "env-model", "env-key")
    config = tmp_path / "vlm.yaml"
    config.write_text("base_url: http://cfg/v1\nmodel: cfg-model\n")
    got = resolve_vlm_settings({"model": "flag-model", "api_key": None}, config, env)
    assert got == VLMSettings("http://cfg/v1", "flag-model", "env-key")
    json_config = tmp_path / "vlm.json"
    json_config.write_text(json.dumps({"base_url": "http://json/v1", "model": "m", "api_key": "sk-secret"}))
    assert resolve_vlm_settings({"base_url": "http://flag/v1"}, json_config, env) == VLMSettings(
        "http://flag/v1", "m", "sk-secret"
    )
    assert "sk-secret" not in repr(resolve_vlm_settings(config_path=json_config, env={}))


def test_settings_errors(tmp_path):
    with pytest.raises(VLMSettingsError, match="no model"):
        resolve_vlm_settings({"base_url": "http://x/v1"}, env={})
    bad = tmp_path / "bad.yaml"
    bad.write_text("base_url: http://x\nendpoint: y\n")
    with pytest.raises(VLMSettingsError, match="unknown keys"):
        resolve_vlm_settings(config_path=bad, env={})
    with pytest.raises(VLMSettingsError, match="cannot read"):
        resolve_vlm_settings(config_path=tmp_path / "missing.yaml", env={})
    for name, content, message in (
        ("deep.json", b'{"model": ' + b"[" * 100_000, "nested too deeply"),
        ("latin1.json", b'{"model": "caf\xe9"}', "not UTF-8 text"),
        ("long.json", b'{"model": ' + b"1" * 5000 + b"}", "a number too long to read"),
        ("deep.yaml", b"model: " + b"[" * 100_000, "not valid YAML"),
    ):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(VLMSettingsError) as err:
            resolve_vlm_settings(config_path=path, env={})
        assert (
            str(err.value).startswith(f"{path}: ")
            and message in str(err.value)
            and "\n" not in str(err.value)
        )


def test_episode_text_and_fill():
    episode = make_synthetic_episode(30, first_frame=100, both_hands=True, caption_status="pending")
    captions = [
        SegmentCaption("right", 80, 110, "Pick up the cup.", tuple("abcde")),
        SegmentCaption("right", 110, 125, "Pour the water.", tuple("fghij")),
        SegmentCaption("right", 130, 160, "Put it down."),  # after the episode
        SegmentCaption("left", 120, 200, "Hold the bowl.", tuple("klmno")),
    ]
    text, rephrase = episode_text(episode.video_decode_frame, captions, "right")
    assert text == {
        "left": [("Hold the bowl.", (20, 30))],
        "right": [("Pour the water.", (10, 25)), ("Pick up the cup.", (0, 10))],
    }
    assert rephrase["right"][0] == (list("fghij"), (10, 25))  # the main caption covering most comes first
    filled = fill_episode_captions(episode, captions)
    assert filled.caption_status is None and filled.main_caption == "Pour the water."
    assert [c.rephrasings for c in filled.captions("left")] == [tuple("klmno")]
    na = fill_episode_captions(episode, captions[3:])  # the main hand has no caption: N/A, dropped
    assert na.caption_status == "na" and na.text["right"] == [] and not na.is_trainable
    assert na.text["left"] == [("Hold the bowl.", (20, 30))]
    local = fill_episode_captions(episode, [SegmentCaption("right", 0, 30, "Wave.")], local=True)
    assert local.text["right"] == [("Wave.", (0, 30))]


def test_a_failed_segment_leaves_the_episodes_it_overlaps_pending():
    episode = make_synthetic_episode(30, first_frame=100, both_hands=True, caption_status="pending")
    captions = [SegmentCaption("right", 100, 130, "Pick up the cup.")]
    elsewhere = SegmentOutcome("left", 130, 160, "error", error="left [130, 160): timed out")
    assert fill_episode_captions(episode, captions, [elsewhere]).caption_status is None
    for side in ("right", "left"):  # a failure of either hand inside the episode
        failed = SegmentOutcome(side, 125, 140, "error", error=f"{side} [125, 140): timed out")
        kept = fill_episode_captions(episode, captions, [failed])
        assert kept.caption_status == "pending" and kept.text == episode.text
    local = SegmentOutcome("right", 0, 5, "error", error="right [0, 5): timed out")
    assert fill_episode_captions(episode, captions, [local], local=True).caption_status == "pending"
