"""Padding into the model's unified spaces: actions 102 (human) or 36 (robot) -> 192, states 122
(human) or 36 (robot) -> 212, with per-dimension boolean masks (official ``pad_action``,
``pad_state_human``, ``pad_state_robot``). Masked-out entries are exactly zero.
"""

from __future__ import annotations

import numpy as np

from handvla.actions.layout import (
    BETA_DIM,
    HAND_DIM,
    HUMAN_STATE_HAND_DIM,
    UNIFIED_ACTION_DIM,
    UNIFIED_STATE_DIM,
)


def _hand_mask(mask: np.ndarray, hand_dim: int) -> np.ndarray:
    """Per-hand masks ``(..., 2)`` -> per-dimension masks ``(..., 2 * hand_dim)``."""
    return np.repeat(np.asarray(mask, dtype=bool), hand_dim, axis=-1)


def pad_actions(
    actions: np.ndarray | None, action_mask: np.ndarray, hand_dim: int = HAND_DIM
) -> tuple[np.ndarray | None, np.ndarray]:
    """Actions ``(T, 2 * hand_dim)`` and per-hand masks ``(T, 2)`` -> ``(T, 192)`` float and bool.

    ``hand_dim`` is 51 for human actions and 18 for XHand. With ``actions=None`` only the mask is
    returned (deployment).
    """
    mask = _hand_mask(action_mask, hand_dim)
    padded_mask = np.zeros((*mask.shape[:-1], UNIFIED_ACTION_DIM), dtype=bool)
    padded_mask[..., : mask.shape[-1]] = mask
    if actions is None:
        return None, padded_mask
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != mask.shape:
        raise ValueError(f"actions {actions.shape} do not match the mask {mask.shape}")
    padded = np.zeros(padded_mask.shape)
    padded[..., : mask.shape[-1]] = actions * mask
    return padded, padded_mask


def pad_human_state(state: np.ndarray, state_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Human state ``(..., 122)`` + hand mask ``(..., 2)`` -> ``(..., 212)`` with β dropped:
    left 0:51 -> 0:51, right 61:112 -> 51:102."""
    state = np.asarray(state, dtype=np.float64)
    mask = _hand_mask(state_mask, HUMAN_STATE_HAND_DIM)
    state = state * mask
    padded = np.zeros((*state.shape[:-1], UNIFIED_STATE_DIM))
    padded_mask = np.zeros(padded.shape, dtype=bool)
    for i in range(2):
        src = slice(i * HUMAN_STATE_HAND_DIM, i * HUMAN_STATE_HAND_DIM + HAND_DIM)
        dst = slice(i * HAND_DIM, (i + 1) * HAND_DIM)
        padded[..., dst] = state[..., src]
        padded_mask[..., dst] = mask[..., src]
    return padded, padded_mask


def unpad_human_state(padded: np.ndarray, betas: np.ndarray | None = None) -> np.ndarray:
    """Inverse of `pad_human_state` for the values: ``(..., 212)`` -> ``(..., 122)``, β from
    ``betas`` ``(..., 2, 10)`` or zero."""
    padded = np.asarray(padded, dtype=np.float64)
    state = np.zeros((*padded.shape[:-1], 2 * HUMAN_STATE_HAND_DIM))
    for i in range(2):
        base = i * HUMAN_STATE_HAND_DIM
        state[..., base : base + HAND_DIM] = padded[..., i * HAND_DIM : (i + 1) * HAND_DIM]
        if betas is not None:
            state[..., base + HAND_DIM : base + HAND_DIM + BETA_DIM] = np.asarray(betas)[..., i, :]
    return state


def pad_robot_state(
    state: np.ndarray, state_mask: np.ndarray, hand_dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """Robot state ``(..., 2 * hand_dim)`` + hand mask ``(..., 2)`` -> ``(..., 212)``, values in
    place (official ``pad_state_robot``)."""
    state = np.asarray(state, dtype=np.float64)
    mask = _hand_mask(state_mask, hand_dim)
    padded = np.zeros((*state.shape[:-1], UNIFIED_STATE_DIM))
    padded_mask = np.zeros(padded.shape, dtype=bool)
    padded[..., : 2 * hand_dim] = state * mask
    padded_mask[..., : 2 * hand_dim] = mask
    return padded, padded_mask
