"""Comparison tolerances derived from the arithmetic instead of picked by hand.

Two evaluations of the same formula that differ only in the order of floating-point operations
(batching, padding, caching, BLAS blocking, thread count) differ by a few units in the last place of
the largest magnitude per pass through a layer, and every dependent step can carry that forward. The
bound here is ``growth · eps(dtype) · max|expected|`` with ``growth = PER_PASS · passes``, ``passes``
counted from the structure of the computation by each test. The comparisons run in float64 where the
code allows it, so the bound sits orders of magnitude below the effect of any real bug and orders of
magnitude above any reordering of the sums, whichever BLAS runs them.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Rounding steps per pass of a layer that can compound: the reductions over a hidden dimension
# (matmul, softmax, norm) and the elementwise chain around them, each a few ulps, with headroom.
PER_PASS = 64


def rounding_atol(expected: Tensor, passes: float, dtype: torch.dtype | None = None) -> float:
    """``PER_PASS · passes · eps(dtype) · max|expected|``: absolute, in ``expected``'s units; ``dtype``
    is the one the compared computation ran in (``expected``'s by default)."""
    eps = torch.finfo(dtype or expected.dtype).eps
    return PER_PASS * passes * eps * expected.abs().max().item()


def assert_equal_up_to_rounding(actual: Tensor, expected: Tensor, passes: float) -> None:
    """``actual`` equals ``expected`` up to the rounding of ``actual``'s dtype (`rounding_atol`); a
    float32 result may be checked against a float64 reference."""
    atol = rounding_atol(expected, passes, actual.dtype)
    torch.testing.assert_close(actual.to(expected.dtype), expected, rtol=0, atol=atol)
