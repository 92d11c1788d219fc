"""Training-time augmentation of a human sample (official spec §3.7, §3.4 step 8): a
trajectory-aware virtual camera (with flip), colour jitter, and random state dropout."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from handvla.data.color import color_jitter
from handvla.data.human_sample import HumanSample, human_sample
from handvla.data.label_transform import transform_sample_labels
from handvla.data.virtual_camera import (
    VirtualCameraConfig,
    palm_trajectory,
    sample_virtual_camera,
    warp_image,
)
from handvla.episodes.records import Episode
from handvla.geometry import fov_from_intrinsics


@dataclass(frozen=True)
class AugmentConfig:
    """Probabilities of the official pipeline and the virtual-camera parameters."""

    camera: VirtualCameraConfig = field(default_factory=VirtualCameraConfig)
    color_prob: float = 0.8
    state_mask_prob: float = 0.1


def augment_sample(
    sample: HumanSample,
    trajectory_cam: np.ndarray,
    rng: np.random.Generator,
    config: AugmentConfig = AugmentConfig(),
) -> HumanSample:
    """``sample`` seen through a random virtual camera that keeps ``trajectory_cam`` ``(N, 3)`` (the
    main hand's future palm positions in the observation camera) in view; labels, intrinsics, FoV,
    instruction (on flips) and image follow. Without an image only the labels are transformed
    (the image size is then ``2cy x 2cx``)."""
    if sample.image is not None:
        image_size = sample.image.shape[:2]
    else:
        image_size = (round(2 * sample.intrinsics[1, 2]), round(2 * sample.intrinsics[0, 2]))
    camera = sample_virtual_camera(sample.intrinsics, image_size, trajectory_cam, rng, config.camera)
    out = transform_sample_labels(sample, camera.R_final, camera.flipped)
    image = None
    if sample.image is not None:
        image = warp_image(sample.image, sample.intrinsics, camera)
        if rng.uniform() < config.color_prob:
            image = color_jitter(image, out.instruction, rng)
    state, state_mask = out.current_state, out.current_state_mask
    if rng.uniform() < config.state_mask_prob:
        state, state_mask = np.zeros_like(state), np.zeros_like(state_mask)
    return replace(
        out,
        image=image,
        intrinsics=camera.K,
        fov=fov_from_intrinsics(camera.K).astype(np.float32),
        current_state=state,
        current_state_mask=state_mask,
    )


def training_sample(
    episode: Episode,
    frame: int,
    rng: np.random.Generator,
    augment: AugmentConfig | None = None,
    image: np.ndarray | None = None,
) -> HumanSample:
    """The sample of ``frame`` of ``episode``, augmented when ``augment`` is given (the trajectory
    kept in view is the main hand's palm from ``frame`` to the episode end)."""
    sample = human_sample(episode, frame, rng, image=image)
    if augment is None:
        return sample
    trajectory = palm_trajectory(episode.main_hand.joints_worldspace[frame:], episode.extrinsics[frame])
    return augment_sample(sample, trajectory, rng, augment)
