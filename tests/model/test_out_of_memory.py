"""A CUDA out-of-memory error names the device's memory figures and the bfloat16 hint."""

import pytest
import torch

from handvla.model.devices import MEMORY_HINT, DeviceError, out_of_memory_error

GIB = 1 << 30


def test_out_of_memory_message_has_the_device_figures_and_the_hint(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device: (int(1.5 * GIB), 80 * GIB))
    monkeypatch.setattr(torch.cuda, "memory_reserved", lambda device: 70 * GIB)
    exc = torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB.\nlong advice")
    err = out_of_memory_error(torch.device("cuda", 0), "loading /models/vitra", exc)
    assert isinstance(err, DeviceError) and isinstance(err, ValueError)  # the CLIs print ValueErrors
    message = str(err)
    assert message.startswith("out of device memory while loading /models/vitra (cuda:0: ")
    assert "1.50 GiB free of 80.00 GiB, 70.00 GiB reserved by this process" in message
    assert "Tried to allocate 2.00 GiB." in message and "long advice" not in message
    assert message.endswith(MEMORY_HINT) and "--dtype bfloat16" in message


def test_out_of_memory_message_without_cuda_has_no_figures(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    err = out_of_memory_error(torch.device("cpu"), "predicting", torch.cuda.OutOfMemoryError())
    assert str(err) == f"out of device memory while predicting: OutOfMemoryError; {MEMORY_HINT}"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (real device memory figures)")
def test_out_of_memory_figures_on_a_real_device():
    err = out_of_memory_error(torch.device("cuda", 0), "predicting", torch.cuda.OutOfMemoryError("x"))
    _free, total = torch.cuda.mem_get_info(0)
    assert f"of {total / GIB:.2f} GiB" in str(err)
