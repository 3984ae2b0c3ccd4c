"""Benchmark: OpenCL tiled rasterizer vs the vectorised torch reference, measured in one run.

    python -m volsplat_cl.bench.rasterize [--quick] [--no-torch]

Per configuration (Gaussians, image size, cameras; SH degree 3): median forward and
forward+backward times of both backends, their ratio, the max error of the OpenCL image
(|ΔRGB|, against the torch reference) and of the gradients (max |Δ| / max |ref| over means,
quats, scales, opacities, SH), Gaussian-pixel alpha evaluations per second, and what skipping
saved: culled Gaussians, tile-Gaussian pairs against the bounding box of the alpha ellipse and
against gsplat's 3.33-sigma square, pixels stopped early, alpha evaluations against evaluating
every pixel of every touched tile. A "garden"-sized scene (111,785 Gaussians, 648x420, the
size of gsplat's test scene; synthetic here, no data download) checks the < 0.5 s target.
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Dict, List

import torch

from ..ops import rasterization, rasterization_torch
from . import time_stats

GRID = [(n, res, cams) for n in (10_000, 100_000) for res in (256, 512) for cams in (1, 4)]
QUICK = [(10_000, 256, 1), (100_000, 512, 1)]
GARDEN = (111_785, 648, 420)
SH_DEGREE = 3


def make_scene(n: int, width: int, height: int, cams: int, seed: int = 0):
    """Gaussians in a slab filling the views, log-normal sizes (a few pixels, a long tail)."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([3.2, 3.2 * height / width, 2.0])
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.6) * 0.012 * (100_000 / n) ** 0.5
    quats = torch.randn(n, 4, generator=g)
    opacities = torch.sigmoid(torch.randn(n, generator=g) * 2)
    sh = torch.randn(n, (SH_DEGREE + 1) ** 2, 3, generator=g) * 0.2
    viewmats = torch.eye(4).repeat(cams, 1, 1)
    viewmats[:, 2, 3] = 3.5
    viewmats[:, 0, 3] = torch.linspace(-0.2, 0.2, cams)
    f = 0.9 * width
    Ks = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]).repeat(cams, 1, 1)
    return [means, quats, scales, opacities, sh, viewmats, Ks]


def _run(fn, scene, width, height, backward: bool, seed: int = 1):
    leaves = [t.clone().requires_grad_(backward) if i < 5 else t for i, t in enumerate(scene)]
    with torch.set_grad_enabled(backward):
        render, alphas, meta = fn(*leaves, width, height, sh_degree=SH_DEGREE)
        if backward:
            gen = torch.Generator().manual_seed(seed)
            w = torch.randn(render.shape, generator=gen)
            ((render * w).sum() + alphas.sum()).backward()
    grads = [t.grad for t in leaves[:5]] if backward else None
    return render.detach(), grads, meta


def _median_time(fn, repeats: int) -> float:
    """Median wall time in seconds; callers warm up first."""
    return time_stats(fn, repeats, warmup=0)["median_ms"] / 1e3


def _gsplat_square_pairs(meta, tile: int) -> int:
    """Tile pairs of gsplat's classic radius ceil(3.33 sqrt(lambda_max)), no opacity term."""
    conics, valid = meta["conics"], meta["valid"]
    a, b, c = conics.unbind(-1)
    det = (a * c - b * b).clamp_min(1e-30)
    ca, cb, cc = c / det, -b / det, a / det  # covariance = inverse conic
    mid = 0.5 * (ca + cc)
    lam = mid + torch.sqrt((mid * mid - (ca * cc - cb * cb)).clamp_min(0.01))
    radius = torch.ceil(3.33 * torch.sqrt(lam))
    m = meta["means2d"]
    tx0 = torch.floor((m[..., 0] - radius) / tile).clamp(min=0)
    tx1 = torch.ceil((m[..., 0] + radius) / tile).clamp(max=meta["tile_width"])
    ty0 = torch.floor((m[..., 1] - radius) / tile).clamp(min=0)
    ty1 = torch.ceil((m[..., 1] + radius) / tile).clamp(max=meta["tile_height"])
    count = ((tx1 - tx0).clamp_min(0) * (ty1 - ty0).clamp_min(0)) * valid
    return int(count.sum())


def bench_one(n: int, width: int, height: int, cams: int, reps: int, torch_reps: int,
              with_torch: bool) -> Dict[str, object]:
    scene = make_scene(n, width, height, cams)
    ocl = lambda *a, **k: rasterization(*a, backend="opencl", **k)  # noqa: E731
    _run(ocl, scene, width, height, True)  # warm-up (kernel builds)
    img, grads, meta = _run(ocl, scene, width, height, True)
    t_fwd = _median_time(lambda: _run(ocl, scene, width, height, False), reps)
    t_fb = _median_time(lambda: _run(ocl, scene, width, height, True), reps)
    row: Dict[str, object] = dict(
        gaussians=n, size=f"{width}x{height}", cams=cams, ocl_fwd_s=t_fwd, ocl_fwdbwd_s=t_fb,
        evals_per_s=meta["gaussian_pixel_evals"] / t_fwd, culled=meta["n_culled"],
        pairs=meta["n_pairs"], pairs_bbox=meta["n_pairs_bbox"],
        pairs_gsplat_square=_gsplat_square_pairs(meta, meta["tile_size"]),
        stopped_early=meta["pixels_stopped_early"], evals=meta["gaussian_pixel_evals"],
        evals_full_tiles=meta["n_pairs_bbox"] * meta["tile_size"] ** 2,
        empty_tiles=meta["empty_tiles"])
    if with_torch:
        # the torch reference is slow: its timed forward+backward runs also give the errors
        t_ref = []
        for _ in range(torch_reps):
            t0 = time.perf_counter()
            ref_img, ref_grads, _ = _run(rasterization_torch, scene, width, height, True)
            t_ref.append(time.perf_counter() - t0)
        row["torch_fwdbwd_s"] = statistics.median(t_ref)
        row["torch_fwd_s"] = _median_time(
            lambda: _run(rasterization_torch, scene, width, height, False), torch_reps)
        row["speedup_fwd"] = row["torch_fwd_s"] / t_fwd
        row["speedup_fwdbwd"] = row["torch_fwdbwd_s"] / t_fb
        err = (img - ref_img).abs()
        row["max_err_img"] = float(err.max())
        # alpha = 1/255 and T = 1e-4 are thresholds: a last-ulp difference in exp can flip one
        # Gaussian at one pixel (a jump of ~1/255); count the pixels that differ by > 1e-4
        row["pixels_err_gt_1e-4"] = int((err.amax(-1) > 1e-4).sum())
        row["max_rel_err_grad"] = max(
            float((g - r).abs().max() / r.abs().max().clamp_min(1e-30))
            for g, r in zip(grads, ref_grads))
    return row


def run(quick: bool = False, with_torch: bool = True, garden: bool = True) -> List[Dict[str, object]]:
    rows = []
    for n, res, cams in (QUICK if quick else GRID):
        rows.append(bench_one(n, res, res, cams, reps=3 if quick else 5,
                              torch_reps=1, with_torch=with_torch))
    if garden:
        n, w, h = GARDEN
        rows.append(bench_one(n, w, h, 1, reps=5, torch_reps=1, with_torch=with_torch and not quick))
    return rows


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two configurations + garden, OpenCL only for garden")
    ap.add_argument("--no-torch", action="store_true", help="skip the torch reference")
    ap.add_argument("--no-garden", action="store_true")
    args = ap.parse_args()
    rows = run(quick=args.quick, with_torch=not args.no_torch, garden=not args.no_garden)
    timing = ["gaussians", "size", "cams", "ocl_fwd_s", "torch_fwd_s", "speedup_fwd",
              "ocl_fwdbwd_s", "torch_fwdbwd_s", "speedup_fwdbwd", "max_err_img",
              "pixels_err_gt_1e-4", "max_rel_err_grad", "evals_per_s"]
    skip = ["gaussians", "size", "cams", "culled", "pairs", "pairs_bbox", "pairs_gsplat_square",
            "empty_tiles", "stopped_early", "evals", "evals_full_tiles"]
    for cols in (timing, skip):
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for r in rows:
            print("| " + " | ".join(_fmt(r.get(c, "-")) for c in cols) + " |")
        print()


if __name__ == "__main__":
    main()
