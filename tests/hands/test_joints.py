import numpy as np

from handvla import hands as h


def test_orders_and_names():
    assert len(h.OPENPOSE_JOINT_NAMES) == len(h.MANO_EXT_JOINT_NAMES) == 21
    assert len(h.MANO_JOINT_NAMES) == len(h.MANO_PARENTS) == 16
    assert h.MANO_PARENTS == (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
    assert h.MANO_TIP_VERTEX_IDS == (744, 320, 443, 554, 671)
    assert h.MANO_EXT_TO_OPENPOSE == (
        0,
        13,
        14,
        15,
        16,
        1,
        2,
        3,
        17,
        4,
        5,
        6,
        18,
        10,
        11,
        12,
        19,
        7,
        8,
        9,
        20,
    )
    # the map sends every MANO name to the OpenPose joint of the same finger and rank
    rank = {"1": "mcp", "2": "pip", "3": "dip"}
    for k, i in enumerate(h.MANO_EXT_TO_OPENPOSE):
        op, mano = h.OPENPOSE_JOINT_NAMES[k], h.MANO_EXT_JOINT_NAMES[i]
        if mano == "wrist" or mano.endswith("_tip"):
            assert op == mano
        elif mano.startswith("thumb"):
            assert op == {"thumb1": "thumb_cmc", "thumb2": "thumb_mcp", "thumb3": "thumb_ip"}[mano]
        else:
            assert op == f"{mano[:-1]}_{rank[mano[-1]]}"


def test_parents_agree_across_orders():
    for k, i in enumerate(h.MANO_EXT_TO_OPENPOSE):
        parent_op = h.OPENPOSE_PARENTS[k]
        parent_mano = h.MANO_EXT_PARENTS[i]
        if parent_op < 0:
            assert parent_mano < 0
        else:
            assert h.MANO_EXT_TO_OPENPOSE[parent_op] == parent_mano


def test_finger_tables():
    for f, finger in enumerate(h.FINGERS):
        mano = h.MANO_FINGER_JOINTS[finger]
        assert [h.MANO_EXT_TO_OPENPOSE[k] for k in h.OPENPOSE_FINGER_JOINTS[finger]] == [*mano, 16 + f]
        assert h.MANO_TIP_PARENTS[f] == mano[-1]
        assert h.HAND_POSE_FINGER_ROWS[finger] == tuple(j - 1 for j in mano)


def test_reorder_round_trip():
    x = np.random.default_rng(0).normal(size=(4, 21, 3))
    np.testing.assert_array_equal(h.openpose_to_mano_ext(h.mano_ext_to_openpose(x)), x)
    np.testing.assert_array_equal(h.mano_ext_to_openpose(x)[:, 1], x[:, 13])
