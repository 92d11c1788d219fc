"""What every command shares: exit codes and turning library errors into messages."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import typer

EXIT_INVALID = 1  # some input failed validation
EXIT_ERROR = 2  # the command could not run (bad input, unreadable file, ...)


@contextlib.contextmanager
def clean_errors() -> Iterator[None]:
    """Turn the library's errors (all ValueErrors) and OS errors into a message and exit code 2."""
    try:
        yield
    except (ValueError, OSError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(EXIT_ERROR) from None
