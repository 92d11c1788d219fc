"""3D motion labeling of one video into one VITRA-1M episode (CPU).

`label_motion(video)` runs, timing each stage (`MotionResult.timings`):

1. **read:** all frames, resized to at most ``work_width`` px wide (default 480; K is estimated at
   this size and scaled back to the video's size in the episode); Ego4D calibrations undistort here;
2. **hands:** `MediaPipeHands` (VIDEO mode) and hand/forearm masks;
3. **motion:** `FlowCameraMotion` decides static vs moving (score and threshold are reported);
4. **poses + intrinsics:** moving: `ColmapPoses` (focal self-calibrated unless K / FoV are given);
   static: identity extrinsics and the user K, else the default FoV. If the SfM fails, the camera
   falls back to chained KLT rotations with zero translation (``result.notes`` says so);
5. **lift:** metric camera-space joints per hand (`handvla.perception.hand3d`);
6. **scale:** moving camera: `HandDepthScale` turns the SfM units into metres (unscaled and noted
   when impossible);
7. **world:** hands composed with the camera-to-world poses, cleaned (`clean_world_track`), then IK
   (`fit_rotations`) in world space, and `HandTrack.from_world`.

The episode spans the whole video (``video_decode_frame = 0..T-1``), ``anno_type`` is the hand kept on
more frames (right on a tie), no captions (``caption_status = "none"``). The world frame is the first
frame's camera. ``beta`` is zeros (see `handvla.perception.hand3d`). A video without hands gives empty
(never kept) tracks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handvla.episodes import Episode, HandTrack
from handvla.geometry import UnifiedCamera, invert_se3, transform_points
from handvla.hands import HandSkeleton
from handvla.labeling.motion_world import CleaningOptions, clean_world_track
from handvla.perception.camera_motion import FlowCameraMotion, klt_rotations
from handvla.perception.colmap_poses import ColmapPoses, SfMError
from handvla.perception.hand3d import DEFAULT_HAND_SCALE, fit_rotations, lift_track
from handvla.perception.intrinsics import apply_undistortion, default_static_intrinsics, intrinsics_for_video
from handvla.perception.masks import detection_masks
from handvla.perception.mediapipe_hands import MediaPipeHands
from handvla.perception.protocols import CameraMotionResult, CameraPoses, HandDetections
from handvla.perception.scale import HandDepthScale, scale_poses
from handvla.video import VideoReader

SIDES = ("left", "right")


@dataclass
class MotionOptions:
    """Options of `label_motion` (see the module docstring)."""

    intrinsics: str | Path | np.ndarray | UnifiedCamera | None = None
    fov_deg: float | None = None
    work_width: int = 480
    motion_threshold: float | None = None
    force_moving: bool | None = None  # override the static/moving decision
    hand_scale: float = DEFAULT_HAND_SCALE
    depth_sigma: float = 2.0
    hand_confidence: float = 0.3
    hand_model: str | Path | None = None
    skeleton: HandSkeleton | None = None
    sfm_stride: int | None = 1
    cleaning: CleaningOptions = field(default_factory=CleaningOptions)


@dataclass
class MotionResult:
    """The episode and what was measured on the way."""

    episode: Episode
    motion: CameraMotionResult
    K_work: np.ndarray  # K at the working resolution
    work_size: tuple[int, int]
    intrinsics_source: str
    poses: CameraPoses
    detections: HandDetections
    timings: dict[str, float]
    notes: list[str]


def _read_frames(path: Path, work_width: int) -> tuple[list[np.ndarray], float, tuple[int, int]]:
    reader = VideoReader(path)
    try:
        h, w = reader.height, reader.width
        fps = float(reader.fps or 30.0)
        frames = []
        for frame in reader.iter_frames():
            if frame.shape[1] > work_width:
                nh = int(round(frame.shape[0] * work_width / frame.shape[1]))
                frame = cv2.resize(frame, (work_width, nh), interpolation=cv2.INTER_AREA)
            frames.append(np.ascontiguousarray(frame))
    finally:
        reader.close()
    if not frames:
        raise ValueError(f"{path}: the video has no decodable frame")
    return frames, fps, (h, w)


def _side_arrays(det: HandDetections, side: str) -> tuple[np.ndarray, ...]:
    T = det.num_frames
    kp, z, world = np.zeros((T, 21, 2)), np.zeros((T, 21)), np.zeros((T, 21, 3))
    valid = np.zeros(T, dtype=bool)
    for t, frame in enumerate(det.frames):
        if side in frame:
            o = frame[side]
            kp[t], z[t], world[t], valid[t] = o.keypoints_2d, o.keypoints_z, o.world, True
    return kp, z, world, valid


def _rotation_only_poses(frames, masks, K) -> CameraPoses:
    rel, ok = klt_rotations(frames, K, masks)
    ext = np.tile(np.eye(4), (len(frames), 1, 1))
    for t in range(1, len(frames)):
        ext[t, :3, :3] = rel[t - 1] @ ext[t - 1, :3, :3]
    return CameraPoses(
        extrinsics=ext, registered=np.concatenate([[True], ok]), info={"klt_pairs": float(ok.sum())}
    )


def label_motion(video: str | Path, options: MotionOptions | None = None) -> MotionResult:
    """Label ``video`` (see the module docstring). Raises `handvla.video.VideoError` (naming the file)
    for unreadable videos."""
    opt = options or MotionOptions()
    path = Path(video)
    timings: dict[str, float] = {}
    notes: list[str] = []
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    frames, fps, (src_h, src_w) = _read_frames(path, opt.work_width)
    h, w = frames[0].shape[:2]
    T = len(frames)
    user = intrinsics_for_video((h, w), opt.intrinsics, opt.fov_deg)
    if user is not None and user.undistort is not None:
        frames = [apply_undistortion(f, user.undistort) for f in frames]
    lap("read")

    detections = MediaPipeHands(opt.hand_model, confidence=opt.hand_confidence)(frames, fps)
    masks = detection_masks(detections)
    lap("hands")

    estimator = FlowCameraMotion() if opt.motion_threshold is None else FlowCameraMotion(opt.motion_threshold)
    motion = estimator(frames, masks)
    moving = motion.moving if opt.force_moving is None else bool(opt.force_moving)
    lap("motion")

    if moving:
        K = user.K if user is not None else None
        try:
            poses = ColmapPoses(stride=opt.sfm_stride)(frames, masks, K, fps)
            if K is None:
                K = np.array([[poses.focal, 0, w / 2.0], [0, poses.focal, h / 2.0], [0, 0, 1]])
            source = user.source if user is not None else "colmap"
            if not poses.registered.all():
                notes.append(f"{int((~poses.registered).sum())} frames interpolated between SfM poses")
        except SfMError as err:
            K = K if K is not None else default_static_intrinsics((h, w)).K
            source = user.source if user is not None else "default-fov"
            poses = _rotation_only_poses(frames, masks, K)
            notes.append(f"SfM failed ({err}); rotation-only KLT camera, zero translation")
    else:
        intr = user or default_static_intrinsics((h, w))
        K, source = intr.K, intr.source
        poses = CameraPoses(
            extrinsics=np.tile(np.eye(4), (T, 1, 1)), registered=np.ones(T, bool), metric=True
        )
    lap("poses")

    joints_cam: dict[str, np.ndarray] = {}
    detected: dict[str, np.ndarray] = {}
    for side in SIDES:
        kp, z, world, valid = _side_arrays(detections, side)
        joints_cam[side] = lift_track(kp, z, world, valid, K, opt.hand_scale, opt.depth_sigma)
        detected[side] = valid
    lap("lift")

    if moving and not poses.metric and poses.points_world.size:
        scale = HandDepthScale()(poses, joints_cam, detected, K, image_width=w)
        if scale is None:
            notes.append("metric scale unavailable (no hand near scene points): translation in SfM units")
        else:
            poses = scale_poses(poses, scale)
    lap("scale")

    ext = poses.extrinsics
    c2w = invert_se3(ext)
    tracks: dict[str, HandTrack] = {}
    kept_counts = {}
    for side in SIDES:
        valid = detected[side]
        if not valid.any():
            tracks[side] = HandTrack.absent(ext)
            kept_counts[side] = 0
            continue
        world = np.zeros_like(joints_cam[side])
        world[valid] = transform_points(c2w[valid], joints_cam[side][valid])
        world, kept = clean_world_track(world, valid, fps, opt.cleaning)
        kept_counts[side] = int(kept.sum())
        if not kept.any():
            tracks[side] = HandTrack.absent(ext)
            continue
        glob, pose, fk = fit_rotations(world, kept, side, opt.skeleton)
        placeholder_orient = np.swapaxes(ext[:, :3, :3], 1, 2)
        glob = np.where(kept[:, None, None], glob, placeholder_orient)
        fk[~kept] = 0.0
        tracks[side] = HandTrack.from_world(ext, np.zeros(10), glob, pose, fk, kept.astype(np.int64))
    lap("world")

    if all(c == 0 for c in kept_counts.values()):
        notes.append("no hands detected: empty tracks")
    anno = "left" if kept_counts["left"] > kept_counts["right"] else "right"
    K_out = K.copy()
    K_out[0] *= src_w / w
    K_out[1] *= src_h / h
    episode = Episode(
        extrinsics=ext,
        intrinsics=K_out,
        video_decode_frame=np.arange(T, dtype=np.int64),
        video_name=path.stem,
        anno_type=anno,
        text={"left": [], "right": []},
        text_rephrase={"left": [], "right": []},
        left=tracks["left"],
        right=tracks["right"],
        caption_status="none",
    )
    return MotionResult(
        episode=episode, motion=motion, K_work=K, work_size=(h, w), intrinsics_source=source,
        poses=poses, detections=detections, timings=timings, notes=notes,
    )  # fmt: skip
