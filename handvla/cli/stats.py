"""`handvla stats ...`: normalisation statistics of datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from handvla.cli.common import clean_errors

app = typer.Typer(no_args_is_help=True, add_completion=False, help="Normalisation statistics.")


@app.command("compute")
def stats_compute(
    dataset: Annotated[
        Path, typer.Argument(help="A dataset directory, an official root, or episode files' dir.")
    ],
    out: Annotated[Path, typer.Option(help="Where to write the statistics JSON (official layout).")],
    seed: Annotated[int, typer.Option(help="Seed of the random caption choices and the subsample.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes (1: in this process).")] = 1,
    subsample: Annotated[
        float, typer.Option(help="Fraction of the episodes of each dataset, a seeded subset (1: all).")
    ] = 1.0,
    virtual_camera: Annotated[
        bool,
        typer.Option(
            help="See each sample through a random training virtual camera first, as the official "
            "statistics (several times slower; --no-virtual-camera leaves the camera rotations out)."
        ),
    ] = True,
) -> None:
    """Per-hand mean / std of actions and states over every sample (flips in expectation, the
    training virtual camera unless --no-virtual-camera), streamed episode by episode over
    ``--workers`` processes."""
    from handvla.actions.normalization import combine_statistics
    from handvla.data.sources import open_sources
    from handvla.data.statistics import source_statistics

    with clean_errors():
        sources = open_sources(dataset)
        per_source = [
            source_statistics(
                source, fraction=subsample, seed=seed, workers=workers, virtual_camera=virtual_camera
            )
            for source in sources
        ]
        if len(per_source) == 1:
            stats = per_source[0]
        else:
            stats = combine_statistics(per_source, [len(s) for s in sources], dataset_name=dataset.name)
        stats.save(out)
    typer.echo(f"wrote {out}: {stats.kind} statistics of {', '.join(s.name for s in sources)}")
