"""Secrets on the command line: ``--token-file`` / ``--vlm-api-key-file`` (a file's content is not in
the process list, a flag's value is) and the help that says so."""

import numpy as np
import pytest
from typer.testing import CliRunner

from handvla.cli import app
from handvla.cli.common import secret_option

runner = CliRunner()


def test_secret_option_reads_a_file(tmp_path):
    path = tmp_path / "key"
    path.write_text("  sk-file\n")
    assert secret_option(None, path, "vlm-api-key") == "sk-file"
    assert secret_option("sk-flag", None, "vlm-api-key") == "sk-flag"
    assert secret_option(None, None, "vlm-api-key") is None
    with pytest.raises(ValueError, match="--vlm-api-key or --vlm-api-key-file, not both"):
        secret_option("sk-flag", path, "vlm-api-key")
    path.write_text("\n")
    with pytest.raises(ValueError, match="is empty"):
        secret_option(None, path, "vlm-api-key")
    with pytest.raises(OSError, match="cannot read it"):
        secret_option(None, tmp_path / "missing", "token")


@pytest.mark.parametrize(
    ("command", "flag"), [("serve", "--token"), ("caption", "--vlm-api-key"), ("process", "--vlm-api-key")]
)
def test_help_warns_about_the_process_list_and_offers_a_file(command, flag):
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200", "TERM": "dumb"})
    assert result.exit_code == 0
    assert "process list" in result.output and f"{flag}-file" in result.output


def test_serve_token_file_errors_come_before_loading_the_model(tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret")
    args = ["serve", "--model", str(tmp_path / "no-model"), "--token-file"]
    result = runner.invoke(app, [*args, str(tmp_path / "missing")])
    assert result.exit_code == 2 and "--token-file" in result.output and "cannot read it" in result.output
    result = runner.invoke(app, [*args, str(token), "--token", "other"])
    assert result.exit_code == 2 and "not both" in result.output


def test_caption_sends_the_key_from_the_file(vlm_server, tmp_path):
    from handvla.episodes.dataset_dir import DatasetDir, DatasetInfo
    from handvla.episodes.synthetic import make_synthetic_episode
    from handvla.video.writer import write_video

    dataset = DatasetDir.create(tmp_path / "ds", DatasetInfo(name="test"))
    dataset.video_dir.mkdir()
    write_video(dataset.video_path("vid"), [np.full((96, 128, 3), 4 * k, np.uint8) for k in range(20)])
    episode = make_synthetic_episode(
        20, seed=0, caption_status="pending", image_size=(96, 128), video_name="vid"
    )
    dataset.write_episode(episode, 0)
    key = tmp_path / "key"
    key.write_text("sk-from-file\n")
    args = ["caption", str(dataset.root), "--vlm-base-url", vlm_server.base_url, "--vlm-model", "m"]
    result = runner.invoke(app, [*args, "--vlm-api-key-file", str(key)], env={"OPENAI_API_KEY": "sk-env"})
    assert result.exit_code == 0, result.output
    assert vlm_server.headers_seen and {h["Authorization"] for h in vlm_server.headers_seen} == {
        "Bearer sk-from-file"
    }
