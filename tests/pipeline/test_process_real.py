"""`handvla process` end to end: real clips through the real motion labeling and a real (local) VLM
HTTP server, and a run killed with SIGKILL then resumed.

The real clips are processed once per module (`real_run`); the motion stage takes ~30-120 s per clip
on a 2-core CPU machine, so these tests are marked ``slow`` (run by default; ``-m 'not slow'`` skips).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner
from vlm_server import ChatServer, running_server  # tests/vlm_server.py (tests/ is on sys.path)

from handvla.cli import app
from handvla.episodes.dataset_dir import DatasetDir
from handvla.episodes.frame_index import read_frame_index
from handvla.episodes.npy_io import read_episode, write_episode
from handvla.episodes.synthetic import make_synthetic_episode
from handvla.pipeline.video_job import WORK_DIR
from handvla.video.writer import write_video

REAL_CLIPS = ("hawor_kitchen/video_0.mp4", "static_bimanual/human-web.mp4")
ANSWER = "Pick up the object with the {side} hand."


@dataclass
class RealRun:
    out: Path
    server: ChatServer
    clips: list[Path]
    output: str
    hits: int  # VLM requests the first run sent


def _process_args(inputs, out: Path, server: ChatServer) -> list[str]:
    return ["process", *map(str, inputs), "--out", str(out), "--name", "real",
            "--vlm-base-url", server.base_url, "--vlm-model", "test"]  # fmt: skip


def _manifest(out: Path) -> list[dict]:
    path = out / "manifest.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture(scope="module")
def real_run(request, tmp_path_factory) -> RealRun:
    shared_file = next(
        p.shared_file
        for p in request.config.pluginmanager.get_plugins()
        if Path(getattr(p, "__file__", "") or "").resolve()
        == Path(__file__).resolve().parents[1] / "conftest.py"
    )
    clips = [shared_file(relpath) for relpath in REAL_CLIPS]
    out = tmp_path_factory.mktemp("real") / "ds"
    with running_server() as server:
        server.default_answer = ANSWER
        result = CliRunner().invoke(app, _process_args(clips, out, server), env={"OPENAI_API_KEY": "sk-t"})
        assert result.exit_code == 0, result.output
        yield RealRun(out, server, clips, result.output, server.hits)


@pytest.mark.slow
def test_real_clips_give_valid_captioned_episodes(real_run):
    out = real_run.out
    assert "video_0: done" in real_run.output and "human-web: done" in real_run.output
    files = DatasetDir.open(out).episode_files()
    assert files, real_run.output
    result = CliRunner().invoke(app, ["episodes", "validate", str(out / "episodic_annotations")])
    assert result.exit_code == 0, result.output
    episodes = [read_episode(f) for f in files]
    assert all(e.caption_status is None for e in episodes)  # captioned: neither pending nor none
    assert all(e.main_caption.startswith("Pick up the object with the") for e in episodes)
    assert {e.video_name for e in episodes} <= {"video_0", "human-web"}
    assert real_run.hits > 0
    manifest = _manifest(out)
    assert sorted(m["video"] for m in manifest) == ["human-web", "video_0"]
    assert all(m["status"] == "done" and "motion" in m["timings"] for m in manifest)
    assert sum(m["episodes"] for m in manifest) == len(files)
    index = read_frame_index(out)
    assert len(index.index_frame_pair) > 0
    assert set(map(str, index.index_to_episode_id)) == {f.stem for f in files}
    assert (out / "report" / "index.html").is_file()
    for name in ("video_0", "human-web"):
        page = (out / "report" / name / "index.html").read_text()
        assert "speed.png" in page and "captions pending" not in page


@pytest.mark.slow
def test_real_clips_rerun_is_a_noop(real_run):
    out = real_run.out
    before = (out / "manifest.jsonl").read_text()
    done = {p: p.stat().st_mtime_ns for p in (out / WORK_DIR).glob("*/done.json")}
    result = CliRunner().invoke(app, _process_args(real_run.clips, out, real_run.server))
    assert result.exit_code == 0, result.output
    assert (out / "manifest.jsonl").read_text() == before
    assert real_run.server.hits == real_run.hits  # no VLM request
    assert {p: p.stat().st_mtime_ns for p in (out / WORK_DIR).glob("*/done.json")} == done


def _synthetic_video(root: Path, out: Path, name: str, seed: int, frames: int = 60) -> Path:
    video = write_video(root / f"{name}.mp4", [np.full((48, 64, 3), 4 * k, np.uint8) for k in range(frames)])
    episode = make_synthetic_episode(frames, seed=seed, both_hands=True, caption_status="none")
    work = out / WORK_DIR / name
    work.mkdir(parents=True, exist_ok=True)
    write_episode(work / "motion.npy", episode.replace(video_decode_frame=np.arange(frames), video_name=name))
    return video


def test_killed_run_resumes_without_redoing_finished_videos(tmp_path, vlm_server):
    """SIGKILL `handvla process` (a subprocess) right after the first video's done.json appears, rerun:
    the first video is not redone and the second finishes. The motion stage is seeded (synthetic) and
    the VLM answers slowly, so the second video is still in its captioning stage when killed."""
    out = tmp_path / "ds"
    videos = [_synthetic_video(tmp_path, out, f"clip{k}", seed=k) for k in range(2)]
    vlm_server.default_answer = ANSWER
    vlm_server.delay = 0.3
    vlm_server.require_trajectory = False  # the synthetic motion is not in view of these tiny frames
    command = [sys.executable, "-c", "from handvla.cli import main; main()"]
    first_done = out / WORK_DIR / "clip0" / "done.json"
    proc = subprocess.Popen(
        command + _process_args(videos, out, vlm_server),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
    )
    try:
        deadline = time.monotonic() + 120
        while not first_done.is_file():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "clip0 never finished"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / WORK_DIR / "clip1" / "done.json").exists(), "clip1 finished before the kill"
    mtime = first_done.stat().st_mtime_ns
    # the kill may land between clip0's done.json and its manifest line: the rerun then records it
    assert [m["video"] for m in _manifest(out)] in (["clip0"], [])

    vlm_server.delay = 0.0
    rerun = subprocess.run(command + _process_args(videos, out, vlm_server), capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "clip1: done" in rerun.stdout and "clip0" not in rerun.stdout
    assert first_done.stat().st_mtime_ns == mtime
    assert [m["video"] for m in _manifest(out)] == ["clip0", "clip1"]
    result = CliRunner().invoke(app, ["episodes", "validate", str(out / "episodic_annotations")])
    assert result.exit_code == 0, result.output
    files = DatasetDir.open(out).episode_files()
    assert {read_episode(f).video_name for f in files} == {"clip0", "clip1"}
    assert all(read_episode(f).caption_status is None for f in files)


@pytest.mark.slow
def test_training_runs_on_the_process_output(real_run, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--config", "tiny", "--data", str(real_run.out), "--out", str(run), "max_steps=2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (run / "model" / "model.safetensors").is_file() and (run / "split.json").is_file()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["loss"]) for r in rows)
