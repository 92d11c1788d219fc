import json

import numpy as np
import pytest

from handvla.eval.grasp_bench import (
    BenchmarkError,
    HandState,
    chunk_distance,
    item_score,
    list_items,
    load_item,
    points_from_rgbd,
    summarize_scores,
    validate_benchmark,
    write_item,
)
from handvla.geometry import intrinsics_matrix, project

INSTRUCTION = "Left hand: None. Right hand: Grasp the ball."


def _state() -> dict[str, HandState]:
    return {
        "right": HandState(
            np.array([0.0, 0.1, 0.5]), np.eye(3), np.broadcast_to(np.eye(3), (15, 3, 3)).copy(), np.zeros(10)
        )
    }


def _ball(centre, radius=0.03, n=500, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return np.asarray(centre) + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_metric_known_answers():
    ball = _ball([0.0, 0.0, 0.6])
    tips_far = np.full((17, 5, 3), [0.0, 0.0, 0.4])  # 20 cm from the centre: 17 cm from the surface
    assert chunk_distance(tips_far, ball) == pytest.approx(0.17, abs=2e-3)
    tips_reach = tips_far.copy()
    tips_reach[10, 2] = [0.0, 0.0, 0.565]  # one tip 0.5 cm from the surface at step 10
    assert chunk_distance(tips_reach, ball) == pytest.approx(0.005, abs=2e-3)
    score = item_score(np.stack([tips_far, tips_reach]), ball)
    assert score == pytest.approx((0.17 + 0.005) / 2, abs=2e-3)
    summary = summarize_scores(np.array([0.01, 0.02, 0.06]))
    assert summary == pytest.approx({"mean_cm": 3.0, "median_cm": 2.0, "items": 3})


def test_points_from_rgbd_round_trip():
    K = intrinsics_matrix(200.0, 200.0, 32.0, 24.0)
    depth = np.full((48, 64), 1000.0)  # millimetres
    mask = np.zeros((48, 64), bool)
    mask[10:20, 30:40] = True
    depth[12, 32] = 0  # a hole
    pts = points_from_rgbd(depth, mask, K, depth_scale=1e-3)
    assert pts.shape == (99, 3)
    np.testing.assert_allclose(pts[:, 2], 1.0)
    uv = project(pts, K)
    assert uv[:, 0].min() >= 30 and uv[:, 0].max() <= 39 and uv[:, 1].min() >= 10
    with pytest.raises(BenchmarkError, match="no pixel"):
        points_from_rgbd(depth, np.zeros_like(mask), K)


def test_write_load_and_validate(tmp_path):
    image = np.zeros((48, 64, 3), np.uint8)
    write_item(tmp_path, "item0", image, INSTRUCTION, "right", (70.0, 55.0), _state(), _ball([0, 0, 0.6]))
    write_item(tmp_path, "item1", image, INSTRUCTION, "right", (70.0, 55.0), _state(), _ball([0.1, 0, 0.6]))
    assert [p.name for p in list_items(tmp_path)] == ["item0", "item1"]
    item = load_item(tmp_path / "item0")
    assert item.hand == "right" and item.object_points.shape == (500, 3)
    np.testing.assert_allclose(np.rad2deg(item.fov), [70.0, 55.0])
    assert validate_benchmark(tmp_path) == []


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.pop("hand"), "missing 'hand'"),
        (lambda m: m.update(instruction="grasp it"), "Left hand"),
        (lambda m: m.update(hand="middle"), "'left' or 'right'"),
        (lambda m: m.update(fov_deg=[1.2, 1.0, 3.0]), "fov_deg"),
        (
            lambda m: m["state"]["right"].update(global_orient=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
            "orthonormal",
        ),
        (lambda m: m.update(state={}), "no starting state"),
    ],
)
def test_validator_names_item_and_problem(tmp_path, edit, message):
    path = write_item(
        tmp_path,
        "bad",
        np.zeros((8, 8, 3), np.uint8),
        INSTRUCTION,
        "right",
        (70, 55),
        _state(),
        _ball([0, 0, 1]),
    )
    meta = json.loads((path / "item.json").read_text())
    edit(meta)
    (path / "item.json").write_text(json.dumps(meta))
    problems = validate_benchmark(tmp_path)
    assert len(problems) == 1 and "bad" in problems[0] and message in problems[0]


def test_points_must_load_without_pickle(tmp_path):
    path = write_item(
        tmp_path,
        "p",
        np.zeros((8, 8, 3), np.uint8),
        INSTRUCTION,
        "right",
        (70, 55),
        _state(),
        _ball([0, 0, 1]),
    )
    np.save(path / "object_points.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(BenchmarkError, match="not a plain numeric array"):
        load_item(path)
