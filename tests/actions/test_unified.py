import numpy as np

from handvla.actions.unified import pad_actions, pad_human_state, pad_robot_state, unpad_human_state


def test_pad_actions_human():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((16, 102))
    mask = np.zeros((16, 2), dtype=bool)
    mask[:, 1] = True
    mask[3, 0] = True
    padded, pmask = pad_actions(a, mask)
    assert padded.shape == pmask.shape == (16, 192) and pmask.dtype == bool
    np.testing.assert_array_equal(padded[:, 51:102], a[:, 51:])
    np.testing.assert_array_equal(padded[3, :51], a[3, :51])
    np.testing.assert_array_equal(padded[0, :51], 0.0)
    np.testing.assert_array_equal(padded[:, 102:], 0.0)
    assert not pmask[:, 102:].any() and pmask[:, 51:102].all()
    none, only_mask = pad_actions(None, mask)
    assert none is None
    np.testing.assert_array_equal(only_mask, pmask)


def test_pad_human_state_drops_betas_and_round_trips():
    rng = np.random.default_rng(1)
    s = rng.standard_normal(122)
    padded, mask = pad_human_state(s, np.array([True, True]))
    np.testing.assert_array_equal(padded[:51], s[:51])
    np.testing.assert_array_equal(padded[51:102], s[61:112])
    np.testing.assert_array_equal(padded[102:], 0.0)
    assert mask[:102].all() and not mask[102:].any()
    betas = np.stack([s[51:61], s[112:122]])
    np.testing.assert_array_equal(unpad_human_state(padded, betas), s)
    padded, mask = pad_human_state(s, np.array([False, True]))
    np.testing.assert_array_equal(padded[:51], 0.0)
    assert not mask[:51].any()


def test_pad_robot_state():
    s = np.arange(1.0, 37.0)
    padded, mask = pad_robot_state(s, np.array([False, True]), hand_dim=18)
    np.testing.assert_array_equal(padded[:18], 0.0)
    np.testing.assert_array_equal(padded[18:36], s[18:])
    assert mask[18:36].all() and not mask[:18].any() and not mask[36:].any()
