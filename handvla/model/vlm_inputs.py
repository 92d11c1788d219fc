"""Processor call for one (image, instruction) sample and the VLM part of batch collation.

Spec §1.3 step 1 and §3.9: the processor gets ``"<image>" + instruction`` and expands it to
``[<image>]*n, <bos>, tokens(instruction), tokens("\\n")`` (no automatic BOS/EOS); the collator
right-pads ``input_ids`` with the pad id (0) to the batch maximum, optionally truncates to the
tokenizer's ``model_max_length``, sets ``attention_mask = input_ids != pad`` and stacks
``pixel_values``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch import Tensor
from transformers import PaliGemmaProcessor

from handvla.data import keys

IMAGE_PROMPT = "<image>"


def vlm_prompt(instruction: str) -> str:
    """The text given to the processor: ``"<image>" + instruction`` (no separator)."""
    return IMAGE_PROMPT + instruction


def process_sample(
    processor: PaliGemmaProcessor, image: Image.Image | np.ndarray, instruction: str
) -> dict[str, Tensor]:
    """Run the PaliGemma processor on one image and instruction.

    Args:
        processor: a PaliGemmaProcessor (its image processor resizes to the model's image size).
        image: PIL image or ``[h, w, 3]`` uint8 RGB array.
        instruction: e.g. ``"Left hand: None. Right hand: Pick up the cup."``.

    Returns:
        ``{"input_ids": [L] long, "pixel_values": [3, S, S] float32}`` where ``L = n_image_tokens + 1
        + len(tokens(instruction)) + len(tokens("\\n"))``.
    """
    if isinstance(image, np.ndarray):
        image = Image.fromarray(np.ascontiguousarray(image))
    out = processor(images=image, text=vlm_prompt(instruction), return_tensors="pt")
    return {keys.INPUT_IDS: out["input_ids"][0].to(torch.long), keys.PIXEL_VALUES: out["pixel_values"][0]}


def collate_vlm(
    samples: Sequence[Mapping[str, Any]], pad_token_id: int = 0, max_length: int | None = None
) -> dict[str, Tensor]:
    """Right-pad and stack the VLM fields of a batch (official ``PaddedCollatorForHandPrediction``).

    Args:
        samples: mappings with ``input_ids`` ``[L_i]`` and ``pixel_values`` ``[3, S, S]`` (or ``[1,3,S,S]``).
        pad_token_id: pad id (0 for Gemma).
        max_length: truncate ``input_ids`` to this length (the tokenizer's ``model_max_length``).

    Returns:
        ``{"input_ids": [B, L] long, "attention_mask": [B, L] bool, "pixel_values": [B, 3, S, S]}``.
    """
    ids = [torch.as_tensor(s[keys.INPUT_IDS], dtype=torch.long).reshape(-1) for s in samples]
    if max_length is not None:
        ids = [x[:max_length] for x in ids]
    input_ids = torch.nn.utils.rnn.pad_sequence(ids, batch_first=True, padding_value=pad_token_id)
    pixels = torch.stack(
        [torch.as_tensor(s[keys.PIXEL_VALUES]).reshape(-1, *s[keys.PIXEL_VALUES].shape[-2:]) for s in samples]
    )
    return {
        keys.INPUT_IDS: input_ids,
        keys.ATTENTION_MASK: input_ids.ne(pad_token_id),
        keys.PIXEL_VALUES: pixels,
    }
