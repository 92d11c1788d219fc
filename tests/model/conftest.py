"""The tiny VLA shared by the model tests: its directory and the loaded model (once per module)."""

import pytest
import torch

from handvla.model import VLA
from handvla.model.checkpoints import init_model


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    torch.set_num_threads(1)
    return init_model("tiny", tmp_path_factory.mktemp("m") / "tiny")


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    return VLA.from_pretrained(tiny_dir)
