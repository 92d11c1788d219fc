import pytest


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    from handvla.model.checkpoints import init_model

    return init_model("tiny", tmp_path_factory.mktemp("models") / "tiny")


@pytest.fixture(scope="session")
def tiny_predictor(tiny_model_dir):
    from handvla.inference.predictor import Predictor

    return Predictor.from_pretrained(tiny_model_dir, num_ddim_steps=2)


@pytest.fixture
def recorded(monkeypatch):
    """Every request a `PolicyClient` sends, with the reply it gets (the execute tests read them)."""
    from handvla.inference.client import PolicyClient

    calls = []
    infer = PolicyClient.infer

    def recording(self, observation):
        reply = infer(self, observation)
        calls.append((observation, reply))
        return reply

    monkeypatch.setattr(PolicyClient, "infer", recording)
    return calls
