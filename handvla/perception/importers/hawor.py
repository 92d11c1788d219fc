"""HaWoR hand reconstructions (``demo.py`` output under ``<dir>/<video stem>/``) in VITRA's storage.

Files read (HaWoR's ``scripts/scripts_test_video``):

* ``cam_space/{0,1}/{s}_{e}.json`` (0 = left, 1 = right): one contiguous chunk of HaWoR frames
  ``s..e`` (inclusive) of one hand, camera space: ``init_root_orient`` ``(1, T, 3, 3)``,
  ``init_hand_pose`` ``(1, T, 15, 3, 3)`` (rotation matrices), ``init_trans`` ``(1, T, 3)``,
  ``init_betas`` ``(1, T, 10)``, ``T = e - s + 1``;
* ``world_space_res.pth``: a joblib pickle of ``[trans (2, N, 3), rot (2, N, 3) axis-angle,
  hand_pose (2, N, 45) axis-angle, betas (2, N, 10), valid (2, N)]``, every frame after HaWoR's
  infiller, in the world of its SLAM (read by `handvla.perception.importers.joblib_arrays`, no code
  run);
* ``SLAM/hawor_slam_w_scale_*.npz``: ``traj`` ``(N, 7)`` camera-to-world ``[t, q_xyzw]`` of DROID-SLAM
  (unscaled), ``scale`` (metres per SLAM unit), ``img_focal``, ``img_center``;
* ``est_focal.txt``: the focal HaWoR used (pixels of its frames; HaWoR uses 600 px when none is given).

HaWoR's conventions and how they are converted:

* ``transl`` is MANO's: the wrist joint is ``J0(beta) + transl`` (``J0`` the rest wrist of the hand's
  own model), in camera or world space alike; camera axes are OpenCV's;
* a left hand is run as a mirrored right hand and the y and z components of both the root and the
  finger axis-angles are negated, which makes them MANO_LEFT parameters (with the left model's
  shapedirs fixed to be the mirror of the right's). As MANO_LEFT is the right model mirrored in x,
  MANO_LEFT(R, theta) = M · MANO_RIGHT(M R M, M theta M) about the wrist (``M = diag(-1, 1, 1)``; a
  y/z-negated axis-angle is the mirror conjugate of the rotation). VITRA stores a left hand as the
  right model with its finger pose, mirrored in x, then oriented by ``global_orient``: so
  ``global_orient = R`` (the conjugate of the right-model rotation ``M R M``), ``hand_pose = M theta M``
  (the right model's) and the rest wrist is ``M J0_right(beta)``;
* HaWoR's frames are ``ffmpeg -vf fps=30`` of the video: HaWoR frame ``k`` is at ``k / 30`` s. Decoded
  frame ``j`` (at ``j / fps``) takes HaWoR frame ``round(j · 30 / fps)``, the identity for 30 fps videos.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from handvla.geometry import axis_angle_to_matrix, quat_xyzw_to_matrix
from handvla.hands.mano import ManoLayer
from handvla.hands.mano_file import ManoModel
from handvla.hands.sides import Side, mirror_points, mirror_rotations
from handvla.perception.importers.common import UpstreamFormatError, clean_rotations, numeric, open_npz
from handvla.perception.importers.joblib_arrays import load_joblib_arrays
from handvla.perception.protocols import ManoHands

HAWOR_FPS = 30.0  # HaWoR extracts the video's frames with ffmpeg's fps=30 filter
HAWOR_DEFAULT_FOCAL = 600.0  # px, what HaWoR uses without a given or estimated focal
HAWOR_SIDES: tuple[Side, Side] = ("left", "right")  # HaWoR's hand index 0 and 1
_CHUNK = re.compile(r"^(\d+)_(\d+)\.json$")


@dataclass(frozen=True)
class HaworHand:
    """One hand as HaWoR gives it (its convention: MANO_LEFT parameters for a left hand, MANO ``transl``).

    Attributes:
        frames: ``(n,)`` int64 HaWoR frame indices, ascending, unique.
        root: ``(n, 3, 3)`` MANO global orientation.
        hand_pose: ``(n, 15, 3, 3)`` MANO finger rotations.
        transl: ``(n, 3)`` MANO ``transl`` (the model origin's offset, not the wrist), metres.
        betas: ``(n, 10)`` MANO shape.
    """

    frames: np.ndarray
    root: np.ndarray
    hand_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray


@dataclass(frozen=True)
class HaworSlam:
    """HaWoR's SLAM cameras: ``c2w`` ``(N, 4, 4)`` camera-to-world in metres (``scale`` applied; OpenCV
    axes, the world is DROID's first frame), its ``focal`` (px) and principal point ``center`` (px)."""

    c2w: np.ndarray
    focal: float
    center: tuple[float, float]
    scale: float


def _stack(parts: list[HaworHand]) -> HaworHand:
    if not parts:
        empty = np.zeros((0,))
        return HaworHand(
            empty.astype(np.int64),
            np.zeros((0, 3, 3)),
            np.zeros((0, 15, 3, 3)),
            np.zeros((0, 3)),
            np.zeros((0, 10)),
        )
    parts = sorted(parts, key=lambda p: int(p.frames[0]))
    frames = np.concatenate([p.frames for p in parts])
    return HaworHand(
        frames=frames,
        root=np.concatenate([p.root for p in parts]),
        hand_pose=np.concatenate([p.hand_pose for p in parts]),
        transl=np.concatenate([p.transl for p in parts]),
        betas=np.concatenate([p.betas for p in parts]),
    )


def read_hawor_cam_space(directory: str | Path) -> dict[Side, HaworHand]:
    """Both hands' camera-space chunks of a HaWoR output directory (the one holding ``cam_space/``), in
    HaWoR's convention; a side without chunks has no frames. `UpstreamFormatError` for a missing
    ``cam_space``, a malformed chunk or overlapping chunks."""
    root = Path(directory) / "cam_space"
    if not root.is_dir():
        raise UpstreamFormatError(
            f"{Path(directory)}: no cam_space/ directory (not a HaWoR output directory)"
        )
    out: dict[Side, HaworHand] = {}
    for index, side in enumerate(HAWOR_SIDES):
        parts = []
        folder = root / str(index)
        for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            match = _CHUNK.match(path.name)
            if match is None:
                continue  # e.g. HaWoR's "_gt" (ground-truth boxes) variant
            start, end = int(match[1]), int(match[2])
            parts.append(_read_chunk(path, start, end))
        hand = _stack(parts)
        if np.any(np.diff(hand.frames) <= 0):
            raise UpstreamFormatError(f"{folder}: chunks overlap (a frame appears twice)")
        out[side] = hand
    return out


def _read_chunk(path: Path, start: int, end: int) -> HaworHand:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise UpstreamFormatError(f"{path}: not a readable JSON ({err})") from None
    if not isinstance(data, dict):
        raise UpstreamFormatError(f"{path}: expected a JSON object")
    T = end - start + 1
    if T < 1:
        raise UpstreamFormatError(f"{path}: the name's frame range {start}..{end} is empty")
    missing = [k for k in ("init_root_orient", "init_hand_pose", "init_trans", "init_betas") if k not in data]
    if missing:
        raise UpstreamFormatError(f"{path}: missing {missing} (not a HaWoR cam_space chunk)")
    root = numeric(data["init_root_orient"], (1, T, 3, 3), "init_root_orient", path)[0]
    pose = numeric(data["init_hand_pose"], (1, T, 15, 3, 3), "init_hand_pose", path)[0]
    return HaworHand(
        frames=np.arange(start, end + 1, dtype=np.int64),
        root=clean_rotations(root, "init_root_orient", path),
        hand_pose=clean_rotations(pose, "init_hand_pose", path),
        transl=numeric(data["init_trans"], (1, T, 3), "init_trans", path)[0],
        betas=numeric(data["init_betas"], (1, T, 10), "init_betas", path)[0],
    )


def read_hawor_world_space(path: str | Path) -> dict[Side, HaworHand]:
    """Both hands of ``world_space_res.pth`` (frames where ``valid``), world space, HaWoR's convention."""
    path = Path(path)
    value = load_joblib_arrays(path)
    if not isinstance(value, list | tuple) or len(value) != 5:
        raise UpstreamFormatError(
            f"{path}: expected [trans, rot, hand_pose, betas, valid], got {type(value).__name__}"
        )
    trans = numeric(value[0], (2, None, 3), "trans", path)
    N = trans.shape[1]
    rot = numeric(value[1], (2, N, 3), "rot", path)
    pose = numeric(value[2], (2, N, 45), "hand_pose", path)
    betas = numeric(value[3], (2, N, 10), "betas", path)
    valid = numeric(value[4], (2, N), "valid", path) > 0
    out: dict[Side, HaworHand] = {}
    for index, side in enumerate(HAWOR_SIDES):
        k = np.flatnonzero(valid[index])
        out[side] = HaworHand(
            frames=k.astype(np.int64),
            root=axis_angle_to_matrix(rot[index, k]),
            hand_pose=axis_angle_to_matrix(pose[index, k].reshape(-1, 15, 3)),
            transl=trans[index, k],
            betas=betas[index, k],
        )
    return out


def read_hawor_slam(path: str | Path) -> HaworSlam:
    """HaWoR's ``SLAM/hawor_slam_w_scale_*.npz`` (see the module docstring)."""
    path = Path(path)
    with open_npz(path) as archive:
        missing = [k for k in ("traj", "scale", "img_focal") if k not in archive.files]
        if missing:
            raise UpstreamFormatError(f"{path}: missing {missing} (not a HaWoR SLAM result)")
        traj = numeric(archive["traj"], (None, 7), "traj", path)
        scale = float(numeric(np.reshape(archive["scale"], -1)[:1], (1,), "scale", path)[0])
        focal = float(numeric(np.reshape(archive["img_focal"], -1)[:1], (1,), "img_focal", path)[0])
        center = (
            numeric(np.reshape(archive["img_center"], -1), (2,), "img_center", path)
            if "img_center" in archive.files
            else None
        )
    if scale <= 0 or focal <= 0:
        raise UpstreamFormatError(f"{path}: scale {scale} and img_focal {focal} must be positive")
    q = traj[:, 3:]
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise UpstreamFormatError(f"{path}: traj quaternions are not unit quaternions")
    c2w = np.tile(np.eye(4), (len(traj), 1, 1))
    c2w[:, :3, :3] = quat_xyzw_to_matrix(q / norms[:, None])
    c2w[:, :3, 3] = traj[:, :3] * scale
    cx, cy = (float(center[0]), float(center[1])) if center is not None else (float("nan"), float("nan"))
    return HaworSlam(c2w=c2w, focal=focal, center=(cx, cy), scale=scale)


def rest_wrist(model: ManoModel, betas: np.ndarray, side: Side) -> np.ndarray:
    """``J0(beta)`` ``(n, 3)`` of ``side``'s model for ``betas`` ``(n, 10)`` (the right model's mirrored
    in x for a left hand), metres."""
    regressor = model.J_regressor[0]
    j0 = regressor @ model.v_template + np.einsum("v,vck,nk->nc", regressor, model.shapedirs, betas)
    return mirror_points(j0) if side == "left" else j0


def hawor_to_vitra(hand: HaworHand, side: Side, model: ManoModel) -> ManoHands:
    """``hand`` (HaWoR's convention, any frame) in VITRA's storage in the same frame, over its ``n``
    frames, all valid (see the module docstring). ``model`` is the right-hand MANO model."""
    j0 = rest_wrist(model, hand.betas, side)
    glob = hand.root
    pose = mirror_rotations(hand.hand_pose) if side == "left" else hand.hand_pose
    wrist = j0 + hand.transl
    layer = ManoLayer(model, side, dtype=torch.float64)
    if len(hand.frames):
        with torch.no_grad():
            joints = layer(
                torch.from_numpy(hand.betas),
                torch.from_numpy(glob),
                torch.from_numpy(pose),
                torch.from_numpy(wrist),
            ).joints.numpy()
    else:
        joints = np.zeros((0, 21, 3))
    return ManoHands(
        global_orient=glob, hand_pose=pose, betas=hand.betas, wrist=wrist, rest_wrist=j0, joints=joints,
        valid=np.ones(len(hand.frames), dtype=bool),
    )  # fmt: skip


def to_camera(hands: ManoHands, w2c: np.ndarray) -> ManoHands:
    """World-space ``hands`` in the cameras of ``w2c`` ``(n, 4, 4)`` (world→camera, one per frame)."""
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    return ManoHands(
        global_orient=R @ hands.global_orient,
        hand_pose=hands.hand_pose,
        betas=hands.betas,
        wrist=np.einsum("nij,nj->ni", R, hands.wrist) + t,
        rest_wrist=hands.rest_wrist,
        joints=np.einsum("nij,nkj->nki", R, hands.joints) + t[:, None],
        valid=hands.valid,
    )


def decoded_to_hawor(num_frames: int, fps: float) -> np.ndarray:
    """HaWoR frame index ``(num_frames,)`` int64 of each decoded frame (see the module docstring)."""
    return np.rint(np.arange(num_frames) * HAWOR_FPS / float(fps)).astype(np.int64)


def video_hands(
    hands: dict[Side, ManoHands], frames: dict[Side, np.ndarray], num_frames: int, fps: float, source: Path
) -> dict[Side, ManoHands]:
    """Per decoded frame ``(num_frames, ...)``: each side's hands taken from the HaWoR frame of that
    decoded frame (`decoded_to_hawor`), invalid where HaWoR has none. ``frames[side]`` are the HaWoR
    frames of ``hands[side]``. `UpstreamFormatError` when HaWoR has frames beyond the video."""
    index = decoded_to_hawor(num_frames, fps)
    last = int(index[-1]) + 1 if num_frames else 0
    out: dict[Side, ManoHands] = {}
    for side, hand in hands.items():
        ids = frames[side]
        if len(ids) and int(ids.max()) > last:
            raise UpstreamFormatError(
                f"{source}: {side} hand at HaWoR frame {int(ids.max())}, beyond the video's {num_frames} "
                f"decoded frames at {fps:g} fps (HaWoR output of another video?)"
            )
        lookup = np.full(last + 2, -1, dtype=np.int64)
        lookup[ids] = np.arange(len(ids))
        pick = lookup[index]
        valid = pick >= 0
        src = np.where(valid, pick, 0)

        def take(
            a: np.ndarray, fill: np.ndarray, src: np.ndarray = src, valid: np.ndarray = valid
        ) -> np.ndarray:
            if len(a) == 0:
                return np.broadcast_to(fill, (num_frames, *fill.shape)).copy()
            out_a = a[src].copy()
            out_a[~valid] = fill
            return out_a

        eye = np.eye(3)
        out[side] = ManoHands(
            global_orient=take(hand.global_orient, eye),
            hand_pose=take(hand.hand_pose, np.broadcast_to(eye, (15, 3, 3))),
            betas=take(hand.betas, np.zeros(10)),
            wrist=take(hand.wrist, np.zeros(3)),
            rest_wrist=take(hand.rest_wrist, np.zeros(3)),
            joints=take(hand.joints, np.zeros((21, 3))),
            valid=valid,
        )
    return out


def find_slam(directory: Path) -> Path | None:
    """The ``SLAM/hawor_slam_w_scale_*.npz`` of a HaWoR output directory (the one covering the most
    frames when there are several), None when absent."""
    files = sorted((directory / "SLAM").glob("hawor_slam_w_scale_*.npz"))
    if not files:
        return None

    def span(path: Path) -> int:
        numbers = re.findall(r"\d+", path.stem)
        return int(numbers[-1]) - int(numbers[-2]) if len(numbers) >= 2 else 0

    return max(files, key=span)


def hawor_focal(directory: Path) -> float:
    """The focal (px of HaWoR's frames) HaWoR used: ``est_focal.txt``, else the SLAM's ``img_focal``,
    else HaWoR's default."""
    focal_file = directory / "est_focal.txt"
    if focal_file.is_file():
        try:
            focal = float(focal_file.read_text().strip())
        except ValueError:
            raise UpstreamFormatError(f"{focal_file}: not a number") from None
        if not np.isfinite(focal) or focal <= 0:
            raise UpstreamFormatError(f"{focal_file}: focal {focal} is not positive")
        return focal
    slam = find_slam(directory)
    return read_hawor_slam(slam).focal if slam is not None else HAWOR_DEFAULT_FOCAL


def load_hawor_hands(
    directory: str | Path, model: ManoModel, num_frames: int, fps: float, infilled: bool = False
) -> dict[Side, ManoHands]:
    """Both hands of a HaWoR output directory over the video's decoded frames, camera space, VITRA's
    storage. Default: the camera-space chunks (frames HaWoR detected the hand in). ``infilled``: the
    world-space result after HaWoR's infiller, brought into each frame's camera by HaWoR's SLAM cameras,
    on the frames from the first to the last chunk frame of each side (the infiller also fills hands
    never seen; those are not taken)."""
    directory = Path(directory)
    cam = read_hawor_cam_space(directory)
    if infilled:
        world_path = directory / "world_space_res.pth"
        slam_path = find_slam(directory)
        if not world_path.is_file() or slam_path is None:
            raise UpstreamFormatError(
                f"{directory}: '?infilled' needs world_space_res.pth and SLAM/hawor_slam_w_scale_*.npz"
            )
        world = read_hawor_world_space(world_path)
        slam = read_hawor_slam(slam_path)
        w2c = np.linalg.inv(slam.c2w)
        hands, frames = {}, {}
        for side in HAWOR_SIDES:
            seen = cam[side].frames
            hand = world[side]
            keep = (hand.frames >= seen.min()) & (hand.frames <= seen.max()) if len(seen) else hand.frames < 0
            if np.any(hand.frames[keep] >= len(w2c)):
                raise UpstreamFormatError(
                    f"{world_path}: frames beyond the {len(w2c)} SLAM cameras of {slam_path}"
                )
            part = HaworHand(
                hand.frames[keep], hand.root[keep], hand.hand_pose[keep], hand.transl[keep], hand.betas[keep]
            )
            hands[side] = to_camera(hawor_to_vitra(part, side, model), w2c[part.frames])
            frames[side] = part.frames
        return video_hands(hands, frames, num_frames, fps, directory)
    hands = {side: hawor_to_vitra(cam[side], side, model) for side in HAWOR_SIDES}
    return video_hands(hands, {s: cam[s].frames for s in HAWOR_SIDES}, num_frames, fps, directory)
