"""Integrate predicted human action chunks into absolute hand poses (official ``recon_traj``, "step").

A hand's 51-d state is ``[t (3), R as 'xyz' Euler (3), 15 finger joints as 'xyz' Euler (45)]`` and
each 51-d action row is ``[Δt (3), ΔR as 'xyz' Euler (3), absolute finger Euler (45)]`` (see
`handvla.actions.layout`). Starting from the state (pose 0), for k = 1..T::

    t_k = t_{k-1} + Δt_k
    R_k = R(ΔR_k) · R_{k-1}        (left-multiplied, camera frame)
    fingers_k = the predicted absolute Euler angles of row k

giving ``T + 1`` poses per hand (17 for a 16-step chunk), all in the observation camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handvla.actions.layout import (
    HAND_DIM,
    HUMAN_ACTION_DIM,
    HUMAN_STATE_DIM,
    HUMAN_STATE_HAND_DIM,
    NUM_FINGER_JOINTS,
    SIDES,
)
from handvla.geometry import euler_xyz_to_matrix, matrix_to_euler_xyz


@dataclass(frozen=True)
class HandTrajectory:
    """Absolute poses of one hand: ``transl (..., P, 3)`` m, ``rot (..., P, 3, 3)`` wrist orientation,
    ``finger_euler (..., P, 45)`` rad; ``P = T + 1`` (pose 0 is the starting state)."""

    transl: np.ndarray
    rot: np.ndarray
    finger_euler: np.ndarray

    @property
    def hand_pose(self) -> np.ndarray:
        """Finger joint rotations ``(..., P, 15, 3, 3)`` (MANO ``hand_pose``)."""
        shape = self.finger_euler.shape[:-1]
        return euler_xyz_to_matrix(self.finger_euler.reshape(*shape, NUM_FINGER_JOINTS, 3))

    def as_vectors(self) -> np.ndarray:
        """Poses as 51-d state vectors ``(..., P, 51)`` (wrist rotation as 'xyz' Euler)."""
        return np.concatenate([self.transl, matrix_to_euler_xyz(self.rot), self.finger_euler], axis=-1)


def integrate_hand(state: np.ndarray, actions: np.ndarray) -> HandTrajectory:
    """One hand: state ``(..., 51)`` and step actions ``(..., T, 51)`` -> ``T + 1`` absolute poses.

    Leading dims broadcast (e.g. a state ``(51,)`` with ``K`` sampled chunks ``(K, T, 51)``).
    """
    state = np.asarray(state, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if state.shape[-1] != HAND_DIM or actions.ndim < 2 or actions.shape[-1] != HAND_DIM:
        raise ValueError(
            f"expected a state (..., {HAND_DIM}) and actions (..., T, {HAND_DIM}), "
            f"got {state.shape} and {actions.shape}"
        )
    if not (np.all(np.isfinite(state)) and np.all(np.isfinite(actions))):
        raise ValueError("state or actions hold non-finite values")
    lead = np.broadcast_shapes(state.shape[:-1], actions.shape[:-2])
    steps = actions.shape[-2]
    state = np.broadcast_to(state, (*lead, HAND_DIM))
    actions = np.broadcast_to(actions, (*lead, steps, HAND_DIM))
    transl = np.concatenate(
        [state[..., None, 0:3], state[..., None, 0:3] + np.cumsum(actions[..., 0:3], -2)], -2
    )
    d_rot = euler_xyz_to_matrix(actions[..., 3:6])  # (..., T, 3, 3)
    rot = np.empty((*lead, steps + 1, 3, 3))
    rot[..., 0, :, :] = euler_xyz_to_matrix(state[..., 3:6])
    for k in range(steps):
        rot[..., k + 1, :, :] = d_rot[..., k, :, :] @ rot[..., k, :, :]
    fingers = np.concatenate([state[..., None, 6:HAND_DIM], actions[..., 6:HAND_DIM]], axis=-2)
    return HandTrajectory(transl=transl, rot=rot, finger_euler=fingers)


def hand_states_from_human_state(state: np.ndarray) -> dict[str, np.ndarray]:
    """The 51-d state of each hand of a 122-d human state (β dropped) or a 102-d one."""
    state = np.asarray(state, dtype=np.float64)
    if state.shape[-1] == HUMAN_STATE_DIM:
        width = HUMAN_STATE_HAND_DIM
    elif state.shape[-1] == HUMAN_ACTION_DIM:
        width = HAND_DIM
    else:
        raise ValueError(
            f"a human state has {HUMAN_STATE_DIM} (or {HUMAN_ACTION_DIM}) dims, got {state.shape}"
        )
    return {side: state[..., i * width : i * width + HAND_DIM] for i, side in enumerate(SIDES)}


def integrate_chunks(
    actions: np.ndarray, state: np.ndarray, hand_mask: np.ndarray | None = None
) -> dict[str, HandTrajectory]:
    """Human chunks ``(..., T, 102)`` (un-normalised) + the 122-d (or 102-d) starting state -> the
    absolute poses of each active hand (``hand_mask`` ``(2,)``, both when omitted), keyed by side."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim < 2 or actions.shape[-1] != HUMAN_ACTION_DIM:
        raise ValueError(f"human action chunks must be (..., T, {HUMAN_ACTION_DIM}), got {actions.shape}")
    states = hand_states_from_human_state(state)
    mask = np.ones(2, dtype=bool) if hand_mask is None else np.asarray(hand_mask, dtype=bool).reshape(2)
    return {
        side: integrate_hand(states[side], actions[..., i * HAND_DIM : (i + 1) * HAND_DIM])
        for i, side in enumerate(SIDES)
        if mask[i]
    }
