"""A malformed dataset.json is one line naming the file and the field in every command that reads
data (not an AttributeError / RecursionError traceback)."""

import pytest
from typer.testing import CliRunner

from handvla.cli import app
from handvla.episodes import DatasetDir, DatasetInfo, make_synthetic_episode

BROKEN = {
    "videos": (b'{"name": "x", "videos": "abc"}', "field 'videos' must be an object, got a string"),
    "nested": (b'{"name": "x", "provenance": ' + b"[" * 100_000, "nested too deeply"),
    "digits": (b'{"name": "x", "format_version": ' + b"1" * 5000 + b"}", "a number too long to read"),
    "utf8": (b'{"name": "\xff"}', "not UTF-8 text"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_stats_and_train_report_a_broken_dataset_json(tmp_path, case):
    dataset = DatasetDir.create(tmp_path / "ds", DatasetInfo(name="x"))
    dataset.write_episode(make_synthetic_episode(8, seed=0, video_name="v"), 0)
    content, message = BROKEN[case]
    path = dataset.root / "dataset.json"
    path.write_bytes(content)
    for args in (
        ["stats", "compute", str(dataset.root), "--out", str(tmp_path / "stats.json")],
        ["train", "--config", "tiny", "--data", str(dataset.root), "--out", str(tmp_path / "run")],
    ):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 2, result.output
        assert result.exception is None or isinstance(result.exception, SystemExit)
        (line,) = result.output.strip().splitlines()
        assert line.startswith(f"error: {path}: ") and message in line
