"""The key names of samples, dataset items and model batches, in one place.

Two vocabularies on purpose, each for one stage:

* a **raw sample** (one embodiment's own vectors, not normalised; `handvla.data.records.Sample`,
  the ``handvla episodes sample --json`` output and the official raw-sample names):
  `INSTRUCTION`, `FOV`, `STATE`, `STATE_MASK`, `RAW_ACTIONS` ``(16, D)``, `RAW_ACTION_MASK`
  ``(16, 2)`` per hand;
* a **model input** (normalised, in the unified 192 / 212 spaces; dataset items and collated
  batches, the official collator's names): `ACTIONS` ``(16, 192)``, `ACTION_MASKS` ``(16, 192)``,
  `STATE` ``(212,)``, `STATE_MASK` ``(212,)``, `FOV`, `IMAGE`, `INSTRUCTION`, `DATASET_NAME`, and in
  batches `PIXEL_VALUES`, `INPUT_IDS`, `ATTENTION_MASK`, `DATASET_NAMES`.
"""

from __future__ import annotations

INSTRUCTION = "instruction"
FOV = "fov"
IMAGE = "image"
STATE = "current_state"
STATE_MASK = "current_state_mask"

RAW_ACTIONS = "action_list"
RAW_ACTION_MASK = "action_mask"

ACTIONS = "actions"
ACTION_MASKS = "action_masks"
DATASET_NAME = "dataset_name"

PIXEL_VALUES = "pixel_values"
INPUT_IDS = "input_ids"
ATTENTION_MASK = "attention_mask"
DATASET_NAMES = "dataset_names"

#: A dataset item's flag: its augmentation fell back to the centre crop (`handvla.data.augment`);
#: a batch's count of such items, also the name of the training metric.
AUGMENT_FALLBACK = "augment_fallback"
AUGMENT_FALLBACKS = "augment_fallbacks"

#: The array fields of a model input, stacked by the collator.
MODEL_ARRAYS = (ACTIONS, ACTION_MASKS, STATE, STATE_MASK, FOV)
