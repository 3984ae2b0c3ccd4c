"""voxel_scatter_mean: OpenCL against the torch reference (torch.unique + index_add).

P = 6 x 256 x 256 lifted points (6 views at 256^2), C = 64 and 164 channels; two point sets:
"surfaces" (depth-map-like points on the walls and objects of a room, several points per voxel,
as VolSplat's lifting produces) and "uniform" (nearly one point per voxel, the worst case).
Run: python -m volsplat_cl.bench.voxel [--quick]
"""
from __future__ import annotations

import argparse

import torch

from ..ops import voxel_scatter_mean, voxel_scatter_mean_reference
from . import time_stats
from .tables import rows_to_markdown


def surface_points(n: int, seed: int = 0) -> torch.Tensor:
    """Points on a 4 x 3 x 6 m room's six faces and on spheres, with depth noise."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 2, generator=g)
    face = torch.randint(0, 8, (n,), generator=g)
    pts = torch.empty(n, 3)
    size = torch.tensor([4.0, 3.0, 6.0])
    for f in range(6):
        sel = face == f
        axis, side = f // 2, f % 2
        others = [a for a in range(3) if a != axis]
        pts[sel, axis] = side * size[axis]
        pts[sel, others[0]] = u[sel, 0] * size[others[0]]
        pts[sel, others[1]] = u[sel, 1] * size[others[1]]
    sel = face >= 6  # two spheres
    d = torch.randn(int(sel.sum()), 3, generator=g)
    centre = torch.where((face[sel] == 6)[:, None], torch.tensor([1.5, 2.0, 3.0]),
                         torch.tensor([2.8, 1.0, 4.0]))
    pts[sel] = centre + 0.6 * d / d.norm(dim=1, keepdim=True)
    return pts + 0.005 * torch.randn(n, 3, generator=g)


def away_from_faces(points: torch.Tensor, voxel_size: float, margin: float = 1e-4
                    ) -> torch.Tensor:
    """``points`` with those within ``margin`` voxels of a voxel face moved 2 x ``margin``
    voxels inward (a 1e-6 m nudge at 0.04: the distribution is unchanged)."""
    q = points / voxel_size
    off = q - torch.round(q)  # in [-0.5, 0.5]; +-0.5 on a face
    near = (0.5 - off.abs()) < margin
    return points - torch.where(near, torch.sign(off) * 2 * margin * voxel_size,
                                torch.zeros_like(points))


def run(quick: bool = False):
    torch.set_num_threads(max(1, torch.get_num_threads()))
    n = 6 * 128 * 128 if quick else 6 * 256 * 256
    repeats = 3 if quick else 7
    rows = []
    for layout, pts, vs in (("surfaces", surface_points(n), 0.04),
                            ("uniform", torch.rand(n, 3) * torch.tensor([4.0, 3.0, 6.0]), 0.02)):
        for c in ((64,) if quick else (64, 164)):
            feats = torch.randn(n, c)
            feats_g = feats.clone().requires_grad_(True)
            ref = voxel_scatter_mean_reference(pts, feats, vs)
            got = voxel_scatter_mean(pts, feats, vs, backend="opencl")
            err = float((got.feats - ref.feats).abs().max())
            rel = err / max(1e-30, float(ref.feats.abs().max()))
            same = bool(torch.equal(got.coords, ref.coords))
            up = torch.randn(ref.num_voxels, c)

            def fwd_bwd(backend):
                g = voxel_scatter_mean(pts, feats_g, vs, backend=backend)
                (g.feats * up).sum().backward()
                feats_g.grad = None

            t_ref = time_stats(lambda: voxel_scatter_mean_reference(pts, feats, vs), repeats)
            t_cl = time_stats(lambda: voxel_scatter_mean(pts, feats, vs, backend="opencl"), repeats)
            tb_ref = time_stats(lambda: fwd_bwd("torch"), repeats)
            tb_cl = time_stats(lambda: fwd_bwd("opencl"), repeats)
            rows.append({
                "points": layout, "P": n, "C": c, "voxels": ref.num_voxels,
                "ref fwd ms": t_ref["median_ms"], "cl fwd ms": t_cl["median_ms"],
                "fwd speed-up": t_ref["median_ms"] / t_cl["median_ms"],
                "ref fwd+bwd ms": tb_ref["median_ms"], "cl fwd+bwd ms": tb_cl["median_ms"],
                "fwd+bwd speed-up": tb_ref["median_ms"] / tb_cl["median_ms"],
                "max abs err": err, "max rel err": rel, "same voxels": same,
            })
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    args = parser.parse_args(argv)
    print(rows_to_markdown(run(quick=args.quick)))


if __name__ == "__main__":
    main()
