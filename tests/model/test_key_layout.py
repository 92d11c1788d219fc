"""PaliGemma state-dict layouts: transformers 4.47 ↔ 5 on the tiny model, with transformers' own
legacy-checkpoint loader as an independent oracle."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file
from transformers import PaliGemmaForConditionalGeneration

from handvla.model.backbone import VLMBackbone
from handvla.model.key_layout import paligemma_447_to_v5, paligemma_v5_to_447
from handvla.model.tiny_backbone import TinyPaliGemmaSpec, build_tiny_config

V447_PREFIXES = ("vision_tower.vision_model.", "multi_modal_projector.", "language_model.model.")


@pytest.fixture(scope="module")
def backbone():
    config = build_tiny_config(
        TinyPaliGemmaSpec(text_layers=1, vision_layers=1), vocab_size=300, image_token_id=5
    )
    return VLMBackbone.from_config(config, seed=0)


def test_round_trip_and_447_names(backbone):
    v5 = backbone.state_dict()
    old = paligemma_v5_to_447(v5)
    assert len(old) == len(v5)
    assert "language_model.lm_head.weight" in old and "language_model.model.embed_tokens.weight" in old
    assert "vision_tower.vision_model.embeddings.patch_embedding.weight" in old
    assert "multi_modal_projector.linear.weight" in old
    assert all(k.startswith(V447_PREFIXES) or k == "language_model.lm_head.weight" for k in old)
    back = paligemma_447_to_v5(old)
    assert list(back) == list(v5) and all(back[k] is v5[k] for k in v5)


def test_transformers_loads_the_447_layout_identically(backbone, tmp_path):
    """transformers 5 converts legacy (4.47) PaliGemma checkpoints itself: our 4.47 dict must load 1:1."""
    old = paligemma_v5_to_447(backbone.state_dict())
    backbone.config.save_pretrained(tmp_path)
    save_file(
        {k: v.detach().clone().contiguous() for k, v in old.items()}, str(tmp_path / "model.safetensors")
    )
    model, info = PaliGemmaForConditionalGeneration.from_pretrained(str(tmp_path), output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    loaded, original = model.state_dict(), backbone.state_dict()
    assert loaded.keys() == original.keys()
    assert all(torch.equal(loaded[k], original[k]) for k in original)


def test_prefix_passthrough_for_the_vla(backbone):
    official = {f"backbone.{k}": v for k, v in paligemma_v5_to_447(backbone.state_dict()).items()}
    official["fov_encoder.projector.0.weight"] = torch.zeros(64, 2)
    official["cognition_token"] = torch.zeros(64)
    official["act_model.net.positional_embedding"] = torch.zeros(18, 8)
    converted = paligemma_447_to_v5(official, prefix="backbone.")
    for key in ("fov_encoder.projector.0.weight", "cognition_token", "act_model.net.positional_embedding"):
        assert converted[key] is official[key]
    assert "backbone.model.vision_tower.embeddings.patch_embedding.weight" in converted
    assert "backbone.model.language_model.norm.weight" in converted
    assert "backbone.lm_head.weight" in converted
    assert paligemma_v5_to_447(converted, prefix="backbone.").keys() == official.keys()


def test_tied_head_is_recreated_and_checked(backbone):
    old = paligemma_v5_to_447(backbone.state_dict())
    del old["language_model.lm_head.weight"]
    v5 = paligemma_447_to_v5(old)
    assert v5["lm_head.weight"] is v5["model.language_model.embed_tokens.weight"]
    old["language_model.lm_head.weight"] = old["language_model.model.embed_tokens.weight"] + 1
    with pytest.raises(ValueError, match="tied"):
        paligemma_447_to_v5(old)


def test_unknown_key_under_prefix_is_rejected(backbone):
    with pytest.raises(KeyError):
        paligemma_447_to_v5({"backbone.something.weight": torch.zeros(1)}, prefix="backbone.")
    relaxed = paligemma_447_to_v5(
        {"backbone.something.weight": torch.zeros(1)}, prefix="backbone.", strict=False
    )
    assert list(relaxed) == ["backbone.something.weight"]
