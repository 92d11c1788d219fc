"""Perception for motion labeling: one small Protocol per estimator (`protocols`) and CPU
implementations: camera motion (`camera_motion`), intrinsics (`intrinsics`), camera poses
(`colmap_poses` on `klt_tracks`, with `track_registration`), hands (`mediapipe_hands`, `hand3d`,
`masks`) and metric scale (`scale`); importers of upstream GPU results (`importers`: HaWoR, MegaSaM,
MoGe-2, DroidCalib) and the registry building every stage's estimator by name (`estimators`)."""

from handvla.perception.protocols import (
    CameraMotionEstimator,
    CameraMotionResult,
    CameraPoseEstimator,
    CameraPoses,
    ClipContext,
    HandDetections,
    HandEstimator,
    HandObservation,
    IntrinsicsEstimator,
    IntrinsicsResult,
    ManoHands,
    MetricScaleEstimator,
)

__all__ = [
    "CameraMotionEstimator",
    "CameraMotionResult",
    "CameraPoseEstimator",
    "CameraPoses",
    "ClipContext",
    "HandDetections",
    "HandEstimator",
    "HandObservation",
    "IntrinsicsEstimator",
    "IntrinsicsResult",
    "ManoHands",
    "MetricScaleEstimator",
]
