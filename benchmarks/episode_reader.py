"""What reading an episode costs: ``handvla episodes validate`` on each crafted hostile file, and the reader.

Part 1 runs ``handvla episodes validate FILE`` as a fresh process on a valid synthetic episode, the
official example (when ``../shared/data`` has it) and every class of `handvla.episodes.crafted`, then
``validate`` on a directory holding all of them, each under ``/usr/bin/time -v`` (or ``getrusage``
where it is absent): wall time (startup included), peak RSS, exit code and the first output line. A
run past ``--timeout`` is killed and reported as a hang. Part 2 times `read_episode_dict` of this
tree in-process: valid files per read, and how soon each crafted file is refused.

``--handvla`` runs another build for a before/after comparison, e.g. an older tree unpacked with
``git archive`` and run with ``python -S`` and its directory first on ``sys.path``.

Usage: ``.venv/bin/python benchmarks/episode_reader.py [--handvla CMD] [--timeout 60] [--runs 20]``
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from handvla.episodes import EpisodeFileError, make_synthetic_episode, read_episode_dict, write_episode
from handvla.episodes.crafted import write_crafted

EXAMPLE = (
    Path(__file__).resolve().parents[2]
    / "shared/data/vitra_example/Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"
)
TIME = Path("/usr/bin/time")


def _run(command: list[str], timeout: float) -> tuple[float, float, str, list[str]]:
    """(wall s, peak RSS MiB, exit code, output lines) of ``command``."""
    with_time = TIME.exists()
    argv = [str(TIME), "-v", *command] if with_time else command
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return time.perf_counter() - start, float("nan"), "hang", [f"(killed after {timeout:g} s)"]
    wall = time.perf_counter() - start
    rss_kib = float(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    code = str(proc.returncode)
    if with_time:
        if m := re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", proc.stderr):
            hours, minutes, seconds = m.groups()
            wall = int(hours or 0) * 3600 + int(minutes) * 60 + float(seconds)
        if m := re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr):
            rss_kib = float(m.group(1))
        if m := re.search(r"Command terminated by signal (\d+)", proc.stderr):
            code = f"signal {m.group(1)}"
        elif m := re.search(r"Exit status: (\d+)", proc.stderr):
            code = m.group(1)
    elif rss_kib <= before:  # getrusage keeps the peak over all children: this one was not the largest
        rss_kib = float("nan")
    errors = proc.stderr.split("\tCommand being timed:")[0] if with_time else proc.stderr
    return wall, rss_kib / 1024, code, proc.stdout.splitlines() or errors.strip().splitlines()[-1:] or ["-"]


def _processes(handvla: list[str], files: dict[str, Path], directory: Path, timeout: float) -> None:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"== handvla episodes validate FILE (a fresh process each; {' '.join(handvla)}; load {load})")
    print(
        f"{'case':<26} {'wall s':>7} {'RSS MiB':>8}  {'exit':<10} output (first line; last for the directory)"
    )
    for name, path in [*files.items(), ("(all in one directory)", directory)]:
        wall, rss, code, lines = _run([*handvla, "episodes", "validate", str(path)], timeout)
        shown = (lines[-1] if path == directory else lines[0]) if lines else ""
        shown = shown.replace(str(directory) + os.sep, "")
        print(f"{name:<26} {wall:>7.2f} {rss:>8.0f}  {code:<10} {shown[:150]}")


def _in_process(files: dict[str, Path], runs: int) -> None:
    print("\n== read_episode_dict in-process (best of 3 rounds)")
    for name, path in files.items():
        if name == "fifo":
            continue
        best = float("inf")
        outcome = "read"
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(runs):
                try:
                    read_episode_dict(path)
                except EpisodeFileError:
                    outcome = "refused"
            best = min(best, (time.perf_counter() - start) / runs)
        print(f"{name:<26} {best * 1e3:>8.2f} ms per call ({outcome})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = shutil.which("handvla", path=str(Path(sys.executable).parent)) or "handvla"
    parser.add_argument("--handvla", default=default, help="The command to run (split like a shell).")
    parser.add_argument("--timeout", type=float, default=60.0, help="Seconds before a run is a hang.")
    parser.add_argument("--runs", type=int, default=20, help="Reads per in-process timing round.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp) / "episodes"
        files = {
            "valid (synthetic, 48 T)": write_episode(directory / "valid.npy", make_synthetic_episode(48))
        }
        if EXAMPLE.is_file():
            files["valid (official example)"] = EXAMPLE
        files.update(write_crafted(directory))
        _processes(shlex.split(args.handvla), files, directory, args.timeout)
        _in_process(files, args.runs)


if __name__ == "__main__":
    main()
