"""The trainer logs how many samples' augmentation fell back to the centre crop (``augment_fallbacks``
per record, all ranks, since the previous record)."""

import json

import torch

from handvla.data import augment
from handvla.data.demo_videos import make_video_dataset
from handvla.train.config import load_config
from handvla.train.data import DataSpec
from handvla.train.trainer import train


def _refuse(*args, **kwargs):
    raise ValueError("no virtual camera fits")  # what a failed draw raises


def test_centre_crop_fallbacks_are_counted_in_the_training_metrics(tmp_path, monkeypatch):
    torch.set_num_threads(2)
    make_video_dataset(tmp_path / "gen", num_episodes=2, num_frames=24)
    # statistics without the camera: a run where every camera fails has no mirrored rows for a hand
    # that never appears (a fallback is never flipped), and the metric is what is tested here
    overrides = ["save_steps=1000", "max_steps=3", "log_steps=2", "data.augment=true"]
    overrides.append("data.statistics_virtual_camera=false")
    config = load_config("tiny", overrides)
    per_step = config.total_batch_size
    train(config, [DataSpec(tmp_path / "gen")], tmp_path / "ok", progress=False)
    monkeypatch.setattr(augment, "sample_virtual_camera", _refuse)  # every camera fails
    train(load_config("tiny", overrides), [DataSpec(tmp_path / "gen")], tmp_path / "failing", progress=False)
    counts = {}
    for run in ("ok", "failing"):
        rows = [json.loads(line) for line in (tmp_path / run / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows] == [2, 3]
        counts[run] = [r["augment_fallbacks"] for r in rows]
    assert counts["ok"] == [0, 0]
    assert counts["failing"] == [2 * per_step, per_step]  # steps 1-2, then step 3
