"""`single_thread`: nested and concurrent blocks restore torch's thread count. `InferenceLinear`'s
lower-precision options stay within the bound their rounding allows."""

import threading

import pytest
import torch
from torch import nn

from handvla.model.dit_layers import InferenceLinear, single_thread

CPU = torch.device("cpu")


def test_single_thread_restores_the_count_when_nested_and_concurrent():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with single_thread(CPU):
            assert torch.get_num_threads() == 1
            with single_thread(CPU):
                assert torch.get_num_threads() == 1
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        inside, release = threading.Barrier(3), threading.Event()

        def block():
            with single_thread(CPU):
                inside.wait(10)
                release.wait(10)

        threads = [threading.Thread(target=block) for _ in range(2)]
        for t in threads:
            t.start()
        inside.wait(10)  # both blocks open at once
        release.set()
        for t in threads:
            t.join(10)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _linear_and_input(seed: int = 0) -> tuple[nn.Linear, torch.Tensor]:
    torch.manual_seed(seed)
    linear = nn.Linear(96, 40)
    return linear, torch.randn(36, 96)


def test_bfloat16_linear_within_its_rounding_bound():
    """Weights and inputs rounded to bfloat16 (relative error <= 2^-8 each), products summed in float32:
    each output is off by at most sum_j |w_ij x_j| * (2 * 2^-8 + 2^-16) plus float32 accumulation."""
    linear, x = _linear_and_input()
    ref = (x.double() @ linear.weight.double().T + linear.bias.double()).float()
    out = InferenceLinear(linear, 36, "bfloat16")(x)
    unit = 2.0**-8  # bfloat16's unit roundoff (8 significant bits)
    magnitude = x.abs().double() @ linear.weight.abs().double().T
    bound = magnitude * (2 * unit + unit**2) + 96 * torch.finfo(torch.float32).eps * (magnitude + 1)
    err = (out.double() - ref.double()).abs()
    assert out.dtype == torch.float32 and bool((err <= bound).all())
    assert err.max() > 0  # really rounded, not the float32 path


def test_int8_linear_within_its_quantisation_bound():
    """Weights quantised per output row (step max|w_i| / 127), activations per call (uint8 over
    [min, max], step (max - min) / 255): each output is off by at most
    sum_j (|dw_ij| |x_j| + |w_ij| |dx_j| + |dw_ij| |dx_j|) with |dw| <= step_w / 2, |dx| <= step_x / 2."""
    linear, x = _linear_and_input(1)
    ref = x.double() @ linear.weight.double().T + linear.bias.double()
    out = InferenceLinear(linear, 36, "int8")(x)
    w = linear.weight.double()
    dw = (w.abs().amax(dim=1, keepdim=True) / 127 / 2).expand_as(w)
    lo, hi = min(float(x.min()), 0.0), max(float(x.max()), 0.0)  # the quantised range holds 0
    dx = (hi - lo) / 255 / 2
    bound = x.abs().double() @ dw.T + dx * w.abs().sum(1) + dx * dw.sum(1)
    bound = bound + 96 * torch.finfo(torch.float32).eps * (x.abs().double() @ w.abs().T + 1)
    err = (out.double() - ref).abs()
    assert bool((err <= bound).all())
    assert err.max() > 0


def test_inference_linear_refuses_an_unknown_precision():
    linear, _ = _linear_and_input()
    with pytest.raises(ValueError, match="unknown linear precision 'int4'"):
        InferenceLinear(linear, 36, "int4")
