import collections

import numpy as np
import pytest

from handvla.data.mixture import WeightedMixtureSampler, mixture_weights


def test_magic_mix_by_name():
    assert mixture_weights("magic_mix")["ssv2"] == 5.0
    with pytest.raises(KeyError, match="known: magic_mix"):
        mixture_weights("nope")


def test_counts_follow_weights_and_every_item_is_valid():
    s = WeightedMixtureSampler([100, 40], [0.5, 2.0], batch_size=10)
    items = [x for batch in s for x in batch]
    counts = collections.Counter(d for d, _ in items)
    assert counts == {0: 50, 1: 80}
    assert all(0 <= j < (100, 40)[d] for d, j in items)
    # oversampling: each of the 40 items of dataset 1 appears exactly twice in one epoch
    assert set(collections.Counter(j for d, j in items if d == 1).values()) == {2}


def test_epochs_continue_the_stream_without_repeats():
    s = WeightedMixtureSampler([100], [0.3], batch_size=10)
    seen = []
    for epoch in range(3):
        s.set_epoch(epoch)
        seen += [j for batch in s for _, j in batch]
    assert len(seen) == 90 and len(set(seen)) == 90


def test_ranks_are_disjoint_and_cover_the_epoch():
    sizes, weights = [37, 53], [1.0, 1.0]
    per_rank = []
    for rank in range(2):
        s = WeightedMixtureSampler(sizes, weights, batch_size=4, num_replicas=2, rank=rank, seed=7)
        per_rank.append([x for batch in s for x in batch])
    assert len(per_rank[0]) == len(per_rank[1]) == 11 * 4
    a, b = set(per_rank[0]), set(per_rank[1])
    assert not a & b


def test_seeded_and_resumable_mid_epoch():
    s = WeightedMixtureSampler([50, 50], [1.0, 1.0], batch_size=5, seed=3)
    s.set_epoch(2)
    full = list(s)
    t = WeightedMixtureSampler([50, 50], [1.0, 1.0], batch_size=5, seed=3)
    t.load_state_dict({"epoch": 2, "start_batch": 7, "seed": 3})
    assert list(t) == full[7:]
    other = WeightedMixtureSampler([50, 50], [1.0, 1.0], batch_size=5, seed=4)
    other.set_epoch(2)
    assert list(other) != full
    assert len(s) == 20


def test_works_as_a_dataloader_batch_sampler():
    import torch
    from torch.utils.data import DataLoader, Dataset

    class Pairs(Dataset):
        def __len__(self):
            return 10**6

        def __getitem__(self, item):
            d, j = item
            return torch.tensor([d, j])

    s = WeightedMixtureSampler([30, 20], [1.0, 1.0], batch_size=5)
    batches = list(DataLoader(Pairs(), batch_sampler=s, num_workers=2))
    assert len(batches) == 10
    np.testing.assert_array_equal(batches[0].numpy(), np.array(next(iter(s))))
