"""A MANO-compatible kinematic hand skeleton: rest bone offsets plus the pose priors the IK uses.

The skeleton is MANO's kinematic tree (`handvla.hands.joints.MANO_PARENTS`) with the 5 fingertips hung
rigidly from each finger's last joint. Offsets are in MANO's canonical (right-hand, rest) frame:
``offset_j = R_parent_globalᵀ (J_j - J_parent)`` where ``R_parent_global`` is the global orientation
composed with the ``hand_pose`` rotations down to the parent. MANO regresses the 16 kinematic joints
from the shaped template before pose correctives, so these offsets are exactly constant for one hand
(checked on the official example to float round-off); fingertips are skinned vertices and vary by up to
about a millimetre.

Left hands are handled as everywhere in handvla (`handvla.hands.mano`): keypoints are mirrored in x to
a right hand, whose stored global orientation is ``M R M`` (``M = diag(-1, 1, 1)``); ``hand_pose`` is the
same for both sides.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from handvla.hands.joints import (
    MANO_PARENTS,
    MANO_TIP_PARENTS,
    NUM_HAND_POSE_JOINTS,
    mano_ext_to_openpose,
    openpose_to_mano_ext,
)
from handvla.hands.mano_file import ManoModel
from handvla.hands.rotation_fit import chordal_mean, principal_rotation_axis
from handvla.hands.sides import Side, check_side, mirror_points, mirror_rotations

NUM_OFFSETS = 20  # 15 kinematic joints + 5 fingertips
HingeCenter = Literal["mean", "identity"]


def to_right_hand(
    joints: np.ndarray | None, global_orient: np.ndarray | None, side: Side
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Left-hand quantities as the mirrored right hand VITRA models: joints ``(..., 21, 3)`` x-negated,
    global orientations ``(..., 3, 3)`` conjugated ``M R M``; right hands unchanged (float64 copies)."""
    left = check_side(side) == "left"
    if joints is not None:
        joints = mirror_points(joints) if left else np.array(joints, dtype=np.float64)
    if global_orient is not None:
        global_orient = mirror_rotations(global_orient) if left else np.array(global_orient, dtype=np.float64)
    return joints, global_orient


def global_rotations(global_orient: np.ndarray, hand_pose: np.ndarray) -> np.ndarray:
    """Global rotation of each MANO joint: ``(N, 3, 3)``, ``(N, 15, 3, 3)`` -> ``(N, 16, 3, 3)``."""
    global_orient = np.asarray(global_orient, dtype=np.float64)
    hand_pose = np.asarray(hand_pose, dtype=np.float64)
    out = np.empty((*global_orient.shape[:-2], 16, 3, 3))
    out[..., 0, :, :] = global_orient
    for j in range(1, 16):
        out[..., j, :, :] = out[..., MANO_PARENTS[j], :, :] @ hand_pose[..., j - 1, :, :]
    return out


def bone_offsets(
    joints: np.ndarray, global_orient: np.ndarray, hand_pose: np.ndarray, side: Side = "right"
) -> np.ndarray:
    """Per-frame rest offsets ``(T, 20, 3)`` (metres) implied by annotated hands.

    Args:
        joints: ``(T, 21, 3)`` joints in OpenPose order (any frame, e.g. camera space).
        global_orient: ``(T, 3, 3)`` MANO global orientation in the same frame (VITRA's stored one).
        hand_pose: ``(T, 15, 3, 3)`` local joint rotations.
        side: ``'left'`` mirrors to the right model first (`to_right_hand`).

    Returns:
        Rows 0..14: ``R_parent_globalᵀ (J_j - J_parent)`` for MANO joints 1..15; rows 15..19: the same
        for the fingertips (thumb, index, middle, ring, pinky) from their parent joints.
    """
    joints, global_orient = to_right_hand(joints, global_orient, side)
    ext = openpose_to_mano_ext(joints)
    rot = global_rotations(global_orient, hand_pose)
    parents = [*MANO_PARENTS[1:], *MANO_TIP_PARENTS]
    children = list(range(1, 21))
    delta = ext[..., children, :] - ext[..., parents, :]
    return np.einsum("...kji,...kj->...ki", rot[..., parents, :, :], delta)


@dataclass(frozen=True, eq=False)
class HandSkeleton:
    """Rest bone offsets of one hand and the pose priors of the IK (MANO canonical frame, metres).

    Attributes:
        offsets: ``(20, 3)``: rows 0..14 the offset of MANO joint ``j = row + 1`` from its parent in the
            parent's rest frame; rows 15..19 the fingertips (thumb, index, middle, ring, pinky) from
            `MANO_TIP_PARENTS`.
        mean_pose: ``(15, 3, 3)`` prior local rotations (identity = flat hand).
        hinge_axes: ``(15, 3)`` unit hinge axis of each joint, in the joint's frame after
            ``hinge_center``, or None when not calibrated.
        hinge_center: ``(15, 3, 3)`` the rotation each hinge turns from (the mean pose or identity).
    """

    offsets: np.ndarray
    mean_pose: np.ndarray
    hinge_axes: np.ndarray | None = None
    hinge_center: np.ndarray | None = None

    def __post_init__(self) -> None:
        if np.shape(self.offsets) != (NUM_OFFSETS, 3):
            raise ValueError(f"offsets must be (20, 3), got {np.shape(self.offsets)}")
        if np.shape(self.mean_pose) != (NUM_HAND_POSE_JOINTS, 3, 3):
            raise ValueError(f"mean_pose must be (15, 3, 3), got {np.shape(self.mean_pose)}")
        if self.hinge_axes is not None and np.shape(self.hinge_axes) != (NUM_HAND_POSE_JOINTS, 3):
            raise ValueError(f"hinge_axes must be (15, 3), got {np.shape(self.hinge_axes)}")

    @classmethod
    def from_mano(
        cls, model: ManoModel, betas: np.ndarray | None = None, mean_pose: np.ndarray | None = None
    ) -> HandSkeleton:
        """The skeleton of a MANO model at ``betas (10,)`` (zeros when omitted).

        Rest offsets are differences of the regressed rest joints (and of the rest fingertip vertices).
        The prior is ``mean_pose (15, 3, 3)`` when given, else the flat hand (identity), which makes the
        IK's "mean" prior the minimal swing; no hinge axes.
        """
        rest = model.rest_joints(betas)
        tips = model.rest_tips(betas)
        offsets = np.concatenate(
            [rest[1:] - rest[list(MANO_PARENTS[1:])], tips - rest[list(MANO_TIP_PARENTS)]], axis=0
        )
        if mean_pose is None:
            mean_pose = np.broadcast_to(np.eye(3), (NUM_HAND_POSE_JOINTS, 3, 3)).copy()
        return cls(offsets=offsets, mean_pose=np.asarray(mean_pose, dtype=np.float64))

    @classmethod
    def calibrate(
        cls,
        joints: np.ndarray,
        global_orient: np.ndarray,
        hand_pose: np.ndarray,
        side: Side = "right",
        valid: np.ndarray | None = None,
        hinge_center: HingeCenter = "mean",
    ) -> HandSkeleton:
        """Learn offsets and priors from annotated frames of one hand.

        Args:
            joints: ``(T, 21, 3)`` OpenPose-order joints (metres; float32 is fine, float64 is used).
            global_orient: ``(T, 3, 3)`` global orientation in the joints' frame.
            hand_pose: ``(T, 15, 3, 3)`` local joint rotations.
            side: the hand's side (VITRA convention, see the module docstring).
            valid: ``(T,)`` bool, frames to use (all when omitted).
            hinge_center: hinge axes are fitted to ``meanᵀ R_t`` (``'mean'``) or to ``R_t``
                (``'identity'``).

        Offsets are per-frame `bone_offsets` averaged; ``mean_pose`` is the chordal mean of
        ``hand_pose``; ``hinge_axes`` come from `principal_rotation_axis`.
        """
        hand_pose = np.asarray(hand_pose, dtype=np.float64)
        if valid is not None:
            valid = np.asarray(valid, dtype=bool)
            joints, global_orient, hand_pose = joints[valid], global_orient[valid], hand_pose[valid]
        if len(hand_pose) == 0:
            raise ValueError("no frames to calibrate the hand skeleton on")
        offsets = bone_offsets(joints, global_orient, hand_pose, side).mean(axis=0)
        mean_pose = chordal_mean(hand_pose, axis=0)
        center = mean_pose if hinge_center == "mean" else np.broadcast_to(np.eye(3), mean_pose.shape).copy()
        axes = principal_rotation_axis(hand_pose, center=center)
        return cls(offsets=offsets, mean_pose=mean_pose, hinge_axes=axes, hinge_center=center)

    def with_priors(
        self,
        mean_pose: np.ndarray | None = None,
        hinge_axes: np.ndarray | None = None,
        hinge_center: np.ndarray | None = None,
    ) -> HandSkeleton:
        """A copy with other priors (fields left as None keep their values)."""
        return replace(
            self,
            mean_pose=self.mean_pose if mean_pose is None else np.asarray(mean_pose, dtype=np.float64),
            hinge_axes=self.hinge_axes if hinge_axes is None else np.asarray(hinge_axes, dtype=np.float64),
            hinge_center=self.hinge_center
            if hinge_center is None
            else np.asarray(hinge_center, dtype=np.float64),
        )

    def forward(
        self,
        global_orient: np.ndarray,
        hand_pose: np.ndarray,
        wrist: np.ndarray,
        side: Side = "right",
    ) -> np.ndarray:
        """Rigid forward kinematics: ``global_orient (N, 3, 3)``, ``hand_pose (N, 15, 3, 3)``,
        ``wrist (N, 3)`` -> joints ``(N, 21, 3)`` in OpenPose order (metres), in VITRA's convention
        (left: the right hand with identity orientation mirrored in x, then rotated by
        ``global_orient`` about the wrist)."""
        check_side(side)
        hand_pose = np.asarray(hand_pose, dtype=np.float64)
        rot = global_rotations(np.broadcast_to(np.eye(3), (*hand_pose.shape[:-3], 3, 3)), hand_pose)
        ext = np.zeros((*hand_pose.shape[:-3], 21, 3))
        for j in range(1, 16):
            p = MANO_PARENTS[j]
            ext[..., j, :] = ext[..., p, :] + rot[..., p, :, :] @ self.offsets[j - 1]
        for k, p in enumerate(MANO_TIP_PARENTS):
            ext[..., 16 + k, :] = ext[..., p, :] + rot[..., p, :, :] @ self.offsets[15 + k]
        if side == "left":
            ext[..., 0] *= -1.0
        out = np.einsum("...ij,...kj->...ki", np.asarray(global_orient, dtype=np.float64), ext)
        return mano_ext_to_openpose(out + np.asarray(wrist, dtype=np.float64)[..., None, :])
