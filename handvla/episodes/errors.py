"""Errors of the episode format: one for a bad record, one for a bad file (it names the file)."""

from __future__ import annotations

from pathlib import Path

MAX_QUOTED_CHARS = 200  # text quoted inside a reason is cut here, so every reason stays one short line


def shorten(text: str) -> str:
    """``text`` on one line (whitespace runs become one space), cut to `MAX_QUOTED_CHARS`."""
    text = " ".join(text.split())
    return text if len(text) <= MAX_QUOTED_CHARS else text[: MAX_QUOTED_CHARS - 3] + "..."


def one_line(err: BaseException) -> str:
    """``Type: message`` of ``err`` (``Type`` alone without a message), `shorten`-ed (to quote it in a
    reason)."""
    message = str(err)
    return shorten(f"{type(err).__name__}: {message}" if message else type(err).__name__)


class EpisodeError(ValueError):
    """An episode record (or a part of it) breaks the VITRA-1M format.

    ``field`` is the dotted name of the offending field (``"right.hand_pose"``, ``"text"``), or
    ``""`` when the problem is not about one field; ``problem`` says what is wrong.
    """

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}" if field else problem)

    def within(self, prefix: str) -> EpisodeError:
        """The same error with ``prefix.`` put before the field name (for nested records)."""
        return EpisodeError(f"{prefix}.{self.field}" if self.field else prefix, self.problem)


class EpisodeFileError(EpisodeError):
    """A file could not be read (or written) as an episode; the message starts with its path."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        ValueError.__init__(self, f"{path}: {reason}")
        self.field = ""
        self.problem = reason
