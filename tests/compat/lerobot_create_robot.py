"""Run in the lerobot side venv: write a robot dataset with lerobot's own `LeRobotDataset.create`.

usage: python lerobot_create_robot.py COLUMNS.npz OUT_ROOT
COLUMNS.npz holds `lengths` (E,), `tasks` (task texts), `images` (sum T, H, W, 3) uint8 and the
concatenated columns `observation.state` (sum T, 18) float32, `action` (sum T, 12) float32,
`observation.right_valid` (sum T, 1) bool, `observation.quat_wxyz` (sum T, 4), `observation.euler`
(sum T, 3) float32, `task_index` (sum T,). Videos are encoded with h264.
"""

import logging
import sys
import warnings
from pathlib import Path

import lerobot_shim  # noqa: F401  (declares torchvision's op schemas before torchvision is imported)
import numpy as np

logging.disable(logging.WARNING)
warnings.filterwarnings("ignore")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

CAMERA = "observation.images.head"


def main() -> None:
    columns = np.load(sys.argv[1])
    out = Path(sys.argv[2])
    images = columns["images"]
    features = {
        CAMERA: {
            "dtype": "video",
            "shape": tuple(images.shape[1:]),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": (18,),
            "names": [str(n) for n in columns["state_names"]],
        },
        "action": {"dtype": "float32", "shape": (12,), "names": [f"joint_{k}" for k in range(12)]},
        "observation.right_valid": {"dtype": "bool", "shape": (1,), "names": None},
        "observation.quat_wxyz": {"dtype": "float32", "shape": (4,), "names": ["w", "x", "y", "z"]},
        "observation.euler": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    }
    dataset = LeRobotDataset.create(
        "handvla/robot", fps=int(columns["fps"]), features=features, root=out, robot_type="xhand_arm",
        use_videos=True, vcodec="h264",
    )  # fmt: skip
    tasks = [str(t) for t in columns["tasks"]]
    row = 0
    for length in columns["lengths"]:
        for _ in range(int(length)):
            dataset.add_frame(
                {
                    CAMERA: images[row],
                    "observation.state": columns["observation.state"][row],
                    "action": columns["action"][row],
                    "observation.right_valid": columns["observation.right_valid"][row],
                    "observation.quat_wxyz": columns["observation.quat_wxyz"][row],
                    "observation.euler": columns["observation.euler"][row],
                    "task": tasks[int(columns["task_index"][row])],
                }
            )
            row += 1
        dataset.save_episode()
    dataset.finalize()


if __name__ == "__main__":
    main()
