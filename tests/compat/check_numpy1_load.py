"""Check that episode files load with plain numpy, as the official code does (it pins numpy < 2).

Usage: ``python check_numpy1_load.py FILE [FILE ...]`` in a venv with only numpy (CI uses
numpy==1.26.4; this script imports nothing from handvla). Each file is opened with
``np.load(path, allow_pickle=True).item()`` and its keys, types, dtypes and shapes are compared with
the official example's; the pickle must be protocol <= 3 and name only the numpy 1 globals the
official files use (numpy before 1.26 cannot import the ``numpy._core`` names numpy 2 writes).
Exits 0 when every file passes, 1 otherwise (one line per problem), 2 without arguments.
"""

from __future__ import annotations

import pickletools
import struct
import sys

import numpy as np

# key -> (dtype, shape); "T" is the number of frames. Scalars have shape ().
EPISODE_ARRAYS = {
    "video_clip_id_segment": ("int64", ("T",)),
    "extrinsics": ("float64", ("T", 4, 4)),
    "intrinsics": ("float64", (3, 3)),
    "video_decode_frame": ("int64", ("T",)),
}
EPISODE_SCALARS = ("avg_speed", "total_rotvec_degree", "total_transl_dist")
HAND_ARRAYS = {
    "beta": ("float64", (10,)),
    "global_orient_camspace": ("float64", ("T", 3, 3)),
    "global_orient_worldspace": ("float64", ("T", 3, 3)),
    "hand_pose": ("float64", ("T", 15, 3, 3)),
    "transl_camspace": ("float64", ("T", 3)),
    "transl_worldspace": ("float64", ("T", 3)),
    "kept_frames": ("int64", ("T",)),
    "joints_camspace": ("float32", ("T", 21, 3)),
    "joints_worldspace": ("float64", ("T", 21, 3)),
    "wrist": ("float32", ("T", 1, 3)),
}
HAND_OPTIONAL_SCALARS = (
    "max_translation_movement",
    "max_wrist_rotation_movement",
    "max_finger_joint_angle_movement",
)
EPISODE_KEYS = {
    *EPISODE_ARRAYS,
    *EPISODE_SCALARS,
    "video_name",
    "anno_type",
    "text",
    "text_rephrase",
    "left",
    "right",
}
HAND_KEYS = {*HAND_ARRAYS, *HAND_OPTIONAL_SCALARS}


def _check_array(where: str, value: object, dtype: str, shape: tuple, T: int) -> list[str]:
    if not isinstance(value, np.ndarray):
        return [f"{where}: expected an ndarray, got {type(value).__name__}"]
    want = tuple(T if s == "T" else s for s in shape)
    problems = []
    if value.dtype != np.dtype(dtype):
        problems.append(f"{where}: dtype {value.dtype}, expected {dtype}")
    if value.shape != want:
        problems.append(f"{where}: shape {value.shape}, expected {want}")
    return problems


def _check_text(where: str, text: object, T: int, rephrase: bool) -> list[str]:
    if not isinstance(text, dict) or set(text) != {"left", "right"}:
        return [f"{where}: expected a dict with keys 'left' and 'right'"]
    problems = []
    for side, entries in text.items():
        if not isinstance(entries, list):
            problems.append(f"{where}.{side}: expected a list")
            continue
        for i, entry in enumerate(entries):
            ok = (
                isinstance(entry, tuple)
                and len(entry) == 2
                and isinstance(entry[1], tuple)
                and len(entry[1]) == 2
            )
            if ok:
                caption, (start, end) = entry
                ok = isinstance(caption, list) if rephrase else isinstance(caption, str)
                ok = (
                    ok
                    and all(isinstance(v, int | np.integer) for v in (start, end))
                    and 0 <= start <= end <= T
                )
            if not ok:
                problems.append(f"{where}.{side}[{i}]: malformed entry {entry!r}")
    return problems


NUMPY1_GLOBALS = {
    "numpy.core.multiarray _reconstruct",
    "numpy.core.multiarray scalar",
    "numpy ndarray",
    "numpy dtype",
}


def _check_globals(path: str) -> list[str]:
    """The pickle must be protocol <= 3 and name only `NUMPY1_GLOBALS`."""
    with open(path, "rb") as f:
        raw = f.read()
    if raw[:6] != b"\x93NUMPY" or raw[6:8] != b"\x01\x00":
        return ["not a version 1.0 .npy file"]
    (length,) = struct.unpack("<H", raw[8:10])
    problems = []
    for opcode, arg, _ in pickletools.genops(raw[10 + length :]):
        if opcode.name == "PROTO" and arg > 3:
            problems.append(f"pickle protocol {arg}, expected <= 3")
        if opcode.name in ("GLOBAL", "INST") and arg not in NUMPY1_GLOBALS:
            problems.append(f"pickle names {arg!r}, which numpy < 1.26 may not import")
        if opcode.name == "STACK_GLOBAL":
            problems.append("pickle uses STACK_GLOBAL (protocol 4)")
    return list(dict.fromkeys(problems))


def check_file(path: str) -> list[str]:
    """The problems of one file (empty when it loads and matches the official layout)."""
    try:
        problems = _check_globals(path)
    except Exception as err:  # report any failure as a problem
        return [f"unreadable pickle: {type(err).__name__}: {err}"]
    if problems:
        return problems
    try:
        data = np.load(path, allow_pickle=True).item()
    except Exception as err:  # report any load failure as a problem
        return [f"np.load failed: {type(err).__name__}: {err}"]
    if not isinstance(data, dict):
        return [f"item is a {type(data).__name__}, not a dict"]
    problems = []
    keys = set(data) - {"caption_status"}
    if keys != EPISODE_KEYS:
        problems.append(
            f"keys differ: missing {sorted(EPISODE_KEYS - keys)}, extra {sorted(keys - EPISODE_KEYS)}"
        )
        return problems
    T = int(np.shape(data["extrinsics"])[0])
    for key, (dtype, shape) in EPISODE_ARRAYS.items():
        problems += _check_array(key, data[key], dtype, shape, T)
    for key in EPISODE_SCALARS:
        if type(data[key]) is not np.float64:
            problems.append(f"{key}: type {type(data[key]).__name__}, expected numpy.float64")
    for key in ("video_name", "anno_type"):
        if not isinstance(data[key], str):
            problems.append(f"{key}: expected a str")
    if data["anno_type"] not in ("left", "right"):
        problems.append(f"anno_type: {data['anno_type']!r}")
    problems += _check_text("text", data["text"], T, rephrase=False)
    problems += _check_text("text_rephrase", data["text_rephrase"], T, rephrase=True)
    for side in ("left", "right"):
        hand = data[side]
        if not isinstance(hand, dict) or set(hand) != HAND_KEYS:
            problems.append(f"{side}: expected a dict with keys {sorted(HAND_KEYS)}")
            continue
        for key, (dtype, shape) in HAND_ARRAYS.items():
            problems += _check_array(f"{side}.{key}", hand[key], dtype, shape, T)
        for key in HAND_OPTIONAL_SCALARS:
            if hand[key] is not None and type(hand[key]) is not np.float64:
                problems.append(
                    f"{side}.{key}: type {type(hand[key]).__name__}, expected numpy.float64 or None"
                )
    return problems


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    failed = 0
    for path in argv:
        problems = check_file(path)
        if problems:
            failed += 1
            for problem in problems:
                print(f"FAIL {path}: {problem}")
        else:
            print(f"ok   {path} (numpy {np.__version__})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
