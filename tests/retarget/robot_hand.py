"""A generated five-finger kinematic URDF (no meshes) and dex-retargeting configs for it, so the
retargeting tests run without ../shared.

Frame: the palm link's z along the fingers, y towards the thumb (a right hand), x out of the palm,
the frame dex-retargeting's configs expect. Each finger: a spread joint about x, then MCP, PIP, DIP
flexion joints about +y (curling towards +x); the thumb starts beside the palm and points diagonally.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
BASES = {
    "thumb": (0.01, 0.03, 0.02),
    "index": (0.0, 0.025, 0.09),
    "middle": (0.0, 0.0, 0.095),
    "ring": (0.0, -0.022, 0.09),
    "pinky": (0.0, -0.042, 0.08),
}
LENGTHS = {"thumb": (0.04, 0.03, 0.025), "default": (0.045, 0.028, 0.022)}
FLEX = (0.0, 1.6)
SPREAD = (-0.3, 0.3)


INERTIA = '<inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>'


def _link(name: str) -> str:
    return f'<link name="{name}"><inertial><mass value="0.01"/>{INERTIA}</inertial></link>'


def _joint(name: str, parent: str, child: str, xyz, axis, limits, rpy=(0, 0, 0)) -> str:
    kind = "fixed" if limits is None else "revolute"
    limit = (
        "" if limits is None else f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="1" velocity="1"/>'
    )
    ax = "" if axis is None else f'<axis xyz="{axis[0]} {axis[1]} {axis[2]}"/>'
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="{rpy[0]} {rpy[1]} {rpy[2]}"/>{ax}{limit}</joint>'
    )


def urdf_text() -> str:
    parts = ['<?xml version="1.0"?><robot name="test_hand">', _link("palm")]
    for f in FINGERS:
        lengths = LENGTHS.get(f, LENGTHS["default"])
        # the thumb points sideways and forwards: its chain is turned about x
        rpy = (-0.9, 0, 0) if f == "thumb" else (0, 0, 0)
        parts.append(_link(f"{f}_base"))
        parts.append(_joint(f"{f}_spread", "palm", f"{f}_base", BASES[f], (1, 0, 0), SPREAD, rpy))
        parent, offset = f"{f}_base", (0, 0, 0)
        for k, seg in enumerate(("proximal", "middle", "distal")):
            child = f"{f}_{seg}"
            parts.append(_link(child))
            parts.append(_joint(f"{f}_flex{k}", parent, child, offset, (0, 1, 0), FLEX))
            parent, offset = child, (0, 0, lengths[k])
        parts.append(_link(f"{f}_tip"))
        parts.append(_joint(f"{f}_tip_joint", parent, f"{f}_tip", offset, None, None))
    parts.append("</robot>")
    return "".join(parts)


def angle_map() -> dict:
    angles = []
    for f, root in zip(FINGERS[1:], (5, 9, 13, 17), strict=True):
        triplets = [(0, root, root + 1), (root, root + 1, root + 2), (root + 1, root + 2, root + 3)]
        angles += [
            {"joint": f"{f}_flex{k}", "triplet": list(t), "human_range": [0.0, 1.6]}
            for k, t in enumerate(triplets)
        ]
        if f != "index":
            angles.append(
                {"joint": f"{f}_spread", "triplet": [0, root, root + 1], "human_range": [-0.3, 0.3],
                 "axis": [1, 0, 0], "project": True}
            )  # fmt: skip
    angles += [
        {"joint": "thumb_flex1", "triplet": [1, 2, 3], "human_range": [0.0, 1.6]},
        {"joint": "thumb_flex2", "triplet": [2, 3, 4], "human_range": [0.0, 1.6]},
    ]
    return {
        "lateral_joints": ["thumb_spread", "thumb_flex0", "index_spread"],
        "vectors": [
            {"origin": "palm", "task": "thumb_tip", "human": [0, 4]},
            {"origin": "index_base", "task": "index_tip", "human": [5, 8]},
        ],
        "angles": angles,
    }


def write_hand(directory: Path) -> tuple[Path, Path]:
    """``(urdf_dir, config.yml)``: the URDF at ``urdf_dir/test_hand/test_hand_right.urdf`` and a vector
    config (relative urdf_path) with an angle_matching section."""
    root = directory / "urdf"
    (root / "test_hand").mkdir(parents=True, exist_ok=True)
    (root / "test_hand" / "test_hand_right.urdf").write_text(urdf_text())
    config = {
        "retargeting": {
            "type": "vector",
            "urdf_path": "test_hand/test_hand_right.urdf",
            "target_origin_link_names": ["palm"] * 5,
            "target_task_link_names": [f"{f}_tip" for f in FINGERS],
            "target_link_human_indices": [[0] * 5, [4, 8, 12, 16, 20]],
            "scaling_factor": 1.0,
            "low_pass_alpha": 1.0,
        },
        "angle_matching": angle_map(),
    }
    path = directory / "test_hand_right.yml"
    path.write_text(yaml.safe_dump(config))
    return root, path


def robot_keypoints(robot, qpos: np.ndarray) -> np.ndarray:
    """``(21, 3)`` OpenPose-order keypoints of the generated hand at ``qpos`` (pinocchio order): the
    palm origin as the wrist, then per finger its base, the middle and distal link origins and the
    tip, read off the links (the human frame of these keypoints is the palm frame)."""
    robot.compute_forward_kinematics(np.asarray(qpos, dtype=np.float64))
    points = [robot.get_link_pose(robot.get_link_index("palm"))[:3, 3]]
    for f in FINGERS:
        for link in (f"{f}_base", f"{f}_middle", f"{f}_distal", f"{f}_tip"):
            points.append(robot.get_link_pose(robot.get_link_index(link))[:3, 3])
    return np.array(points)
