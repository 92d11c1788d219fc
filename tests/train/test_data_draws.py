"""Per-draw augmentation: an oversampled index is augmented afresh at each draw, reproducibly."""

import itertools

import numpy as np

from handvla.data.augment import AugmentConfig
from handvla.data.datasets import HumanFrameDataset
from handvla.data.sources import open_sources
from handvla.data.statistics import source_statistics
from handvla.episodes.dataset_dir import DatasetDir, DatasetInfo, VideoSource
from handvla.episodes.frame_index import build_frame_index
from handvla.episodes.synthetic import make_synthetic_episode
from handvla.train.data import DrawMixture, FrameSubset, MicroBatchSchedule


def _mixture(root):
    dataset = DatasetDir.create(
        root, DatasetInfo(name="gen", videos=VideoSource("videos", "{video_name}.mp4"))
    )
    for n in range(2):
        dataset.write_episode(make_synthetic_episode(8, seed=n).replace(video_name=f"vid{n}"), n)
    build_frame_index(root)
    (source,) = open_sources(root)
    ds = HumanFrameDataset(source, source_statistics(source), AugmentConfig(), load_images=False, seed=5)
    return DrawMixture([FrameSubset(ds, np.arange(len(ds)))])


def _take(schedule, count):
    return list(itertools.islice(iter(schedule), count))


def test_repeated_index_gets_fresh_augmentation_and_a_resumed_run_the_same_draws(tmp_path):
    mixture = _mixture(tmp_path / "d")
    size = mixture.sizes[0]
    schedule = MicroBatchSchedule([size], [3.0], micro_batch=2, accumulation=2, world_size=1, seed=1)
    stream = _take(schedule, 2 * 2 * schedule.steps_per_epoch)  # two epochs of 2 micro-batches a step
    draws = [draw for batch in stream for _, _, draw in batch]
    assert draws == list(range(len(draws)))  # every draw of the run numbered once, across epochs
    items = [item for batch in stream[: 2 * schedule.steps_per_epoch] for item in batch]  # epoch 0

    repeats = [i for i in range(size) if sum(index == i for _, index, _ in items) > 1]
    assert repeats  # weight 3: indices come back within the epoch
    index = repeats[0]
    views = [mixture[item] for item in items if item[1] == index]
    fovs = {tuple(v["fov"].tolist()) for v in views}
    assert len(fovs) == len(views)  # a different virtual camera each time
    assert not np.array_equal(views[0]["actions"], views[1]["actions"])

    # resuming at step 3 (of epoch 1) gives the same items, draw numbers and augmented samples
    steps_done = schedule.steps_per_epoch + 3
    uninterrupted = [item for batch in stream[2 * steps_done : 2 * steps_done + 2] for item in batch]
    resumed_schedule = MicroBatchSchedule([size], [3.0], micro_batch=2, accumulation=2, world_size=1, seed=1)
    resumed_schedule.set_step(steps_done)
    resumed = [item for batch in _take(resumed_schedule, 2) for item in batch]
    assert len(resumed) == 4 and resumed == uninterrupted
    for a, b in zip(resumed, uninterrupted, strict=True):
        x, y = mixture[a], mixture[b]
        np.testing.assert_array_equal(x["actions"], y["actions"])
        np.testing.assert_array_equal(x["fov"], y["fov"])
        assert x["instruction"] == y["instruction"]


def test_draw_numbers_are_disjoint_over_ranks_and_independent_of_the_split(tmp_path):
    single = MicroBatchSchedule([7], [2.0], micro_batch=2, accumulation=2, world_size=1, seed=1)
    ranks = [
        MicroBatchSchedule([7], [2.0], micro_batch=2, accumulation=1, world_size=2, rank=r, seed=1)
        for r in (0, 1)
    ]
    one = {item for batch in _take(single, 2 * 2 * single.steps_per_epoch) for item in batch}  # 2 epochs
    two = [{item for batch in _take(s, 2 * s.steps_per_epoch) for item in batch} for s in ranks]
    assert not two[0] & two[1]
    assert one == two[0] | two[1]  # same (dataset, index, draw) triples however the batch is split
