"""End to end on CPU: the tiny model overfits one episode.

Configuration (the smallest we found that shows it honestly within ~40 s on 2 cores): one generated
episode of 10 frames (9 samples, 48×64 video), tiny config (no augmentation), batch 4, 16 repeated
diffusion steps, action lr 3e-3, backbone lr 1e-4 after a 5-step freeze, 400 steps. Measured: the
mean loss of the first 10 steps over that of the last 20 is ≈6.2 (required: ≥ 5), and the DDIM + CFG
prediction of each sample's chunk (normalised units, masked MSE, seeded noise) is several times
closer than the untrained model's (≈13 vs ≈57 at 300 steps; required: under half).
"""

import numpy as np
import torch

from handvla.data.demo_videos import make_video_dataset
from handvla.model import VLA
from handvla.model.checkpoints import init_model
from handvla.train.config import load_config
from handvla.train.data import DataSpec, build_datasets, discover_sources, make_split
from handvla.train.trainer import train


def _prediction_error(model, dataset) -> float:
    errors = []
    for i in range(len(dataset.datasets[0])):
        item = dataset[(0, i, 0)]
        chunk = model.predict_action(
            item["image"],
            item["instruction"],
            item["current_state"],
            item["current_state_mask"],
            item["action_masks"],
            item["fov"],
            seed=i,
        )[0]
        mask = item["action_masks"]
        errors.append(np.mean((chunk[mask] - item["actions"][mask]) ** 2))
    return float(np.mean(errors))


def test_tiny_model_overfits_one_episode(tmp_path):
    torch.set_num_threads(2)
    make_video_dataset(tmp_path / "one", num_episodes=1, num_frames=10)
    overrides = [
        "max_steps=400",
        "save_steps=100000",
        "model.repeated_diffusion_steps=16",
        "optim.lr_action=3e-3",
    ]
    run = train(
        load_config("tiny", overrides), [DataSpec(tmp_path / "one")], tmp_path / "run", progress=False
    )
    losses = np.asarray(run.losses)
    ratio = losses[:10].mean() / losses[-20:].mean()
    assert ratio >= 5, f"loss fell only {ratio:.2f}x ({losses[:10].mean():.3f} -> {losses[-20:].mean():.3f})"

    trained = VLA.from_pretrained(run.model_dir)
    statistics = trained.statistics
    untrained = VLA.from_pretrained(init_model("tiny", tmp_path / "untrained", seed=0))  # the run's start
    cfg = load_config("tiny")
    sources = discover_sources([DataSpec(tmp_path / "one")], cfg.data)
    dataset = build_datasets(sources, make_split(sources, 0.0, 0), statistics, cfg.data, seed=0)
    after, before = _prediction_error(trained, dataset), _prediction_error(untrained, dataset)
    print(f"loss ratio {ratio:.2f}, prediction error trained {after:.3f} untrained {before:.3f}")
    assert after < 0.5 * before, f"trained error {after:.3f} vs untrained {before:.3f}"
