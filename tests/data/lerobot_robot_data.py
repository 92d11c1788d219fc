"""LeRobot v3.0 robot datasets for the tests, made from synthetic TeleData episodes.

The same arm + hand motion is stored three ways: TeleData ``.h5`` + ``.mp4`` (the reference path),
a LeRobot dataset written here with pyarrow (`write_lerobot_robot`), and one written by lerobot's own
``LeRobotDataset.create`` in the side venv (``tests/compat/lerobot_create_robot.py`` reads the
``columns.npz`` of `robot_columns`). Poses are stored in the arm base in millimetres and degrees, so
the mapping's units and ``camera_to_base`` are exercised.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import yaml

from handvla.data.lerobot.layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    INFO_PATH,
    VIDEO_PATH,
    feature_column,
    write_table,
    write_tasks,
)
from handvla.data.robot_sample import read_tele_episode
from handvla.data.synthetic_robot import write_synthetic_tele_episode
from handvla.geometry import matrix_to_axis_angle, matrix_to_euler_xyz, matrix_to_quat_xyzw
from handvla.video.writer import VideoWriter, write_video

SIZE = (48, 64)
FPS = 30
CAMERA = "observation.images.head"
STATE_NAMES = (
    [f"{a}_mm" for a in "xyz"] + [f"rotvec_{a}_deg" for a in "xyz"] + [f"joint_{k}" for k in range(12)]
)
JOINT_NAMES = [f"joint_{k}" for k in range(12)]
TASKS = ["Left hand: None. Right hand: Pick up the cup.", "Left hand: None. Right hand: Put the cup down."]


def frame_image(k: int) -> np.ndarray:
    """Video frame ``k``: distinct per frame."""
    h, w = SIZE
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r = 127 + 100 * np.sin(x / w * 2 * np.pi + 0.4 * k)
    g = 127 + 100 * np.cos(y / h * 2 * np.pi - 0.4 * k)
    return np.stack([r, g, np.full_like(x, (31 * k) % 256)], axis=-1).clip(0, 255).astype(np.uint8)


def tele_dir(root: Path, lengths=(24, 22)) -> Path:
    """TeleData episodes ``ep{i}.h5`` + ``ep{i}.mp4`` (right arm, frame 20 masked: lengths > 20)."""
    root.mkdir(parents=True)
    for i, T in enumerate(lengths):
        write_synthetic_tele_episode(root / f"ep{i}.h5", T=T, seed=i)
        write_video(root / f"ep{i}.mp4", [frame_image(k) for k in range(T)], fps=FPS)
    return root


def camera_to_base(tele: Path) -> np.ndarray:
    import h5py

    with h5py.File(tele / "ep0.h5", "r") as f:
        return np.asarray(f["kinematics/head_camera_to_right_arm_base"][()])


def robot_columns(tele: Path) -> list[dict[str, np.ndarray]]:
    """Per episode the LeRobot columns of the TeleData episodes in ``tele``: state (T, 18) float32
    [mount position mm, rotation vector deg, measured joints deg], action (T, 12) commanded joints deg,
    valid (T, 1) bool, task_index (T,) (the second half of each episode does the second task); the
    rotation also as a wxyz quaternion (T, 4) and as 'xyz' Euler angles in rad (T, 3)."""
    base = camera_to_base(tele)
    out = []
    for path in sorted(tele.glob("*.h5")):
        episode = read_tele_episode(path)
        hand = episode.hands["right"]
        T = episode.num_frames
        in_base = base @ hand.mount_in_cam
        state = np.concatenate(
            [
                in_base[:, :3, 3] * 1000.0,
                np.rad2deg(matrix_to_axis_angle(in_base[:, :3, :3])),
                np.rad2deg(hand.joint_state),
            ],
            axis=1,
        )
        out.append(
            {
                "observation.state": state.astype(np.float32),
                "action": np.rad2deg(hand.joint_action).astype(np.float32),
                "observation.right_valid": hand.valid[:, None],
                "observation.quat_wxyz": matrix_to_quat_xyzw(in_base[:, :3, :3])[:, [3, 0, 1, 2]].astype(
                    np.float32
                ),
                "observation.euler": matrix_to_euler_xyz(in_base[:, :3, :3]).astype(np.float32),
                "task_index": (np.arange(T) >= T // 2).astype(np.int64),
            }
        )
    return out


def write_mapping(path: Path, tele: Path, camera: str = CAMERA, **changes) -> Path:
    """The embodiment mapping of these datasets (TeleData's intrinsics, the arm base's transform)."""
    K = read_tele_episode(tele / "ep0.h5").intrinsics
    mapping = {
        "camera": camera,
        "intrinsics": K.tolist(),
        "hands": {
            "right": {
                "translation": "observation.state[x_mm, y_mm, z_mm]",
                "translation_unit": "mm",
                "rotation": "observation.state[3:6]",
                "rotation_format": "axis_angle",
                "rotation_unit": "deg",
                "joint_state": "observation.state[6:18]",
                "joint_action": "action",
                "joint_unit": "deg",
                "camera_to_base": camera_to_base(tele).tolist(),
                "valid": "observation.right_valid",
            }
        },
    }
    for key, value in changes.items():
        mapping["hands"]["right"][key] = value
    path.write_text(yaml.safe_dump(mapping))
    return path


def write_lerobot_robot(root: Path, tele: Path) -> Path:
    """A LeRobot v3.0 dataset of the episodes in ``tele`` (one data file, one video file), written with
    pyarrow and PyAV."""
    episodes = robot_columns(tele)
    features = {
        CAMERA: {"dtype": "video", "shape": [*SIZE, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [18], "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": [12], "names": JOINT_NAMES},
        "observation.right_valid": {"dtype": "bool", "shape": [1], "names": None},
        "observation.quat_wxyz": {"dtype": "float32", "shape": [4], "names": ["w", "x", "y", "z"]},
        "observation.euler": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        **DEFAULT_FEATURES,
    }
    tables, rows, total = [], [], 0
    video = root / VIDEO_PATH.format(video_key=CAMERA, chunk_index=0, file_index=0)
    video.parent.mkdir(parents=True)
    with VideoWriter(video, FPS, gop_size=2, pix_fmt="yuv420p") as writer:
        for e, cols in enumerate(episodes):
            T = len(cols["task_index"])
            for k in range(T):
                writer.write(frame_image(k))
            data = {
                **{k: v for k, v in cols.items()},
                "timestamp": (np.arange(T) / FPS).astype(np.float32),
                "frame_index": np.arange(T),
                "episode_index": np.full(T, e),
                "index": np.arange(total, total + T),
            }
            tables.append(pa.table({k: feature_column(v, features[k]) for k, v in data.items()}))
            rows.append(
                {
                    "episode_index": e,
                    "tasks": TASKS,
                    "length": T,
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": total,
                    "dataset_to_index": total + T,
                    f"videos/{CAMERA}/chunk_index": 0,
                    f"videos/{CAMERA}/file_index": 0,
                    f"videos/{CAMERA}/from_timestamp": total / FPS,
                    f"videos/{CAMERA}/to_timestamp": (total + T) / FPS,
                }
            )
            total += T
    write_table(root / DATA_PATH.format(chunk_index=0, file_index=0), pa.concat_tables(tables))
    write_table(root / EPISODES_PATH.format(chunk_index=0, file_index=0), pa.Table.from_pylist(rows))
    write_tasks(root, TASKS)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "xhand_arm",
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(TASKS),
        "fps": FPS,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }
    (root / INFO_PATH).write_text(json.dumps(info))
    return root
