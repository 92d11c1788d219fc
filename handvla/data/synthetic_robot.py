"""Synthetic teleoperation episodes in the VITRA-TeleData layout, with known poses (tests, demos)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from handvla.geometry import axis_angle_to_matrix, make_se3, matrix_to_axis_angle, random_rotations


def write_synthetic_tele_episode(path: Path, T: int = 30, seed: int = 0, has_left: bool = False) -> dict:
    """Write a right-arm episode whose hand mount moves 1 cm/frame along camera x, turning 0.02 rad/frame
    about camera z, with frame 20 masked; returns the ground truth (``mount_in_cam`` ``(T, 4, 4)``,
    measured ``joints`` and commanded ``command`` ``(T, 12)``)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    mount_in_cam = make_se3(
        axis_angle_to_matrix(np.outer(0.02 * t, [0, 0, 1.0])) @ random_rotations(1, rng)[0],
        np.stack([0.01 * t, np.full(T, 0.1), np.full(T, 0.6)], axis=1),
    )
    cam_to_base = make_se3(random_rotations(1, rng)[0], rng.normal(size=3))
    mount_in_base = cam_to_base @ mount_in_cam
    pose6 = np.concatenate([mount_in_base[:, :3, 3], matrix_to_axis_angle(mount_in_base[:, :3, :3])], axis=1)
    joints = rng.uniform(0, 1, (T, 12))
    command = joints + 0.05
    mask = np.ones(T, dtype=bool)
    mask[20] = False
    with h5py.File(path, "w") as f:
        meta = f.create_group("meta")
        meta["instruction"] = "Left hand: None. Right hand: Pick up the cup."
        meta["video_path"] = path.with_suffix(".mp4").name
        meta["frame_count"] = T
        meta["fps"] = 30.0
        meta["has_left"] = has_left
        meta["has_right"] = True
        kin = f.create_group("kinematics")
        for side in ("left", "right"):
            kin[f"head_camera_to_{side}_arm_base"] = cam_to_base
            kin[f"{side}_ee_urdf_to_hand_mount"] = np.eye(4)
            f[f"state/{side}_hand_mount_pose"] = pose6
            f[f"state/{side}_hand_joint"] = joints
            f[f"action/{side}_hand_joint"] = command
            f[f"mask/{side}_arm"] = mask
            f[f"mask/{side}_hand"] = np.ones(T, dtype=bool)
        f["observation/camera/intrinsics"] = np.array([[390.0, 0, 320], [0, 390, 240], [0, 0, 1]])
    return {"mount_in_cam": mount_in_cam, "joints": joints, "command": command}
