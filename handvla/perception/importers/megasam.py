"""MegaSaM camera tracking results: ``outputs/{scene}_droid.npz`` or ``{scene}_sgd_cvd_hr.npz``.

A MegaSaM result is an ``.npz`` of any name holding ``images`` ``(N, h, w, 3)`` uint8 RGB, ``depths``
``(N, h, w)``, ``intrinsic`` ``(3, 3)`` and ``cam_c2w`` ``(N, 4, 4)`` (camera-to-world, OpenCV axes);
it is recognised by those keys. Conventions, as MegaSaM's ``test_demo.py`` makes them:

* its frames are the input frames resized so that their area is about ``384 x 512``
  (``h1 = int(H · sqrt(384·512 / (H·W)))``, ``w1`` likewise), then cropped from the top-left corner to
  multiples of 8; ``intrinsic`` is the input K multiplied by ``(w1 / W, h1 / H)`` (the crop keeps the
  principal point), so `megasam_intrinsics` divides by the same factors;
* ``cam_c2w`` holds the first ``min(N, 1000)`` frames; frame ``i`` is the ``i``-th input image, the
  decoded frame ``i`` when the images were extracted from the video without skipping;
* translations are in the units of MegaSaM's depth prior (the official pipeline normalises it by
  half its 98th percentile: not metres) unless the user declares the file metric;
* ``depths`` is the resized input depth prior, not the bundle-adjusted depth: it is never read here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handvla.perception.importers.common import (
    UpstreamFormatError,
    clean_rotations,
    npz_array_shape,
    numeric,
    open_npz,
)

MEGASAM_KEYS = ("images", "depths", "intrinsic", "cam_c2w")
MEGASAM_AREA = 384 * 512  # target area of MegaSaM's resized frames, pixels
MEGASAM_CROP = 8  # MegaSaM crops its frames to multiples of this
MEGASAM_MAX_FRAMES = 1000  # MegaSaM writes the poses of at most this many frames


@dataclass(frozen=True)
class MegasamResult:
    """A MegaSaM result file.

    Attributes:
        cam_c2w: ``(N, 4, 4)`` float64 camera-to-world poses, OpenCV axes, MegaSaM's units.
        intrinsic: ``(3, 3)`` K of MegaSaM's resized and cropped frames, pixels.
        frame_size: ``(h, w)`` of those frames (the ``images``' size).
        path: the file.
    """

    cam_c2w: np.ndarray
    intrinsic: np.ndarray
    frame_size: tuple[int, int]
    path: Path

    @property
    def num_frames(self) -> int:
        return int(self.cam_c2w.shape[0])

    def extrinsics(self) -> np.ndarray:
        """World→camera ``(N, 4, 4)`` (the inverse of ``cam_c2w``)."""
        R = self.cam_c2w[:, :3, :3]
        out = np.tile(np.eye(4), (self.num_frames, 1, 1))
        out[:, :3, :3] = np.swapaxes(R, 1, 2)
        out[:, :3, 3] = -np.einsum("nji,nj->ni", R, self.cam_c2w[:, :3, 3])
        return out


def read_megasam(path: str | Path) -> MegasamResult:
    """Read a MegaSaM ``.npz`` (see the module docstring); `UpstreamFormatError` names the file and the
    problem (missing keys, shapes, non-rotations)."""
    path = Path(path)
    with open_npz(path) as archive:
        missing = [k for k in MEGASAM_KEYS if k not in archive.files]
        if missing:
            raise UpstreamFormatError(
                f"{path}: not a MegaSaM result (missing {missing}; expected keys {list(MEGASAM_KEYS)})"
            )
        c2w = numeric(archive["cam_c2w"], (None, 4, 4), "cam_c2w", path)
        K = numeric(archive["intrinsic"], (3, 3), "intrinsic", path)
    images = npz_array_shape(path, "images")
    if len(images) != 4 or images[3] != 3:
        raise UpstreamFormatError(f"{path}: images has shape {images}, expected (N, h, w, 3)")
    if c2w.shape[0] == 0:
        raise UpstreamFormatError(f"{path}: cam_c2w holds no frame")
    if not np.allclose(c2w[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise UpstreamFormatError(f"{path}: cam_c2w rows 4 are not (0, 0, 0, 1)")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise UpstreamFormatError(f"{path}: intrinsic is not a pinhole K")
    c2w = c2w.copy()
    c2w[:, :3, :3] = clean_rotations(c2w[:, :3, :3], "cam_c2w", path)
    return MegasamResult(cam_c2w=c2w, intrinsic=K, frame_size=(images[1], images[2]), path=path)


def megasam_frame_size(video_size: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """``((h1, w1), (h, w))``: MegaSaM's resized size of input frames of ``(height, width)`` and its
    cropped size (the size of its ``images``)."""
    H, W = video_size
    factor = math.sqrt(MEGASAM_AREA / (H * W))
    h1, w1 = int(H * factor), int(W * factor)
    return (h1, w1), (h1 - h1 % MEGASAM_CROP, w1 - w1 % MEGASAM_CROP)


def megasam_intrinsics(result: MegasamResult, video_size: tuple[int, int]) -> np.ndarray:
    """The K ``(3, 3)`` of the video's ``(height, width)`` frames from the result's ``intrinsic``;
    `UpstreamFormatError` when the result's frames are not MegaSaM's frames of such a video."""
    (h1, w1), cropped = megasam_frame_size(video_size)
    if cropped != result.frame_size:
        raise UpstreamFormatError(
            f"{result.path}: MegaSaM frames of {result.frame_size[1]}x{result.frame_size[0]} are not "
            f"those of a {video_size[1]}x{video_size[0]} video ({cropped[1]}x{cropped[0]}): was MegaSaM "
            "run on frames of another size?"
        )
    K = result.intrinsic.copy()
    K[0, :] *= video_size[1] / w1
    K[1, :] *= video_size[0] / h1
    K[2] = (0.0, 0.0, 1.0)
    return K


def check_megasam_frames(result: MegasamResult, num_frames: int) -> None:
    """`UpstreamFormatError` unless the result has a pose for each of the video's ``num_frames``."""
    if result.num_frames == num_frames:
        return
    if result.num_frames == MEGASAM_MAX_FRAMES < num_frames:
        raise UpstreamFormatError(
            f"{result.path}: MegaSaM keeps the poses of its first {MEGASAM_MAX_FRAMES} frames and the video "
            f"has {num_frames}: run it on parts of at most {MEGASAM_MAX_FRAMES} frames"
        )
    raise UpstreamFormatError(
        f"{result.path}: {result.num_frames} camera poses for a video of {num_frames} decoded frames "
        "(MegaSaM must get every decoded frame, in order)"
    )
