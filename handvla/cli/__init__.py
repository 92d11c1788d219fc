"""The `handvla` command line: thin layers over library functions."""

from __future__ import annotations

import typer

from handvla.cli import episodes, model, stats

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
app.add_typer(episodes.app, name="episodes")
app.add_typer(stats.app, name="stats")
app.add_typer(model.app, name="model")


def main() -> None:
    app()
