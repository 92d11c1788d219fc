import json

import numpy as np
import pytest
from typer.testing import CliRunner

from handvla.cli import app
from handvla.eval.diversity import (
    cosine_max,
    distinct_words_curve,
    h_index,
    i_index,
    instruction_vocabulary,
    spacy_extractor,
    visual_coverage,
)


def test_indices_known_answers():
    counts = [10, 8, 5, 4, 3, 1]
    assert h_index(counts) == 4  # four words appear >= 4 times, not five >= 5
    assert h_index([]) == 0 and h_index([1]) == 1
    assert i_index([150, 100, 99, 5]) == 2
    f, n = distinct_words_curve([3, 1, 1, 2])
    np.testing.assert_array_equal(f, [1, 2, 3])
    np.testing.assert_array_equal(n, [4, 2, 1])


def test_vocabulary_with_spacy():
    extract, name = spacy_extractor()
    assert "spacy" in name
    report = instruction_vocabulary(
        ["Pick up the red cup.", "Put down the red cup.", "Open the wooden drawer."], extract, name
    )
    assert report.counts["nouns"]["cup"] == 2 and report.counts["adjectives"]["red"] == 2
    assert {"pick", "put", "open"} <= set(report.counts["verbs"])
    assert report.summary()["nouns"]["distinct"] == 2


def test_visual_coverage_known_answers():
    dataset = np.eye(4)[:3]  # three orthogonal episode features
    queries = np.array([[1.0, 0, 0, 0], [1.0, 1.0, 0, 0], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(cosine_max(queries, dataset), [1.0, np.sqrt(0.5), 0.0])
    cov = visual_coverage(dataset, queries, seed=0)
    assert cov.mean == pytest.approx((1 + np.sqrt(0.5)) / 3)
    assert cov.recall_at_0_5 == pytest.approx(2 / 3)
    assert cov.curve_sizes[-1] == 3 and cov.curve_recall[-1] == pytest.approx(2 / 3)
    assert all(a <= b + 1e-12 for a, b in zip(cov.curve_mean, cov.curve_mean[1:], strict=False))  # nested


def _tiny_dinov2(directory):
    from transformers import BitImageProcessor, Dinov2Config, Dinov2Model

    config = Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                          image_size=28, patch_size=14)  # fmt: skip
    Dinov2Model(config).save_pretrained(directory)
    BitImageProcessor(size={"shortest_edge": 28}, crop_size={"height": 28, "width": 28}).save_pretrained(
        directory
    )


def test_analyze_cli_on_generated_datasets(tmp_path):
    from PIL import Image

    from handvla.data.demo_videos import make_video_dataset

    make_video_dataset(tmp_path / "a", num_episodes=3, num_frames=12, name="gena")
    make_video_dataset(tmp_path / "b", num_episodes=2, num_frames=12, seed=5, name="genb")
    refs = tmp_path / "refs"
    refs.mkdir()
    for k in range(4):
        Image.fromarray(np.random.default_rng(k).integers(0, 255, (40, 50, 3), dtype=np.uint8)).save(
            refs / f"{k}.png"
        )
    _tiny_dinov2(tmp_path / "dino")
    out = tmp_path / "report"
    result = CliRunner().invoke(
        app,
        ["analyze", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out),
         "--reference-images", str(refs), "--encoder", str(tmp_path / "dino")],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert [d["name"] for d in report["datasets"]] == ["gena", "genb"]
    cov = report["datasets"][0]["visual_coverage"]
    assert 0 <= cov["recall_at_0.5"] <= 1 and -1 <= cov["mean_max_cosine"] <= 1
    assert "spacy" in report["datasets"][0]["word_extractor"] and report["seed"] == 0
    assert {p.name for p in out.iterdir()} >= {
        "report.json",
        "index.html",
        "vocabulary.png",
        "coverage.png",
        "tsne.png",
    }
