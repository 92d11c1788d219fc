"""Result records and one small `Protocol` per estimator of the motion-labeling pipeline.

Conventions: images are RGB uint8 ``(H, W, 3)``; pixels follow OpenCV (x right, y down, centre of the
top-left pixel at (0, 0)); camera frames are OpenCV's (x right, y down, z forward); extrinsics are
world→camera ``(4, 4)``; distances are metres unless stated otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np

Side = Literal["left", "right"]


@dataclass(frozen=True)
class HandObservation:
    """One hand detected in one frame.

    Attributes:
        side: handedness of the subject's hand (non-mirrored video).
        score: detection confidence in [0, 1].
        keypoints_2d: ``(21, 2)`` pixels, OpenPose order.
        keypoints_z: ``(21,)`` relative depth (wrist origin, in the units of the normalised x).
        world: ``(21, 3)`` metric landmarks about the hand's centre (MediaPipe's, NOT camera oriented).
    """

    side: Side
    score: float
    keypoints_2d: np.ndarray
    keypoints_z: np.ndarray
    world: np.ndarray


@dataclass(frozen=True)
class HandDetections:
    """Per-frame hand observations over a video (``frames[t]`` holds at most one hand per side)."""

    frames: list[dict[str, HandObservation]]
    image_size: tuple[int, int]  # (height, width)

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    def count(self, side: Side) -> int:
        """Number of frames where ``side`` was detected."""
        return sum(side in f for f in self.frames)


@dataclass(frozen=True)
class CameraMotionResult:
    """Static-vs-moving decision from background optical flow.

    ``score`` is the ``percentile``-th percentile over frame pairs of the median background
    displacement, as a fraction of the image width per frame; the camera is moving when
    ``score > threshold``.
    """

    moving: bool
    score: float
    threshold: float
    per_pair: np.ndarray  # (T-1,) median background flow per pair, fraction of the width


@dataclass(frozen=True)
class IntrinsicsResult:
    """Pinhole intrinsics of the frames the pipeline works on (after any undistortion)."""

    K: np.ndarray  # (3, 3)
    source: str  # "user", "fov", "ego4d", "colmap", "default-fov"
    undistort: tuple[np.ndarray, np.ndarray] | None = None  # cv2.remap maps, or None


@dataclass(frozen=True)
class CameraPoses:
    """World→camera extrinsics for every frame (the world is the first frame's camera)."""

    extrinsics: np.ndarray  # (T, 4, 4) float64
    registered: np.ndarray  # (T,) bool: estimated (True) vs interpolated/extrapolated (False)
    focal: float | None = None  # self-calibrated focal (pixels), when estimated
    metric: bool = False  # True once the translation is in metres
    points_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (P, 3) sparse points
    info: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class CameraMotionEstimator(Protocol):
    """Decides whether the camera moves."""

    def __call__(
        self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None
    ) -> CameraMotionResult: ...


@runtime_checkable
class IntrinsicsEstimator(Protocol):
    """Gives the pinhole K of frames of ``image_size`` ``(height, width)``."""

    def __call__(self, image_size: tuple[int, int]) -> IntrinsicsResult: ...


@runtime_checkable
class CameraPoseEstimator(Protocol):
    """Estimates world→camera extrinsics (up to scale) for every frame; may refine the focal."""

    def __call__(
        self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None], K: np.ndarray | None
    ) -> CameraPoses: ...


@runtime_checkable
class HandEstimator(Protocol):
    """Detects and tracks hands over a video's frames."""

    def __call__(self, frames: Sequence[np.ndarray], fps: float) -> HandDetections: ...


@runtime_checkable
class MetricScaleEstimator(Protocol):
    """Metres per SfM unit, from metric camera-space hand joints and the SfM reconstruction."""

    def __call__(
        self,
        poses: CameraPoses,
        joints_cam: dict[str, np.ndarray],
        kept: dict[str, np.ndarray],
        K: np.ndarray,
    ) -> float | None: ...
