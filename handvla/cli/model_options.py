"""The ``--device`` / ``--dtype`` options of the commands that load a model for inference (``predict``,
``serve``, ``eval offline``, ``bench grasp``); the values are checked by `handvla.model.devices`."""

from __future__ import annotations

from typing import Annotated

import typer

from handvla.model.devices import DEFAULT_DEVICE, DEFAULT_DTYPE, DEVICE_CHOICES, DTYPE_NAMES

Device = Annotated[
    str,
    typer.Option(help=f"{DEVICE_CHOICES}; auto: the GPU when torch sees CUDA, else the CPU."),
]
Dtype = Annotated[
    str,
    typer.Option(
        help=f"{'|'.join(DTYPE_NAMES)}: the backbone's precision (the FoV MLP and the diffusion action "
        "expert stay float32, as in the official inference)."
    ),
]
__all__ = ["DEFAULT_DEVICE", "DEFAULT_DTYPE", "Device", "Dtype"]
