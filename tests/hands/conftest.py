"""Hand fixtures: a synthetic MANO-format model (in memory and as .npz / chumpy-style .pkl files) and the
official VITRA example's right hand (skipped with a message when ../shared/data is absent)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handvla.hands import ManoModel, make_synthetic_mano, write_synthetic_mano


@pytest.fixture(scope="session")
def synthetic_model() -> ManoModel:
    """A synthetic MANO-format right-hand model (seed 0)."""
    return make_synthetic_mano(np.random.default_rng(0))


@pytest.fixture
def synthetic_model_files(tmp_path: Path) -> tuple[Path, Path]:
    """The seed-0 synthetic model written as ``MANO_RIGHT.npz`` and a chumpy-style ``MANO_RIGHT.pkl``."""
    return write_synthetic_mano(tmp_path / "mano", np.random.default_rng(0))


@pytest.fixture
def example_episode(example_episode_path: Path) -> dict[str, Any]:
    """The official example annotation (a pickled dict; trusted test data, read with numpy's pickle
    only here until the project's safe episode reader exists)."""
    return np.load(example_episode_path, allow_pickle=True).item()
