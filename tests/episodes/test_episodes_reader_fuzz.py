"""Fuzzing the episode reader: a few thousand seeded mutations of real episode files.

The cases are read in one subprocess batch (this file run as a script), so a crash shows up as a
failure naming the case rather than as a dead test run. Every case must end as an episode or as an
`EpisodeFileError` whose message is one line starting with the file's path; none may hang (a
generous per-case alarm is only a guard) or take much memory (the worker's peak RSS is bounded).

Mutations: random bytes flipped, overwritten, inserted, duplicated or cut; the argument of a random
opcode set to an extreme (lengths, memo indices, integers: shapes, dtype states); a dangerous opcode
spliced in at an opcode boundary; the ``.npy`` header's version, length or dict rewritten.
"""

from __future__ import annotations

import io
import json
import pickletools
import random
import resource
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handvla.episodes import EpisodeFileError, encode_episode_dict, make_synthetic_episode, read_episode
from handvla.episodes.npy_header import object_scalar_header

SEED = 20260114
CASES = 3000
CASE_ALARM_S = 30  # a hang guard, far above what any case takes
BATCH_TIMEOUT_S = 900  # the same for the whole batch
MAX_RSS_MIB = 400  # the worker with numpy and handvla imported takes well under half of this


def _seed_files() -> list[bytes]:
    """Episode files as we write them (protocol 3) and as ``np.save`` writes them (protocol 4)."""
    seeds = []
    for frames, seed, both in ((3, 0, True), (6, 1, False), (12, 2, True)):
        data = make_synthetic_episode(frames, seed=seed, both_hands=both).to_dict()
        seeds.append(encode_episode_dict(data))
        buffer = io.BytesIO()
        array = np.empty((), dtype=object)
        array[()] = data
        np.save(buffer, array, allow_pickle=True)
        seeds.append(buffer.getvalue())
    return seeds


_EXTREMES = (0, 1, 0xFF, 0x7F, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 1 << 28, 1 << 31)
# Opcodes that, spliced into a stream, ask for something dangerous: memo slot 2^28, NEWOBJ, REDUCE,
# BUILD, a persistent id, a huge BINBYTES, a deep tuple chain, a global, MARK floods, a long frame.
_SPLICES = (
    b"r\x00\x00\x00\x10",
    b"\x81",
    b"R",
    b"b",
    b"Q",
    b"B\xff\xff\xff\x7f",
    b")" + b"\x85" * 5000,
    b"cnumpy\nndarray\n",
    b"(" * 2000,
    b"\x95\xff\xff\xff\xff\xff\xff\xff\x7f",
)


def _flip(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    for _ in range(rng.randint(1, 8)):
        data[rng.randrange(len(data))] = rng.randrange(256)


def _overwrite(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    start = rng.randrange(len(data))
    data[start : start + rng.randint(1, 64)] = rng.randbytes(rng.randint(1, 64))


def _insert(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    at = rng.randrange(len(data))
    data[at:at] = rng.randbytes(rng.randint(1, 32))


def _duplicate(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    start = rng.randrange(len(data))
    span = data[start : start + rng.randint(1, 256)]
    at = rng.randrange(len(data))
    data[at:at] = span


def _cut(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    del data[rng.randrange(len(data)) :]


def _extreme_argument(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    """Set the argument bytes of one opcode (a length, memo index, integer) to an extreme value."""
    candidates = [(pos, size) for pos, size in ops if 1 <= size <= 8]
    if not candidates:
        return
    pos, size = rng.choice(candidates)
    value = rng.choice(_EXTREMES) & ((1 << (8 * size)) - 1)
    data[pos + 1 : pos + 1 + size] = value.to_bytes(size, "little")


def _splice(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    pos, _ = rng.choice(ops)
    data[pos:pos] = rng.choice(_SPLICES)


def _header(rng: random.Random, data: bytearray, ops: list[tuple[int, int]]) -> None:
    """Rewrite the header: version byte, length field, or the dict (descr / shape / order)."""
    choice = rng.randrange(3)
    if choice == 0:
        data[6] = rng.choice((0, 1, 2, 3, 4, 255))
    elif choice == 1:
        data[8:10] = rng.choice(_EXTREMES).to_bytes(4, "little")[:2]
    else:
        descr = rng.choice(("|O", "<f8", "|V2147483647", "O", "<U1000000", "x"))
        shape = rng.choice(("()", "(1,)", "(2147483647, 2147483647)", "(-1,)", "'a'"))
        order = rng.choice(("False", "True", "1"))
        text = f"{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}"
        length = len(object_scalar_header()) - 10
        data[10 : 10 + length] = text.ljust(length - 1).encode()[: length - 1] + b"\n"


_MUTATIONS: tuple[Callable[[random.Random, bytearray, list[tuple[int, int]]], None], ...] = (
    _flip,
    _overwrite,
    _insert,
    _duplicate,
    _cut,
    _extreme_argument,
    _extreme_argument,
    _splice,
    _splice,
    _header,
)


def _opcode_layout(data: bytes) -> list[tuple[int, int]]:
    """(position, argument size) of each opcode of the file's pickle."""
    header = len(object_scalar_header())
    ops = list(pickletools.genops(data[header:]))
    ends = [pos for _, _, pos in ops[1:]] + [len(data) - header]
    return [(header + pos, end - pos - 1) for (_, _, pos), end in zip(ops, ends, strict=True)]


def _cases(seed: int, count: int) -> list[tuple[str, bytes]]:
    """``count`` (description, file bytes) cases, the same for the same seed."""
    rng = random.Random(seed)
    seeds = [(data, _opcode_layout(data)) for data in _seed_files()]
    out = []
    for _ in range(count):
        original, ops = rng.choice(seeds)
        data = bytearray(original)
        names = []
        for _ in range(rng.randint(1, 3)):
            mutation = rng.choice(_MUTATIONS)
            mutation(rng, data, ops)
            names.append(mutation.__name__.strip("_"))
        out.append(("+".join(names), bytes(data)))
    return out


class _Hang(BaseException):
    """Raised by the per-case alarm (a BaseException, so that no ``except Exception`` swallows it)."""


def _alarm(signum: int, frame: object) -> None:
    raise _Hang


def _worker(seed: int, count: int, directory: Path) -> None:
    """Read every case, printing one JSON line each, then the peak RSS."""
    signal.signal(signal.SIGALRM, _alarm)
    for i, (what, data) in enumerate(_cases(seed, count)):
        path = directory / f"case-{i:05d}.npy"
        path.write_bytes(data)
        signal.alarm(CASE_ALARM_S)
        try:
            read_episode(path)
            result = {"outcome": "episode"}
        except _Hang:
            result = {"outcome": "hang"}
        except EpisodeFileError as err:
            result = {"outcome": "refused", "message": str(err), "path": str(path)}
        except BaseException as err:  # anything else is a failure of the reader: report it
            result = {"outcome": f"escaped {type(err).__name__}", "message": str(err)[:300]}
        finally:
            signal.alarm(0)
        path.unlink()
        print(json.dumps({"case": i, "what": what, **result}), flush=True)
    print(json.dumps({"rss_mib": _peak_rss_mib()}), flush=True)


def _peak_rss_mib() -> float:
    """This process's peak RSS since it started. Linux's ``ru_maxrss`` carries over the peak of the
    process image before ``exec`` (for a child of a large pytest process, that process's RSS), so the
    high-water mark of the current address space (``VmHWM``) is read where there is one."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_mutated_episodes_are_read_or_refused_cleanly(tmp_path: Path):
    proc = subprocess.run(
        [sys.executable, __file__, str(SEED), str(CASES), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=BATCH_TIMEOUT_S,
        check=False,
    )
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    results = [line for line in lines if "case" in line]
    if proc.returncode != 0:
        crashed = len(results)
        what = _cases(SEED, crashed + 1)[crashed][0]
        raise AssertionError(
            f"the reader died on case {crashed} ({what}), exit code {proc.returncode}: {proc.stderr[-2000:]}"
        )
    assert len(results) == CASES
    bad = [r for r in results if r["outcome"] not in ("episode", "refused")]
    assert not bad, bad[:5]
    for r in results:
        if r["outcome"] == "refused":
            message = r["message"]
            assert message.startswith(f"{r['path']}: ") and "\n" not in message, r
            assert len(message) < 600, r
    outcomes = {r["outcome"] for r in results}
    assert outcomes == {"episode", "refused"}  # some mutations keep a valid episode, most do not
    assert lines[-1]["rss_mib"] < MAX_RSS_MIB


if __name__ == "__main__":
    _worker(int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]))
