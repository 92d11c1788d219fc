"""Camera poses of a moving camera with pycolmap (SIFT, sequential matching, incremental mapping).

* **Keyframes:** every ``stride``-th frame (plus the last frame) goes into the SfM; the other frames
  are interpolated (rotation slerp, camera centre linear) between the neighbouring registered
  keyframes and flagged ``registered = False``. Default ``stride = 1``: on the VITRA example stride 2
  halves the SfM time but the interpolated frames raise the per-pair rotation error from 0.05° to
  0.67° median (head motion is not smooth at frame level); ``keyframe_fps`` picks the stride from the
  frame rate instead when ``stride`` is None.
* **Masks:** hand masks (255 = hand) are passed to COLMAP so that no feature lies on a hand (without
  them the mapper builds spurious models and pose flips, ``cpu_motion_feasibility.md`` §4).
* **Camera:** one shared camera; ``SIMPLE_PINHOLE`` with the focal self-calibrated (principal point
  fixed at the image centre) when no K is given, else ``PINHOLE`` with K held fixed.
* **Failures:** the largest model is used. Keyframes it does not register are interpolated from the
  registered ones like the non-keyframes (held constant beyond the first / last registered one) and
  flagged. When no model is found, `SfMError` is raised.
* **Frame:** world = the first frame's camera (up to the SfM's arbitrary scale; `CameraPoses.metric`
  False until `handvla.perception.scale` sets the scale).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from handvla.geometry import invert_se3
from handvla.perception.protocols import CameraPoses


class SfMError(RuntimeError):
    """No reconstruction could be made."""


def interpolate_poses(extrinsics: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill the world→camera poses where ``known`` is False: slerp of the rotations, linear camera
    centres between known neighbours, held constant outside them. Needs at least one known pose."""
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    known = np.asarray(known, dtype=bool)
    idx = np.flatnonzero(known)
    if idx.size == 0:
        raise ValueError("no known pose to interpolate from")
    T = len(extrinsics)
    c2w = invert_se3(extrinsics[idx])
    t = np.clip(np.arange(T), idx[0], idx[-1]).astype(np.float64)
    if idx.size == 1:
        rots = Rotation.from_matrix(np.repeat(c2w[:, :3, :3], T, axis=0))
        centres = np.repeat(c2w[:, :3, 3], T, axis=0)
    else:
        rots = Slerp(idx.astype(np.float64), Rotation.from_matrix(c2w[:, :3, :3]))(t)
        centres = np.stack([np.interp(t, idx, c2w[:, :3, 3][:, k]) for k in range(3)], axis=1)
    out = np.tile(np.eye(4), (T, 1, 1))
    out[:, :3, :3] = rots.as_matrix()
    out[:, :3, 3] = centres
    out = invert_se3(out)
    out[known] = extrinsics[known]
    return out


def keyframe_indices(num_frames: int, stride: int) -> np.ndarray:
    """Every ``stride``-th frame and the last one."""
    idx = np.arange(0, num_frames, max(int(stride), 1))
    if idx[-1] != num_frames - 1:
        idx = np.append(idx, num_frames - 1)
    return idx


class ColmapPoses:
    """`CameraPoseEstimator` with pycolmap (see the module docstring)."""

    def __init__(
        self,
        stride: int | None = 1,
        keyframe_fps: float = 15.0,
        max_features: int = 2048,
        overlap: int = 10,
        num_threads: int | None = None,
        workdir: str | Path | None = None,
    ):
        self.stride = stride
        self.keyframe_fps = float(keyframe_fps)
        self.max_features = int(max_features)
        self.overlap = int(overlap)
        self.num_threads = int(num_threads or os.cpu_count() or 1)
        self.workdir = workdir

    def stride_for(self, fps: float) -> int:
        if self.stride is not None:
            return max(int(self.stride), 1)
        return max(int(round((fps or 30.0) / self.keyframe_fps)), 1)

    def __call__(
        self,
        frames: Sequence[np.ndarray],
        masks: Sequence[np.ndarray | None],
        K: np.ndarray | None,
        fps: float = 30.0,
    ) -> CameraPoses:
        import pycolmap

        pycolmap.logging.minloglevel = 2  # COLMAP logs every image at INFO level

        T = len(frames)
        h, w = frames[0].shape[:2]
        keys = keyframe_indices(T, self.stride_for(fps))
        with tempfile.TemporaryDirectory(dir=self.workdir) as tmp:
            root = Path(tmp)
            img_dir, mask_dir, out_dir = root / "images", root / "masks", root / "sparse"
            for d in (img_dir, mask_dir, out_dir):
                d.mkdir()
            names = []
            for t in keys:
                name = f"{t:06d}.jpg"
                names.append(name)
                cv2.imwrite(
                    str(img_dir / name),
                    cv2.cvtColor(frames[t], cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95],
                )
                m = masks[t] if masks is not None else None
                keep = (
                    np.full((h, w), 255, np.uint8) if m is None else np.where(m > 0, 0, 255).astype(np.uint8)
                )
                cv2.imwrite(str(mask_dir / f"{name}.png"), keep)
            db = root / "db.db"
            reader = pycolmap.ImageReaderOptions()
            reader.mask_path = str(mask_dir)
            if K is None:
                reader.camera_model = "SIMPLE_PINHOLE"
                reader.camera_params = f"{1.2 * max(h, w):.3f},{w / 2:.3f},{h / 2:.3f}"
            else:
                reader.camera_model = "PINHOLE"
                reader.camera_params = ",".join(f"{v:.6f}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = self.num_threads
            extraction.sift.max_num_features = self.max_features
            pycolmap.extract_features(
                db, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
            )  # fmt: skip
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = self.overlap
            # one matching thread and a fixed seed: the RANSAC of the two-view geometries is then
            # reproducible (with several threads the pairs draw from the generator in any order)
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = 1
            pycolmap.set_random_seed(0)
            pycolmap.match_sequential(
                db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
            )
            options = pycolmap.IncrementalPipelineOptions()
            options.num_threads = self.num_threads
            options.ba_refine_focal_length = K is None
            options.ba_refine_principal_point = False
            options.ba_refine_extra_params = False
            options.random_seed = 0
            models = pycolmap.incremental_mapping(db, img_dir, out_dir, options=options)
        if not models:
            raise SfMError(f"COLMAP found no reconstruction in {len(keys)} keyframes")
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        return _poses_from(rec, T, K)


def _poses_from(rec, T: int, K: np.ndarray | None) -> CameraPoses:
    ext = np.tile(np.eye(4), (T, 1, 1))
    known = np.zeros(T, dtype=bool)
    for image in rec.images.values():
        if not image.has_pose:
            continue
        t = int(Path(image.name).stem)
        ext[t, :3, :] = image.cam_from_world().matrix()
        known[t] = True
    if not known.any():
        raise SfMError("COLMAP registered no image")
    first = int(np.flatnonzero(known)[0])
    first_pose = ext[first].copy()  # world := the first registered camera: X_new = first_pose · X_old
    ext[known] = ext[known] @ invert_se3(first_pose)
    ext = interpolate_poses(ext, known)
    cam = next(iter(rec.cameras.values()))
    focal = float(cam.params[0]) if K is None else None
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    pts = pts @ first_pose[:3, :3].T + first_pose[:3, 3] if pts.size else pts
    info = {"registered_keyframes": float(known.sum()), "points": float(len(pts)), "models": 1.0}
    return CameraPoses(extrinsics=ext, registered=known, focal=focal, points_world=pts, info=info)
