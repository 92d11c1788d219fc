import json
import os

import numpy as np
import pytest

from handvla.actions.normalization import (
    EPS,
    Statistics,
    StatisticsAccumulator,
    StatisticsError,
    combine_statistics,
)


def _stats(seed: int, state: int = 122, action: int = 102) -> Statistics:
    rng = np.random.default_rng(seed)
    return Statistics(rng.standard_normal(state), rng.uniform(0.1, 1, state), rng.standard_normal(action),
                      rng.uniform(0.1, 1, action), dataset_name=f"d{seed}")  # fmt: skip


def test_normalize_round_trip_and_formula():
    s = _stats(0)
    x = np.random.default_rng(1).standard_normal((16, 102))
    np.testing.assert_allclose(s.normalize_action(x), (x - s.action_mean) / (s.action_std + EPS))
    np.testing.assert_allclose(s.denormalize_action(s.normalize_action(x)), x, atol=1e-12)
    y = np.random.default_rng(2).standard_normal(122)
    np.testing.assert_allclose(s.denormalize_state(s.normalize_state(y)), y, atol=1e-12)


def test_json_round_trip_official_layout(tmp_path):
    s = _stats(0)
    path = tmp_path / "stats.json"
    s.save(path)
    raw = json.loads(path.read_text())
    assert set(raw) == {"dataset_name", "state_left", "action_left", "state_right", "action_right"}
    assert len(raw["state_left"]["mean"]) == 61 and len(raw["action_right"]["std"]) == 51
    back = Statistics.load(path, kind="human")
    np.testing.assert_array_equal(back.state_mean, s.state_mean)
    np.testing.assert_array_equal(back.action_std, s.action_std)


def test_saved_file_mode_follows_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        _stats(0).save(tmp_path / "stats.json")
    finally:
        os.umask(old)
    assert (tmp_path / "stats.json").stat().st_mode & 0o777 == 0o640  # not tempfile's private 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["stats.json"]


def test_missing_left_is_filled_like_the_official_loader(tmp_path):
    raw = _stats(0, 36, 36).to_json()
    del raw["state_left"], raw["action_left"]
    stats = Statistics.from_json(raw)
    assert stats.kind == "robot"
    np.testing.assert_array_equal(stats.state_mean[:18], 1e-4)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r.pop("state_right"), "missing key 'state_right'"),
        (lambda r: r.pop("action_left"), "missing key 'action_left'"),
        (lambda r: r["state_left"]["mean"].pop(), "differ"),
        (lambda r: r["action_left"].pop("std"), "'mean' and 'std'"),
    ],
)
def test_bad_statistics_fail_at_load(tmp_path, edit, message):
    raw = _stats(0).to_json()
    edit(raw)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(StatisticsError, match=message):
        Statistics.load(path)


def test_robot_statistics_refused_for_human_data(tmp_path):
    path = tmp_path / "robot.json"
    _stats(0, 36, 36).save(path)
    with pytest.raises(StatisticsError, match="robot data, not human data"):
        Statistics.load(path, kind="human")
    with pytest.raises(StatisticsError, match="fit neither"):
        _stats(0, 100, 102)


def test_combine_linear_and_pooled():
    a, b = _stats(0), _stats(1)
    lin = combine_statistics([a, b], num_frames=[100, 300], weights=[3.0, 1.0])
    w = np.array([300, 300]) / 600  # 100*3 and 300*1
    np.testing.assert_allclose(lin.action_mean, w[0] * a.action_mean + w[1] * b.action_mean)
    np.testing.assert_allclose(lin.action_std, w[0] * a.action_std + w[1] * b.action_std)
    pooled = combine_statistics([a, b], num_frames=[100, 300], weights=[3.0, 1.0], method="pooled")
    var = w[0] * (a.state_std**2 + a.state_mean**2) + w[1] * (b.state_std**2 + b.state_mean**2)
    np.testing.assert_allclose(pooled.state_std, np.sqrt(var - pooled.state_mean**2))
    with pytest.raises(StatisticsError, match="different kinds"):
        combine_statistics([a, _stats(2, 36, 36)], [1, 1])


def test_pooled_equals_statistics_of_the_concatenation():
    rng = np.random.default_rng(3)
    xa, xb = rng.normal(1, 2, (500, 61)), rng.normal(-1, 0.5, (1500, 61))
    acc = []
    for x in (xa, xb):
        s = StatisticsAccumulator()
        for key, dim in (("state", 61), ("action", 51)):
            for side in ("left", "right"):
                s.add(key, side, x[:, :dim])
        acc.append(s.finish("d"))
    pooled = combine_statistics(acc, [500, 1500], method="pooled")
    both = np.concatenate([xa, xb])
    np.testing.assert_allclose(pooled.state_mean[:61], both.mean(0), atol=1e-10)
    np.testing.assert_allclose(pooled.state_std[:61], both.std(0), atol=1e-10)


def test_accumulator_needs_rows():
    with pytest.raises(StatisticsError, match="no valid"):
        StatisticsAccumulator().finish("empty")
