"""Helpers the tests and the benchmarks share (as gsplat's _helper.py): error measures of a
result against its reference. Both import this module; it imports nothing of theirs."""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import torch


def max_errors(got: Sequence[Optional[torch.Tensor]],
               want: Sequence[Optional[torch.Tensor]]) -> Tuple[float, float]:
    """(max abs error, max over tensors of max|err| / max|ref|) of got against want, in fp64.
    Pairs with a None or an empty reference are skipped; a nonzero error against an all-zero
    reference is an infinite relative error."""
    abs_err, rel_err = 0.0, 0.0
    for g, w in zip(got, want):
        if g is None or w is None or w.numel() == 0:
            continue
        e = float((g.detach().double() - w.detach().double()).abs().max())
        scale = float(w.detach().double().abs().max())
        abs_err = max(abs_err, e)
        rel_err = max(rel_err, e / scale if scale > 0 else (0.0 if e == 0 else math.inf))
    return abs_err, rel_err


def relative_error(got: Sequence[Optional[torch.Tensor]],
                   want: Sequence[Optional[torch.Tensor]]) -> float:
    """The worst tensor's max|err| / max|ref| (see :func:`max_errors`)."""
    return max_errors(got, want)[1]


def assert_close_scaled(got: Optional[torch.Tensor], want: Optional[torch.Tensor], rtol: float,
                        what: str = "") -> None:
    """|got - want| <= rtol * max|want| (sums of many terms in another order than the
    reference's); rtol is absolute where the reference is all zero. A None (an input that does
    not reach the output) must be None on both sides."""
    if got is None or want is None:
        assert got is None and want is None, what
        return
    scale = float(want.detach().abs().max()) if want.numel() else 0.0
    scale = scale or 1.0
    err = float((got.detach() - want.detach()).abs().max()) if want.numel() else 0.0
    assert err <= rtol * scale, f"{what}: max abs error {err:.3g} > {rtol:g} * {scale:.3g}"
