"""Hand joint names, kinematic trees and the index maps between the MANO and OpenPose orders.

Two orders are used in handvla:

* **OpenPose / MediaPipe 21** (the order of every 21-joint array that crosses a module boundary, and of
  ``joints_camspace`` / ``joints_worldspace`` in VITRA-1M episodes): 0 wrist; 1-4 thumb CMC, MCP, IP,
  tip; 5-8 index MCP, PIP, DIP, tip; 9-12 middle; 13-16 ring; 17-20 pinky.
* **MANO 16 kinematic joints** (the order of ``hand_pose`` rows, of the model's ``J_regressor`` and
  skinning weights): 0 wrist, 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb. ``hand_pose``
  ``(15, 3, 3)`` holds the local rotations of MANO joints 1..15, in that order.

"MANO extended" (21) is the 16 kinematic joints followed by the five fingertip vertices (smplx vertex
ids) in the order thumb, index, middle, ring, pinky; ``OpenPose[k] = MANO_ext[MANO_EXT_TO_OPENPOSE[k]]``
(the map of HaMeR / HaWoR / VITRA's ``mano_wrapper.py``).
"""

from __future__ import annotations

import numpy as np

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")

OPENPOSE_JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc",
    "thumb_mcp",
    "thumb_ip",
    "thumb_tip",
    "index_mcp",
    "index_pip",
    "index_dip",
    "index_tip",
    "middle_mcp",
    "middle_pip",
    "middle_dip",
    "middle_tip",
    "ring_mcp",
    "ring_pip",
    "ring_dip",
    "ring_tip",
    "pinky_mcp",
    "pinky_pip",
    "pinky_dip",
    "pinky_tip",
)
#: The OpenPose indices of the fingertips: thumb, index, middle, ring, pinky.
OPENPOSE_FINGERTIPS: tuple[int, ...] = (4, 8, 12, 16, 20)
#: The OpenPose indices of the palm: the wrist and the four finger MCPs (index, middle, ring, pinky).
OPENPOSE_PALM: tuple[int, ...] = (0, 5, 9, 13, 17)
#: Parent of each OpenPose joint (-1 for the wrist).
OPENPOSE_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)

MANO_JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index1",
    "index2",
    "index3",
    "middle1",
    "middle2",
    "middle3",
    "pinky1",
    "pinky2",
    "pinky3",
    "ring1",
    "ring2",
    "ring3",
    "thumb1",
    "thumb2",
    "thumb3",
)
#: Parent of each of the 16 MANO kinematic joints (-1 for the wrist); the tree of ``kintree_table``.
MANO_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
NUM_MANO_JOINTS = 16
NUM_HAND_POSE_JOINTS = 15
NUM_HAND_JOINTS = 21

#: smplx fingertip vertex ids (``vertex_ids['mano']``), in the order thumb, index, middle, ring, pinky.
MANO_TIP_VERTEX_IDS: tuple[int, ...] = (744, 320, 443, 554, 671)
#: The MANO joint each fingertip hangs from (the finger's last kinematic joint), same order as the tips.
MANO_TIP_PARENTS: tuple[int, ...] = (15, 3, 6, 12, 9)

MANO_EXT_JOINT_NAMES: tuple[str, ...] = (
    *MANO_JOINT_NAMES,
    "thumb_tip",
    "index_tip",
    "middle_tip",
    "ring_tip",
    "pinky_tip",
)
#: Parent of each MANO-extended joint (16 kinematic joints, then the five tips).
MANO_EXT_PARENTS: tuple[int, ...] = (*MANO_PARENTS, *MANO_TIP_PARENTS)

#: ``OpenPose[k] = MANO_ext[MANO_EXT_TO_OPENPOSE[k]]``.
MANO_EXT_TO_OPENPOSE: tuple[int, ...] = (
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
#: The inverse map: ``MANO_ext[i] = OpenPose[OPENPOSE_TO_MANO_EXT[i]]``.
OPENPOSE_TO_MANO_EXT: tuple[int, ...] = tuple(int(i) for i in np.argsort(MANO_EXT_TO_OPENPOSE))

#: MANO kinematic joints of each finger, base to tip (excluding the fingertip vertex).
MANO_FINGER_JOINTS: dict[str, tuple[int, int, int]] = {
    "thumb": (13, 14, 15),
    "index": (1, 2, 3),
    "middle": (4, 5, 6),
    "ring": (10, 11, 12),
    "pinky": (7, 8, 9),
}
#: Rows of ``hand_pose`` (15 joints = MANO joints 1..15) of each finger, base to tip.
HAND_POSE_FINGER_ROWS: dict[str, tuple[int, int, int]] = {
    name: tuple(j - 1 for j in joints)  # type: ignore[misc]
    for name, joints in MANO_FINGER_JOINTS.items()
}
#: OpenPose joints of each finger, base to tip (tip included).
OPENPOSE_FINGER_JOINTS: dict[str, tuple[int, int, int, int]] = {
    "thumb": (1, 2, 3, 4),
    "index": (5, 6, 7, 8),
    "middle": (9, 10, 11, 12),
    "ring": (13, 14, 15, 16),
    "pinky": (17, 18, 19, 20),
}


def mano_ext_to_openpose(joints: np.ndarray) -> np.ndarray:
    """MANO-extended joints ``(..., 21, D)`` -> OpenPose order ``(..., 21, D)`` (any array type with
    numpy-style indexing, e.g. numpy arrays or torch tensors)."""
    return joints[..., list(MANO_EXT_TO_OPENPOSE), :]


def openpose_to_mano_ext(joints: np.ndarray) -> np.ndarray:
    """OpenPose-order joints ``(..., 21, D)`` -> MANO-extended order ``(..., 21, D)``."""
    return joints[..., list(OPENPOSE_TO_MANO_EXT), :]
