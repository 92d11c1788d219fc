"""``--device`` / ``--dtype`` on the inference commands (issue 17 item 1)."""

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from handvla.cli import app
from handvla.episodes.npy_io import encode_episode_dict

INSTR = "Left hand: None. Right hand: Pick up the cup."
runner = CliRunner()


@pytest.fixture
def inputs(tmp_path):
    image = tmp_path / "scene.png"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(image)
    hand = {
        0: {
            "beta": np.zeros(10, np.float32),
            "hand_pose": np.broadcast_to(np.eye(3, dtype=np.float32), (15, 3, 3)).copy(),
            "global_orient": np.eye(3, dtype=np.float32),
            "transl": np.array([0.05, 0.05, 0.45], np.float32),
        }
    }
    state = tmp_path / "state.npy"
    state.write_bytes(encode_episode_dict({"left": {}, "right": hand, "fov_x": 55.0}))
    return image, state


def _predict(model, inputs, out, *extra):
    image, state = inputs
    args = ["predict", "--model", str(model), "--image", str(image), "--state", str(state)]
    args += ["--instruction", INSTR, "--out", str(out), "--ddim-steps", "2", "--samples", "1", "--no-video"]
    return runner.invoke(app, [*args, *extra])


def test_predict_in_bfloat16_on_the_cpu(tiny_model_dir, inputs, tmp_path):
    result = _predict(tiny_model_dir, inputs, tmp_path / "o", "--device", "cpu", "--dtype", "bfloat16")
    assert result.exit_code == 0, result.output
    with np.load(tmp_path / "o" / "prediction.npz") as npz:
        assert npz["actions"].shape == (1, 16, 102) and np.isfinite(npz["actions"]).all()


def test_bad_device_and_dtype_are_refused(tiny_model_dir, inputs, tmp_path):
    result = _predict(tiny_model_dir, inputs, tmp_path / "o", "--dtype", "int8")
    assert result.exit_code == 2 and "unknown dtype 'int8'; use float32|bfloat16|float16" in result.output
    result = _predict(tiny_model_dir, inputs, tmp_path / "o", "--device", "tpu")
    assert result.exit_code == 2 and "use auto|cpu|cuda|cuda:N" in result.output
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error a machine without CUDA gives")
def test_cuda_without_cuda_is_a_clear_error(tiny_model_dir, inputs, tmp_path):
    result = _predict(tiny_model_dir, inputs, tmp_path / "o", "--device", "cuda")
    assert result.exit_code == 2 and "torch.cuda.is_available() is False" in result.output
    result = runner.invoke(
        app, ["serve", "--model", str(tiny_model_dir), "--port", "0", "--device", "cuda:0"]
    )
    assert result.exit_code == 2 and "asked for CUDA" in result.output


@pytest.mark.parametrize("command", [["predict"], ["serve"], ["eval", "offline"], ["bench", "grasp"]])
def test_every_inference_command_has_the_options(command):
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert "--device" in result.output and "auto|cpu|cuda|cuda:N" in result.output
    assert "--dtype" in result.output and "float32|bfloat16|float16" in result.output
