"""Weighted mixtures of datasets and the batch sampler that draws from them.

Per epoch, dataset ``i`` contributes ``int(weight_i × len_i)`` samples (weights above 1 oversample,
below 1 subsample), taken as the next contiguous stretch of an endless stream of per-pass random
permutations of that dataset, so consecutive epochs continue where the previous one stopped and
every sample is seen before any repeats. The items of all datasets are shuffled together, the list
is truncated to a multiple of ``batch_size × num_replicas``, rank ``r`` takes items ``r::num_replicas``
(disjoint across ranks) and cuts them into consecutive batches. Everything is a function of
``(seed, epoch)``, so a run resumes mid-epoch by skipping the batches it already consumed. These are
the semantics of the official ``MultipleDatasetWeightedDistributedBatchSampler``; the random streams
themselves are numpy's, not torch's, so the exact order differs from the official one.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from torch.utils.data import Sampler

MIXTURES: dict[str, dict[str, float]] = {
    "magic_mix": {
        "ego4d_cooking_and_cleaning": 1.0,
        "egoexo4d": 3.0,
        "epic": 1.0,
        "ssv2": 5.0,
        "ego4d_other": 0.5,
    },
    "magic_mix_cooking_and_cleaning": {
        "ego4d_cooking_and_cleaning": 1.0,
        "egoexo4d": 3.0,
        "epic": 1.0,
        "ssv2": 5.0,
    },
}


def mixture_weights(name: str) -> Mapping[str, float]:
    """The weights of a named mixture (``magic_mix``, ...); ``KeyError`` lists the known ones."""
    try:
        return MIXTURES[name]
    except KeyError:
        raise KeyError(f"unknown mixture {name!r}; known: {', '.join(MIXTURES)}") from None


def _permutation_stream(size: int, seed: int, dataset: int, start: int, count: int) -> np.ndarray:
    """Items ``start .. start + count`` of the concatenation of per-pass permutations of ``size``."""
    out = []
    position = start
    end = start + count
    while position < end:
        pass_index, offset = divmod(position, size)
        perm = np.random.default_rng([seed, dataset, pass_index]).permutation(size)
        take = min(size - offset, end - position)
        out.append(perm[offset : offset + take])
        position += take
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


class WeightedMixtureSampler(Sampler[list[tuple[int, int]]]):
    """Batches of ``(dataset_id, index)`` pairs for one rank (use as a DataLoader ``batch_sampler``)."""

    def __init__(
        self,
        sizes: Sequence[int],
        weights: Sequence[float],
        batch_size: int,
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 42,
    ):
        if len(sizes) != len(weights) or not sizes:
            raise ValueError("sizes and weights must be non-empty and of the same length")
        if any(s <= 0 for s in sizes) or any(w < 0 for w in weights):
            raise ValueError(f"dataset sizes must be positive and weights non-negative: {sizes}, {weights}")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} outside 0..{num_replicas - 1}")
        self.sizes = [int(s) for s in sizes]
        self.weights = [float(w) for w in weights]
        self.batch_size = int(batch_size)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.seed = int(seed)
        self.counts = [int(w * s) for w, s in zip(self.weights, self.sizes, strict=True)]
        if sum(self.counts) < self.batch_size * self.num_replicas:
            raise ValueError("the mixture yields fewer samples per epoch than one global batch")
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Draw epoch ``epoch`` next, skipping its first ``start_batch`` batches (resume)."""
        self.epoch = int(epoch)
        self.start_batch = int(start_batch)

    def __len__(self) -> int:
        return sum(self.counts) // (self.batch_size * self.num_replicas)

    def epoch_items(self, epoch: int) -> np.ndarray:
        """All ranks' items of ``epoch`` ``(M, 2)`` = (dataset id, index), shuffled and truncated."""
        parts = []
        for i, (size, count) in enumerate(zip(self.sizes, self.counts, strict=True)):
            indices = _permutation_stream(size, self.seed, i, epoch * count, count)
            parts.append(np.stack([np.full(count, i), indices], axis=1))
        items = np.concatenate(parts)
        items = items[np.random.default_rng([self.seed, 1_000_003, epoch]).permutation(len(items))]
        return items[: len(self) * self.batch_size * self.num_replicas]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        mine = self.epoch_items(self.epoch)[self.rank :: self.num_replicas]
        for b in range(self.start_batch, len(self)):
            chunk = mine[b * self.batch_size : (b + 1) * self.batch_size]
            yield [(int(d), int(j)) for d, j in chunk]
        self.start_batch = 0

    def state_dict(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "start_batch": self.start_batch, "seed": self.seed}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if int(state["seed"]) != self.seed:
            raise ValueError(
                f"sampler state was saved with seed {state['seed']}, this sampler uses {self.seed}"
            )
        self.set_epoch(int(state["epoch"]), int(state["start_batch"]))
