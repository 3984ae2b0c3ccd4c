"""Helpers the tests, the benchmarks and the device self-test share (as gsplat's _helper.py):
error measures of a result against its reference, and the sparse sites of surface-like scenes.
They import this module; it imports nothing of theirs."""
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


def surface_coords(n_sites: int, grid: int = 128, seed: int = 0) -> torch.Tensor:
    """[n_sites, 4] int32 unique sites on surfaces (sphere, floor patch, box) in a grid^3."""
    g = torch.Generator().manual_seed(seed)
    pts = []
    m = 6 * n_sites
    d = torch.randn(m, 3, generator=g)
    pts.append(grid * (0.5 + 0.36 * d / d.norm(dim=1, keepdim=True)))      # sphere
    u = torch.rand(m, 2, generator=g)
    pts.append(torch.stack([grid * (0.05 + 0.9 * u[:, 0]), grid * (0.05 + 0.9 * u[:, 1]),
                            torch.full((m,), 0.08 * grid)], 1))            # floor
    f = torch.randint(0, 6, (m,), generator=g)
    u = torch.rand(m, 2, generator=g)
    box = torch.empty(m, 3)
    axis, side = f // 2, (f % 2).float()
    for a in range(3):
        box[:, a] = torch.where(axis == a, side, u[:, (a + 1) % 2 if a != 2 else 0])
    pts.append(grid * (0.12 + 0.3 * box))                                  # box surface
    ijk = torch.cat(pts).round().long().clamp_(0, grid - 1)
    ijk = torch.unique(ijk, dim=0)
    ijk = ijk[torch.randperm(ijk.shape[0], generator=g)[:n_sites]]
    ijk = torch.unique(ijk, dim=0)  # sorted (b, i, j, k) like voxel_scatter_mean's output
    return torch.cat([torch.zeros(ijk.shape[0], 1, dtype=torch.long), ijk], 1).to(torch.int32)
