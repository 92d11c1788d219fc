"""Hands: the MANO model (loaded without chumpy), batched forward kinematics and skinning in VITRA's
convention (right model only, left hands mirrored in x), a MANO-compatible skeleton and closed-form IK
from 21 keypoints, and a synthetic MANO-format model for tests and demos.

Joint arrays crossing module boundaries are in OpenPose order (`joints`); ``hand_pose`` is
``(..., 15, 3, 3)`` local rotations of MANO joints 1..15; the wrist translation is the wrist joint.
"""

from handvla.hands.ik import DEFAULT_PRIOR, IKPrior, IKResult, solve_ik
from handvla.hands.joints import (
    FINGERS,
    HAND_POSE_FINGER_ROWS,
    MANO_EXT_JOINT_NAMES,
    MANO_EXT_PARENTS,
    MANO_EXT_TO_OPENPOSE,
    MANO_FINGER_JOINTS,
    MANO_JOINT_NAMES,
    MANO_PARENTS,
    MANO_TIP_PARENTS,
    MANO_TIP_VERTEX_IDS,
    OPENPOSE_FINGER_JOINTS,
    OPENPOSE_JOINT_NAMES,
    OPENPOSE_PARENTS,
    OPENPOSE_TO_MANO_EXT,
    mano_ext_to_openpose,
    openpose_to_mano_ext,
)
from handvla.hands.mano import ManoLayer, ManoOutput
from handvla.hands.mano_file import (
    MANO_DOWNLOAD_URL,
    ManoModel,
    ManoModelNotFoundError,
    load_mano_model,
    resolve_mano_path,
    save_mano_npz,
    save_mano_pickle,
)
from handvla.hands.mano_pickle import (
    MANO_PICKLE,
    ChumpyArray,
    ChumpySelect,
    CscMatrix,
    read_mano_pickle,
    write_mano_pickle,
)
from handvla.hands.sides import MIRROR_X, Side, check_side, mirror_points, mirror_rotations
from handvla.hands.skeleton import HandSkeleton, bone_offsets, global_rotations, to_right_hand
from handvla.hands.synthetic import make_synthetic_mano, sample_hand_pose, write_synthetic_mano

__all__ = [
    "DEFAULT_PRIOR",
    "FINGERS",
    "HAND_POSE_FINGER_ROWS",
    "MANO_DOWNLOAD_URL",
    "MANO_EXT_JOINT_NAMES",
    "MANO_EXT_PARENTS",
    "MANO_EXT_TO_OPENPOSE",
    "MANO_FINGER_JOINTS",
    "MANO_JOINT_NAMES",
    "MANO_PARENTS",
    "MANO_PICKLE",
    "MANO_TIP_PARENTS",
    "MANO_TIP_VERTEX_IDS",
    "MIRROR_X",
    "OPENPOSE_FINGER_JOINTS",
    "OPENPOSE_JOINT_NAMES",
    "OPENPOSE_PARENTS",
    "OPENPOSE_TO_MANO_EXT",
    "ChumpyArray",
    "ChumpySelect",
    "CscMatrix",
    "HandSkeleton",
    "IKPrior",
    "IKResult",
    "ManoLayer",
    "ManoModel",
    "ManoModelNotFoundError",
    "ManoOutput",
    "Side",
    "bone_offsets",
    "check_side",
    "global_rotations",
    "load_mano_model",
    "make_synthetic_mano",
    "mano_ext_to_openpose",
    "mirror_points",
    "mirror_rotations",
    "openpose_to_mano_ext",
    "read_mano_pickle",
    "resolve_mano_path",
    "sample_hand_pose",
    "save_mano_npz",
    "save_mano_pickle",
    "solve_ik",
    "to_right_hand",
    "write_mano_pickle",
    "write_synthetic_mano",
]
