"""Where a model runs and in which floating-point type: the ``--device`` / ``--dtype`` values of
``predict``, ``serve``, ``eval offline`` and ``bench grasp``, checked before anything is loaded.

``--device``: ``auto`` (the current CUDA device when ``torch.cuda.is_available()``, else the CPU),
``cpu``, ``cuda`` or ``cuda:N``. The library also takes ``meta`` (shapes and dtypes only, no
weights read: for inspecting a model's layout without its memory). ``--dtype``: ``float32`` (the
official inference), ``bfloat16`` or ``float16``; see `handvla.model.vla.VLA.set_precision` for
which parts follow it.

Importing this module does not import torch (the CLI reads its names for ``--help``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

DEVICE_CHOICES = "auto|cpu|cuda|cuda:N"
DTYPE_NAMES = ("float32", "bfloat16", "float16")  # torch attribute names: torch.float32, ...
DEFAULT_DEVICE = "auto"
DEFAULT_DTYPE = "float32"
# the hint of every CUDA memory error: half the bytes of float32 weights
MEMORY_HINT = "try --dtype bfloat16 (half the weight memory of float32) or a device with more free memory"


class DeviceError(ValueError):
    """A device or dtype that cannot be used here (no CUDA, no such GPU, out of device memory)."""


def resolve_device(spec: str | torch.device | None = DEFAULT_DEVICE) -> torch.device:
    """The device ``spec`` names (None = ``auto``), or `DeviceError` saying why it cannot be used.

    ``auto`` is ``cuda:<current>`` when CUDA is available, else ``cpu``. A ``cuda`` request on a
    machine (or a torch build) without CUDA fails here, before a model is read, instead of deep in
    the first tensor copy.
    """
    import torch

    if spec is None or spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, TypeError):
        raise DeviceError(f"unknown device {spec!r}; use {DEVICE_CHOICES}") from None
    if device.type in ("cpu", "meta"):
        return torch.device(device.type)
    if device.type != "cuda":
        raise DeviceError(f"unsupported device {spec!r}; use {DEVICE_CHOICES}")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise DeviceError(
            f"device {spec!r} asked for CUDA, but torch.cuda.is_available() is False (torch "
            f"{torch.__version__}, {build}); use --device cpu, or install a CUDA build of torch"
        )
    count = torch.cuda.device_count()
    index = torch.cuda.current_device() if device.index is None else device.index
    if index >= count:
        raise DeviceError(
            f"device {spec!r}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}"
        )
    return torch.device("cuda", index)


def resolve_dtype(spec: str | torch.dtype | None = DEFAULT_DTYPE) -> torch.dtype:
    """The dtype ``spec`` names (None = ``float32``), or `DeviceError` listing the choices."""
    import torch

    choices = {name: getattr(torch, name) for name in DTYPE_NAMES}
    if spec is None:
        return choices[DEFAULT_DTYPE]
    if isinstance(spec, torch.dtype):
        if spec not in choices.values():
            raise DeviceError(f"unsupported dtype {spec}; use {'|'.join(DTYPE_NAMES)}")
        return spec
    if spec not in choices:
        raise DeviceError(f"unknown dtype {spec!r}; use {'|'.join(DTYPE_NAMES)}")
    return choices[spec]


def check_dtype_on_device(dtype: torch.dtype, device: torch.device) -> None:
    """`DeviceError` when ``device`` cannot compute in ``dtype`` (bfloat16 on a pre-Ampere GPU)."""
    import torch

    if device.type == "cuda" and dtype == torch.bfloat16 and not torch.cuda.is_bf16_supported():
        name = torch.cuda.get_device_name(device)
        raise DeviceError(f"{device} ({name}) does not support bfloat16; use --dtype float16 or float32")


def resolve(
    device: str | torch.device | None, dtype: str | torch.dtype | None
) -> tuple[torch.device, torch.dtype]:
    """`resolve_device` and `resolve_dtype` together, with `check_dtype_on_device`."""
    dev, dt = resolve_device(device), resolve_dtype(dtype)
    check_dtype_on_device(dt, dev)
    return dev, dt


def out_of_memory_error(device: torch.device, doing: str, exc: BaseException) -> DeviceError:
    """A `DeviceError` for a CUDA out-of-memory ``exc`` raised while ``doing`` (e.g. "loading DIR"),
    with the device's free / total memory and what torch holds (GiB) and `MEMORY_HINT`."""
    import torch

    figures = ""
    if device.type == "cuda" and torch.cuda.is_available():
        free, total = torch.cuda.mem_get_info(device)
        held = torch.cuda.memory_reserved(device)
        gib = 1 << 30
        figures = (
            f" ({device}: {free / gib:.2f} GiB free of {total / gib:.2f} GiB, "
            f"{held / gib:.2f} GiB reserved by this process)"
        )
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return DeviceError(f"out of device memory while {doing}{figures}: {first}; {MEMORY_HINT}")
