"""Human hand keypoints in the wrist frame dex-retargeting's robot configs are written for.

dex-retargeting takes 21 keypoints (OpenPose / MediaPipe order, metres) relative to the wrist, in the
frame its operator-to-MANO rotation produces (``OPERATOR2MANO_RIGHT`` / ``_LEFT`` applied to the
palm frame it estimates from the wrist, index MCP and middle MCP). Written out, that frame is:

* ``z``: from the wrist to the middle finger's MCP (along the palm, towards the fingers);
* ``y``: in the palm plane (wrist, index MCP, middle MCP), perpendicular to ``z``, towards the index
  side for a right hand and towards the little finger for a left hand;
* ``x = y × z``: the palm normal, out of the palm (the side the fingers curl to).

`hand_frame` builds it from the keypoints alone, so any 21-keypoint source works (our episodes'
``joints_*space``, predictions, a live hand estimator, a glove). A human hand of the other side than
the robot hand is mirrored first (a mirrored left hand is a right hand).

`load_human_hand` reads the keypoints of one hand from an episode ``.npy`` (``joints_worldspace``, the
hand's kept frames) or a ``handvla predict`` ``prediction.npz`` (``{side}_keypoints`` of one sample,
every pose valid).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handvla.actions.layout import SIDES

NUM_KEYPOINTS = 21
WRIST, INDEX_MCP, MIDDLE_MCP = 0, 5, 9
#: below this length (metres) a palm bone is degenerate and the frame undefined
MIN_BONE = 1e-6


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def palm_is_degenerate(keypoints: np.ndarray) -> np.ndarray:
    """``(...)`` True where the wrist, index MCP and middle MCP do not span a plane."""
    k = np.asarray(keypoints, dtype=np.float64)
    z = k[..., MIDDLE_MCP, :] - k[..., WRIST, :]
    a = k[..., INDEX_MCP, :] - k[..., WRIST, :]
    return np.linalg.norm(np.cross(z, a), axis=-1) < MIN_BONE**2


def hand_frame(keypoints: np.ndarray, side: str) -> np.ndarray:
    """``(..., 3, 3)`` rotations whose columns are the hand frame's x, y, z axes (module docstring) in
    the keypoints' frame; ``keypoints (..., 21, 3)``, ``side`` the hand's side."""
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    k = np.asarray(keypoints, dtype=np.float64)
    if k.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints must be (..., 21, 3), got {k.shape}")
    if palm_is_degenerate(k).any():
        raise ValueError("keypoints with a degenerate palm (wrist, index and middle MCP on a line)")
    z = _unit(k[..., MIDDLE_MCP, :] - k[..., WRIST, :])
    a = k[..., INDEX_MCP, :] - k[..., WRIST, :]
    y = _unit(a - np.sum(a * z, axis=-1, keepdims=True) * z)
    if side == "left":
        y = -y
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def mirror(keypoints: np.ndarray) -> np.ndarray:
    """The keypoints mirrored in x: a left hand becomes a right hand and back."""
    out = np.array(keypoints, dtype=np.float64)
    out[..., 0] *= -1.0
    return out


def to_hand_frame(keypoints: np.ndarray, side: str, robot_side: str | None = None) -> np.ndarray:
    """``(..., 21, 3)`` keypoints relative to the wrist in the hand frame of ``robot_side`` (default
    ``side``); a human hand of the other side is mirrored first."""
    robot_side = side if robot_side is None else robot_side
    k = np.asarray(keypoints, dtype=np.float64)
    if robot_side != side:
        k = mirror(k)
    frame = hand_frame(k, robot_side)
    return np.einsum("...kj,...ji->...ki", k - k[..., WRIST : WRIST + 1, :], frame)


@dataclass(frozen=True)
class HumanHand:
    """One hand's keypoints over time: ``keypoints (T, 21, 3)`` metres in the source's frame,
    ``valid (T,)`` where they hold a hand, its ``side`` and where it came from."""

    keypoints: np.ndarray
    valid: np.ndarray
    side: str
    source: str

    @property
    def num_frames(self) -> int:
        return int(self.keypoints.shape[0])


def _from_prediction(path: Path, side: str | None, sample: int) -> HumanHand:
    try:
        with np.load(path, allow_pickle=False) as data:
            sides = [s for s in SIDES if f"{s}_keypoints" in data.files]
            if not sides:
                raise ValueError(f"{path}: no left_keypoints / right_keypoints (not a handvla prediction)")
            if side is None:
                if len(sides) > 1:
                    raise ValueError(f"{path} holds both hands: choose one with --side")
                side = sides[0]
            if side not in sides:
                raise ValueError(f"{path}: no {side} hand (it holds {', '.join(sides)})")
            points = np.asarray(data[f"{side}_keypoints"], dtype=np.float64)
    except (zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: not a readable .npz ({err})") from None
    if points.ndim != 4 or points.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"{path}: {side}_keypoints must be (samples, poses, 21, 3), got {points.shape}")
    if not 0 <= sample < points.shape[0]:
        raise ValueError(f"{path}: --sample {sample} outside 0..{points.shape[0] - 1}")
    k = points[sample]
    valid = np.all(np.isfinite(k), axis=(1, 2)) & ~palm_is_degenerate(np.nan_to_num(k))
    return HumanHand(k, valid, side, f"{path.name} sample {sample}")


def load_human_hand(path: str | Path, side: str | None = None, sample: int = 0) -> HumanHand:
    """The keypoints of one hand of an episode ``.npy`` (``side`` default: its main hand) or a
    ``prediction.npz`` (``side`` needed when it holds both; ``sample`` selects the sampled chunk)."""
    from handvla.episodes.npy_io import read_episode

    path = Path(path)
    if side is not None and side not in SIDES:
        raise ValueError(f"--side must be left or right, got {side!r}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix == ".npz":
        return _from_prediction(path, side, sample)
    episode = read_episode(path)
    side = side or episode.anno_type
    hand = episode.hand(side)
    valid = hand.kept.astype(bool) & ~palm_is_degenerate(hand.joints_worldspace)
    if not valid.any():
        raise ValueError(f"{path}: the {side} hand is never kept")
    return HumanHand(np.asarray(hand.joints_worldspace, dtype=np.float64), valid, side, path.name)
