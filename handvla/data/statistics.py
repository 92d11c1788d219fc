"""Normalisation statistics of human episodes (official spec §3.5).

Every (episode, frame) sample contributes its first valid action row and its state, per hand. The
official computation applies its random flip augmentation (probability 0.5), so left and right
statistics come out nearly mirror-symmetric; we take its expectation exactly instead: every sample
counts once as it is and once mirrored. (The official run also applies the random virtual camera;
its rotations average out over a large dataset and are not reproduced here.)
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from tqdm import tqdm

from handvla.actions.layout import HAND_DIM, HUMAN_STATE_HAND_DIM, SIDES, XHAND_HAND_DIM
from handvla.actions.normalization import Statistics, StatisticsAccumulator
from handvla.data.human_sample import HumanSample, human_sample
from handvla.data.label_transform import flip_sample
from handvla.data.robot_sample import TeleEpisode, robot_sample
from handvla.episodes.records import Episode


def add_sample(acc: StatisticsAccumulator, sample: HumanSample) -> None:
    """Add the valid first action and the valid state of each hand of ``sample``."""
    for i, side in enumerate(SIDES):
        if sample.action_mask[0, i]:
            acc.add("action", side, sample.action_list[0, i * HAND_DIM : (i + 1) * HAND_DIM])
        if sample.current_state_mask[i]:
            acc.add(
                "state", side, sample.current_state[i * HUMAN_STATE_HAND_DIM : (i + 1) * HUMAN_STATE_HAND_DIM]
            )


def human_statistics(
    episodes: Iterable[tuple[Episode, np.ndarray]],
    dataset_name: str,
    seed: int = 0,
    total: int | None = None,
) -> Statistics:
    """Statistics over ``(episode, sample frames)`` pairs, with the flip in expectation."""
    rng = np.random.default_rng(seed)
    acc = StatisticsAccumulator()
    num_traj = 0
    for episode, frames in tqdm(episodes, total=total, desc=f"statistics {dataset_name}", unit="episode"):
        num_traj += 1
        for frame in frames:
            sample = human_sample(episode, int(frame), rng, chunk=1)
            add_sample(acc, sample)
            add_sample(acc, flip_sample(sample))
    return acc.finish(dataset_name, num_traj=num_traj)


def robot_statistics(
    episodes: Iterable[TeleEpisode], dataset_name: str, total: int | None = None
) -> Statistics:
    """Statistics of teleoperation episodes (`TeleEpisode`) in the robot's own space: every frame's
    valid first action row and valid state, per hand (no flip: a robot hand is not mirrored). A hand
    that never appears gets mean 0 and std 1 (its entries are always masked)."""
    acc = StatisticsAccumulator(XHAND_HAND_DIM, XHAND_HAND_DIM)
    num_traj = 0
    for episode in tqdm(episodes, total=total, desc=f"statistics {dataset_name}", unit="episode"):
        num_traj += 1
        for frame in range(episode.num_frames - 1):
            sample = robot_sample(episode, frame)
            for i, side in enumerate(SIDES):
                block = slice(i * XHAND_HAND_DIM, (i + 1) * XHAND_HAND_DIM)
                if sample.action_mask[0, i]:
                    acc.add("action", side, sample.action_list[0, block])
                if sample.current_state_mask[i]:
                    acc.add("state", side, sample.current_state[block])
    for key in ("state", "action"):
        for side in SIDES:
            if acc.count(key, side) == 0:
                acc.add(key, side, np.stack([np.ones(XHAND_HAND_DIM), -np.ones(XHAND_HAND_DIM)]))
    return acc.finish(dataset_name, num_traj=num_traj)
