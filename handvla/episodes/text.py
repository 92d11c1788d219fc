"""Captions of an episode: the ``text`` / ``text_rephrase`` structure and its checks.

``text = {'left': [(caption, (start, end)), ...], 'right': [...]}`` and ``text_rephrase`` the same
with a list of rephrasings in place of each caption (one entry per caption, same ranges). Ranges
are half-open ``[start, end)`` episode frames, ``0 <= start <= end <= T`` (``(0, 0)``: never
active); the integers may be Python or numpy ints (the official example mixes both).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from handvla.actions.layout import SIDES
from handvla.episodes._checks import is_int
from handvla.episodes.errors import EpisodeError


@dataclass(frozen=True)
class Caption:
    """One caption of a hand: active on the half-open episode frame range ``[start, end)``."""

    text: str
    start: int
    end: int
    rephrasings: tuple[str, ...] = ()

    def active(self, frame: int) -> bool:
        """Whether the caption covers episode frame ``frame``."""
        return self.start <= frame < self.end


def _check_range(field: str, value: Any, T: int) -> tuple[int, int]:
    if not isinstance(value, tuple | list) or len(value) != 2 or not all(is_int(v) for v in value):
        raise EpisodeError(field, f"expected a frame range (start, end) of two integers, got {value!r}")
    start, end = int(value[0]), int(value[1])
    if not 0 <= start <= end <= T:
        raise EpisodeError(
            field, f"range ({start}, {end}) is not half-open inside the episode: 0 <= start <= end <= {T}"
        )
    return start, end


def _check_entries(field: str, entries: Any, T: int, rephrase: bool) -> list[tuple[int, int]]:
    if not isinstance(entries, list):
        raise EpisodeError(field, f"expected a list of entries, got {type(entries).__name__}")
    ranges = []
    for i, entry in enumerate(entries):
        where = f"{field}[{i}]"
        if not isinstance(entry, tuple | list) or len(entry) != 2:
            raise EpisodeError(where, f"expected (caption, (start, end)), got {entry!r}")
        caption, frames = entry
        if rephrase:
            if not isinstance(caption, list | tuple) or not all(isinstance(s, str) for s in caption):
                raise EpisodeError(where, f"expected a list of rephrasings (strings), got {caption!r}")
        elif not isinstance(caption, str):
            raise EpisodeError(where, f"expected a caption string, got {caption!r}")
        ranges.append(_check_range(where, frames, T))
    return ranges


def check_text(text: Any, text_rephrase: Any, T: int) -> None:
    """Check ``text`` and ``text_rephrase`` of an episode of ``T`` frames (raises `EpisodeError`)."""
    for name, value in (("text", text), ("text_rephrase", text_rephrase)):
        if not isinstance(value, dict):
            raise EpisodeError(
                name, f"expected a dict {{'left': [...], 'right': [...]}}, got {type(value).__name__}"
            )
        unknown = set(value) - set(SIDES)
        if unknown:
            raise EpisodeError(name, f"unexpected keys {sorted(map(str, unknown))} (only 'left' and 'right')")
        for side in SIDES:
            if side not in value:
                raise EpisodeError(name, f"missing key {side!r} (use an empty list for no captions)")
    for side in SIDES:
        ranges = _check_entries(f"text.{side}", text[side], T, rephrase=False)
        rephrase_ranges = _check_entries(f"text_rephrase.{side}", text_rephrase[side], T, rephrase=True)
        if len(ranges) != len(rephrase_ranges):
            raise EpisodeError(
                f"text_rephrase.{side}",
                f"has {len(rephrase_ranges)} entries but text.{side} has {len(ranges)} (one per caption)",
            )
        for i, (a, b) in enumerate(zip(ranges, rephrase_ranges, strict=True)):
            if a != b:
                raise EpisodeError(f"text_rephrase.{side}[{i}]", f"range {b} differs from the caption's {a}")
