"""What every command shares: exit codes and turning library errors into messages."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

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


# The VLM endpoint options of every command that captions (flags > config file > environment).
VlmBaseUrl = Annotated[str | None, typer.Option(help="OpenAI-compatible endpoint (or OPENAI_BASE_URL).")]
VlmModel = Annotated[str | None, typer.Option(help="VLM model name (or HANDVLA_VLM_MODEL).")]
VlmApiKey = Annotated[str | None, typer.Option(help="API key (or OPENAI_API_KEY).")]
VlmConfig = Annotated[Path | None, typer.Option(help="A JSON/YAML file with base_url, model, api_key.")]
