"""`ActionQuery`: one observation of `handvla.model.vla.VLA.predict_action_batch`, in a module of its own
so that the inference layer can build queries without importing torch and transformers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

if TYPE_CHECKING:
    from torch import Tensor


@dataclass(frozen=True)
class ActionQuery:
    """One observation of `VLA.predict_action_batch`; the fields are `VLA.predict_action`'s arguments
    (``state`` / ``state_mask`` ``[212]``, ``action_mask`` ``[16, 192]``, ``fov`` ``[2]`` rad,
    ``noise`` ``[sample_times, 16, 192]`` or a ``seed``)."""

    image: np.ndarray | Image.Image
    instruction: str
    state: np.ndarray
    state_mask: np.ndarray
    action_mask: np.ndarray
    fov: np.ndarray
    sample_times: int = 1
    noise: np.ndarray | Tensor | None = None
    seed: int | None = None
