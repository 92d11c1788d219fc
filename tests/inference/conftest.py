import pytest


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    from handvla.model.checkpoints import init_model

    return init_model("tiny", tmp_path_factory.mktemp("models") / "tiny")


@pytest.fixture(scope="session")
def tiny_predictor(tiny_model_dir):
    from handvla.inference.predictor import Predictor

    return Predictor.from_pretrained(tiny_model_dir, num_ddim_steps=2)
