"""The built-in estimators of the motion-labeling stages (`handvla.perception.estimators` builds them
by name): adapters from this package's estimators and the upstream tools' result files to the
stage Protocols of `handvla.perception.protocols`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from handvla.geometry import UnifiedCamera
from handvla.hands.mano_file import ManoModel
from handvla.perception.hand_tracks import PROPOSE_EVERY
from handvla.perception.protocols import (
    CameraMotionResult,
    CameraPoses,
    ClipContext,
    HandDetections,
    HandObservation,
    IntrinsicsEstimator,
    IntrinsicsResult,
    ManoHands,
)
from handvla.perception.search_config import HandSearchConfig


class UserIntrinsics:
    """`IntrinsicsEstimator` of the user's K / Ego4D calibration / FoV, None without them
    (`handvla.perception.intrinsics.intrinsics_for_video`)."""

    def __init__(self, intrinsics: str | Path | np.ndarray | UnifiedCamera | None, fov_deg: float | None):
        self.intrinsics, self.fov_deg = intrinsics, fov_deg

    def __call__(self, image_size: tuple[int, int], context: ClipContext) -> IntrinsicsResult | None:
        from handvla.perception.intrinsics import intrinsics_for_video

        return intrinsics_for_video(image_size, self.intrinsics, self.fov_deg)


class VideoIntrinsics:
    """`IntrinsicsEstimator` of one camera for the video's decoded frames (an upstream tool's), scaled
    to the working size; a camera with ``xi`` undistorts as an Ego4D calibration does."""

    def __init__(self, load: Callable[[tuple[int, int]], np.ndarray | UnifiedCamera], source: str):
        self.load, self.source = load, source
        self._camera: np.ndarray | UnifiedCamera | None = None

    def __call__(self, image_size: tuple[int, int], context: ClipContext) -> IntrinsicsResult | None:
        from handvla.perception.intrinsics import intrinsics_for_video

        if self._camera is None:
            self._camera = self.load(context.video_size)
        result = intrinsics_for_video(image_size, self._camera, calibration_size=context.video_size)
        return IntrinsicsResult(K=result.K, source=self.source, undistort=result.undistort)


class FlowMotion:
    """`CameraMotionEstimator`: `handvla.perception.camera_motion.FlowCameraMotion` (its default threshold
    unless one is given)."""

    def __init__(self, threshold: float | None):
        from handvla.perception.camera_motion import FlowCameraMotion

        self.estimator = FlowCameraMotion() if threshold is None else FlowCameraMotion(threshold)

    def __call__(
        self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None
    ) -> CameraMotionResult:
        return self.estimator(frames, masks)


class ColmapClipPoses:
    """`CameraPoseEstimator`: `handvla.perception.colmap_poses.ColmapPoses` on moving clips."""

    follows_motion = True

    def __init__(self, stride: int | None):
        from handvla.perception.colmap_poses import ColmapPoses

        self.estimator = ColmapPoses(stride=stride)

    def __call__(
        self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None], K: np.ndarray | None,
        context: ClipContext,
    ) -> CameraPoses:  # fmt: skip
        return self.estimator(frames, masks, K, context.fps)


class MegasamClipPoses:
    """`CameraPoseEstimator` of a MegaSaM result (`handvla.perception.importers.megasam`) on every clip:
    the clip's world→camera poses re-based on its first camera. Unless declared metric, the poses are in
    MegaSaM's units and come with scene points triangulated from KLT tracks with those poses and the
    clip's K, so that the pipeline's hand-depth scale (`handvla.perception.scale`) makes them metric
    (MegaSaM's ``depths`` are its prior, never used for scale)."""

    follows_motion = False

    def __init__(self, path: Path, metric: bool):
        self.path, self.metric = path, metric
        self._extrinsics: np.ndarray | None = None

    def __call__(
        self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None], K: np.ndarray | None,
        context: ClipContext,
    ) -> CameraPoses:  # fmt: skip
        from handvla.perception.importers.megasam import check_megasam_frames, read_megasam

        if self._extrinsics is None:
            result = read_megasam(self.path)
            check_megasam_frames(result, context.num_video_frames)
            self._extrinsics = result.extrinsics()
        T = len(frames)
        ext = self._extrinsics[context.start : context.start + T]
        ext = ext @ np.linalg.inv(ext[0])
        ext[:, 3] = (0.0, 0.0, 0.0, 1.0)
        points = np.zeros((0, 3))
        if not self.metric and K is not None:
            points = triangulated_points(frames, masks, ext, K)
        return CameraPoses(
            extrinsics=ext, registered=np.ones(T, dtype=bool), metric=self.metric, points_world=points,
            info={"megasam_points": float(len(points))},
        )  # fmt: skip


def triangulated_points(
    frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None], extrinsics: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Scene points ``(P, 3)`` in the units of ``extrinsics`` ``(T, 4, 4)``: KLT tracks outside the hand
    masks (`handvla.perception.klt_tracks`) triangulated with the given poses and ``K``."""
    from handvla.perception.klt_tracks import track_features
    from handvla.perception.track_registration import triangulate_tracks

    tracks = track_features(frames, masks)
    observations: dict[int, list[tuple[int, np.ndarray]]] = {}
    for t, (ids, xy) in enumerate(zip(tracks.ids, tracks.xy, strict=True)):
        for i, p in zip(ids.tolist(), xy, strict=True):
            observations.setdefault(i, []).append((t, p))
    return triangulate_tracks(observations, extrinsics, K)


class MediaPipeClipHands:
    """`HandEstimator`: `handvla.perception.mediapipe_hands.MediaPipeHands` (VIDEO mode); with
    ``births`` (``mediapipe+handtrack``) its proposal step runs every ``every``-th frame and past each
    track's ends, and the follower falls back on ``births.read_window`` where the landmarker finds no hand
    in a crop."""

    def __init__(
        self,
        model: str | Path | None,
        confidence: float,
        births: HandtrackBirths | None = None,
        every: int = PROPOSE_EVERY,
    ):
        self.model, self.confidence, self.births, self.every = model, confidence, births, every

    def __call__(self, frames: Sequence[np.ndarray], context: ClipContext) -> HandDetections:
        from handvla.perception.mediapipe_hands import MediaPipeHands

        reread = self.births.read_window if self.births is not None else None
        hands = MediaPipeHands(
            self.model, self.confidence, propose=self.births, propose_every=self.every, reread=reread
        )
        return hands(frames, context.fps)


class HandtrackBirths:
    """The proposal step of the video path (`handvla.perception.hand_tracks.add_births`): the boxes of
    the second detector (`handvla.perception.handtrack`, with ``config.handtrack``) that hold no hand of
    the frame become crops (`handvla.perception.handtrack.handtrack_crops`: ``handtrack_crop`` times the
    box, one per turn), and so do the forearms of the people (with ``config.body``, off in
    `PROPOSAL_SEARCH`, the video path's config, unless ``?body=on``, and with ``config.movenet``, off
    unless ``?movenet=on``: `handvla.perception.hand_search.find_bodies`, then
    `handvla.perception.body_hands.forearm_crops`, beyond each wrist no hand holds); the crops
    are read by the landmark network and accepted by the single-image search's rules for its crops
    (settled, not a known hand nor a piece of one, the mirrored crop agreeing on the side, at least
    ``min_hand_px``), all thresholds those of ``config``. The models are opened on the first call
    (`handvla.perception.mediapipe_hands.HandModelError` when one is missing)."""

    def __init__(self, config: HandSearchConfig, model: str | Path | None = None):
        self.config, self.model = config, model
        self._net: Any = None
        self._body: Any = None

    def __call__(self, image: np.ndarray, hands: Sequence[HandObservation]) -> list[HandObservation]:
        from handvla.perception.body_hands import forearm_crops
        from handvla.perception.hand_search import find_bodies
        from handvla.perception.handtrack import handtrack_crops

        config, net = self.config, self._open()
        known = list(hands)
        crops = handtrack_crops(image, known, config) if config.handtrack else []
        crops += forearm_crops(find_bodies(image, config, self._body), known, config)
        return self._read(net, image, crops, known)

    def read_window(self, image: np.ndarray, window: np.ndarray) -> list[HandObservation]:
        """The hands the landmark network settles on in the square ``window = (x0, y0, x1, y1)`` of
        ``image``, read upright and at each of ``handtrack_turns``, by the same rules: the follower's
        fallback when the landmarker finds no hand in its crop (`MediaPipeHands`' ``reread``)."""
        from handvla.perception.landmark_net import Crop

        centre = (float(window[0] + window[2]) / 2.0, float(window[1] + window[3]) / 2.0)
        side = float(max(window[2] - window[0], window[3] - window[1]))
        turns = sorted({0.0, *self.config.handtrack_turns})
        return self._read(self._open(), image, [Crop(centre, side, float(np.radians(a))) for a in turns], [])

    def _open(self) -> Any:
        """The landmark network (and the detector and the body pose it needs), opened once."""
        from handvla.perception.body_pose import BodyNet
        from handvla.perception.handtrack import shared_detector
        from handvla.perception.landmark_net import LandmarkNet

        if self._net is None:
            if self.config.handtrack:
                shared_detector(self.config.handtrack_score).graph  # noqa: B018 - fail early without it
            self._body = BodyNet() if self.config.body else None
            self._net = LandmarkNet(self.model)
        return self._net

    def _read(self, net: Any, image: np.ndarray, crops: list, known: list[HandObservation]) -> list:
        from handvla.perception.hand_search import large_enough, read_crops

        return large_enough(read_crops(net, image, crops, known, self.config), self.config) if crops else []


class HaworClipHands:
    """`HandEstimator` of a HaWoR output directory (`handvla.perception.importers.hawor`): the clip's
    frames of both hands as MANO (camera space, VITRA storage), and their joints projected with the
    camera they are in as 2D keypoints for the hand masks.

    ``intrinsics`` (set by `build_estimators`: the video's intrinsics stage) gives the video's K when
    it has one before the hands stage; a HaWoR run made at another focal is then re-placed for that K
    (`handvla.perception.importers.hawor.refocus_hands`). Without it the hands stay in HaWoR's camera.
    ``notes`` collects what the import changed or could not do, for the manifest."""

    def __init__(self, directory: Path, model: ManoModel, infilled: bool):
        self.directory, self.model, self.infilled = directory, model, infilled
        self.intrinsics: IntrinsicsEstimator | None = None
        self.notes: list[str] = []
        self._hands: dict[str, ManoHands] | None = None
        self._K = np.eye(3)  # the camera of the hands, px of the video's frames

    def __call__(self, frames: Sequence[np.ndarray], context: ClipContext) -> HandDetections:
        h, w = frames[0].shape[:2]
        H, W = context.video_size
        if self._hands is None:
            self._load((h, w), context)
        assert self._hands is not None
        f = self._K[[0, 1], [0, 1]] * (w / W, h / H)
        c = self._K[:2, 2] * (w / W, h / H)
        span = slice(context.start, context.start + len(frames))
        clip = {side: _slice_hands(hands, span) for side, hands in self._hands.items()}
        per_frame: list[dict[str, HandObservation]] = [{} for _ in frames]
        for side, hands in clip.items():
            for t in np.flatnonzero(hands.valid):
                joints = hands.joints[t]
                if np.any(joints[:, 2] <= 1e-6):
                    continue
                uv = joints[:, :2] / joints[:, 2:] * f + c
                per_frame[t][side] = HandObservation(
                    side=side, score=1.0, keypoints_2d=uv,
                    keypoints_z=(joints[:, 2] - joints[0, 2]) * f[0] / (w * joints[0, 2]),
                    world=joints - joints.mean(axis=0),
                )  # fmt: skip
        return HandDetections(frames=per_frame, image_size=(h, w), mano=clip)

    def _load(self, image_size: tuple[int, int], context: ClipContext) -> None:
        """Read the HaWoR output once for the whole video, in the video's K when it is known."""
        from handvla.geometry import scale_intrinsics
        from handvla.perception.importers.hawor import load_hawor_hands

        known = self.intrinsics(image_size, context) if self.intrinsics is not None else None
        K = None
        if known is not None:
            (h, w), (H, W) = image_size, context.video_size
            K = scale_intrinsics(known.K, W / w, H / h)
        result = load_hawor_hands(
            self.directory, self.model, context.num_video_frames, context.fps, context.video_size,
            self.infilled, K,
        )  # fmt: skip
        self._hands, self._K = result.hands, result.K
        self.notes.extend(result.notes)
        if K is None:
            self.notes.append(
                f"HaWoR hands kept in HaWoR's camera (focal {result.focal:.1f} px): no K was given before "
                "the hands stage, so they are not re-placed for the video's K"
            )


def _slice_hands(hands: ManoHands, span: slice) -> ManoHands:
    return ManoHands(
        global_orient=hands.global_orient[span], hand_pose=hands.hand_pose[span], betas=hands.betas[span],
        wrist=hands.wrist[span], rest_wrist=hands.rest_wrist[span], joints=hands.joints[span],
        valid=hands.valid[span],
    )  # fmt: skip
