"""Benchmark: plane-sweep cost volume, OpenCL vs the MVSplat-style torch reference.

Settings of issue 3 (6 views, each the reference of one batch row matched against its 2
nearest views, as MVSplat flattens (batch, view)):
  * scale 1: C=128, 64x64 features, D=128 candidates shared per view;
  * scale 2: C=128, 128x128 features, D=32 per-pixel candidates around a previous estimate.
Forward and forward+backward (gradients to both feature tensors), medians over repeats after a
warm-up, both backends in the same run. Errors are max |opencl - reference| against the float32
reference, absolute and relative to max |reference|, for the cost and for the two feature
gradients; the ``*_fp64`` columns are the relative errors of the OpenCL / the torch float32
results against the float64 reference (the tie-breaker). Peak memory is the growth of the process's peak
resident set (VmHWM, reset through /proc/self/clear_refs) over one call, measured after the
OpenCL buffer pool was emptied and malloc_trim handed freed heap memory back: it counts torch tensors, OpenCL buffers and driver scratch alike
(inputs and the float32 features exist before the call and are not counted).

    python -m volsplat_cl.bench.cost_volume [--quick]
"""
from __future__ import annotations

import argparse
import math
from typing import Dict, List

import torch

from ..ops.cost_volume import (inverse_depth_candidates, plane_sweep_cost_volume,
                               plane_sweep_cost_volume_reference)
from . import peak_rss_growth_mib, time_stats


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    theta = float(axis_angle.norm())
    if theta == 0:
        return torch.eye(3, dtype=torch.float64)
    k = axis_angle / theta
    kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def make_views(views: int, sources: int, h: int, w: int, seed: int = 0):
    """A smooth RealEstate-like path of ``views`` cameras; each view is matched against its
    ``sources`` nearest views. Returns K_ref [V,3,3], K_src [V,S,3,3], ref_to_src [V,S,4,4]."""
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * h, h / 2], [0, 0, 1]], dtype=torch.float64)
    world_to_cam = []
    for v in range(views):
        R = _rotation(torch.tensor([0.0, 0.05 * v, 0.0], dtype=torch.float64)
                      + 0.01 * torch.randn(3, generator=gen, dtype=torch.float64))
        centre = torch.tensor([0.15 * v, 0.02 * math.sin(v), 0.1 * v], dtype=torch.float64)
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = R
        m[:3, 3] = -R @ centre
        world_to_cam.append(m)
    world_to_cam = torch.stack(world_to_cam)
    centres = torch.linalg.inv(world_to_cam)[:, :3, 3]
    dist = torch.cdist(centres, centres) + torch.eye(views, dtype=torch.float64) * 1e9
    nearest = dist.argsort(1)[:, :sources]
    ref_to_src = world_to_cam[nearest] @ torch.linalg.inv(world_to_cam)[:, None]
    return K.expand(views, 3, 3).clone(), K.expand(views, sources, 3, 3).clone(), ref_to_src


def make_setting(name: str, views: int, sources: int, channels: int, h: int, w: int,
                 depths: int, per_pixel: bool, seed: int = 0) -> Dict:
    gen = torch.Generator().manual_seed(seed)
    K_ref, K_src, ref_to_src = make_views(views, sources, h, w, seed)
    near = torch.full((views,), 0.5, dtype=torch.float64)
    far = torch.full((views,), 20.0, dtype=torch.float64)
    if per_pixel:
        # coarse-to-fine: candidates within +-10% inverse depth of a previous estimate
        prev = 2.0 + torch.rand(views, 1, h, w, generator=gen, dtype=torch.float64)
        steps = torch.linspace(-0.1, 0.1, depths, dtype=torch.float64)[None, :, None, None]
        cand = 1.0 / ((1.0 / prev) * (1.0 + steps))
    else:
        cand = inverse_depth_candidates(near, far, depths)
    ref = torch.randn(views, channels, h, w, generator=gen, dtype=torch.float64)
    src = torch.randn(views, sources, channels, h, w, generator=gen, dtype=torch.float64)
    return dict(name=name, args=(ref, src, K_ref, K_src, ref_to_src, cand),
                shape=f"V={views} S={sources} C={channels} {h}x{w} D={depths}"
                      f"{' per-pixel' if per_pixel else ''}")


def _as(args, dtype):
    return tuple(a.to(dtype) for a in args)


def _median_time(fn, repeats: int) -> float:
    """Median wall time in seconds; callers warm up first."""
    return time_stats(fn, repeats, warmup=0)["median_ms"] / 1e3


def _fwd(op, args, **kw):
    with torch.no_grad():
        return op(*args, **kw)


def _fwd_bwd(op, args, grad, **kw):
    ref = args[0].clone().requires_grad_(True)
    src = args[1].clone().requires_grad_(True)
    cost = op(ref, src, *args[2:], **kw)
    cost.backward(grad)
    return cost.detach(), ref.grad, src.grad


def _errors(got, want):
    err = max(float((g - w).abs().max()) for g, w in zip(got, want))
    scale = max(float(w.abs().max()) for w in want)
    return err, err / scale


def run(quick: bool = False) -> List[Dict]:
    torch.set_grad_enabled(True)
    if quick:
        settings = [make_setting("scale 1 (quick)", 2, 2, 32, 32, 32, 32, False),
                    make_setting("scale 2 (quick)", 2, 2, 32, 48, 48, 16, True)]
        repeats = 3
    else:
        settings = [make_setting("scale 1", 6, 2, 128, 64, 64, 128, False),
                    make_setting("scale 2", 6, 2, 128, 128, 128, 32, True)]
        repeats = 3
    opencl = lambda *a, **k: plane_sweep_cost_volume(*a, backend="opencl", **k)  # noqa: E731
    reference = plane_sweep_cost_volume_reference
    rows = []
    for st in settings:
        args64 = st["args"]
        args = _as(args64, torch.float32)
        grad = torch.randn(args[0].shape[0], args[5].shape[1], *args[0].shape[2:],
                           generator=torch.Generator().manual_seed(1))
        out_cl = _fwd_bwd(opencl, args, grad)
        out_ref = _fwd_bwd(reference, args, grad)
        out_64 = _fwd_bwd(reference, args64, grad.double())
        _, stats = _fwd(opencl, args, return_stats=True)
        # the cost ([0]) and the two gradients ([1:]) separately: the gradients sum D*S (ref) or
        # up to thousands (src) of products per element, the cost C*S
        cost_abs, cost_rel = _errors(out_cl[:1], out_ref[:1])
        grad_abs, grad_rel = _errors(out_cl[1:], out_ref[1:])
        _, cost_cl64 = _errors([out_cl[0].double()], out_64[:1])
        _, cost_ref64 = _errors([out_ref[0].double()], out_64[:1])
        _, grad_cl64 = _errors([o.double() for o in out_cl[1:]], out_64[1:])
        _, grad_ref64 = _errors([o.double() for o in out_ref[1:]], out_64[1:])
        del out_cl, out_ref, out_64
        for mode in ("fwd", "fwd+bwd"):
            if mode == "fwd":
                run_cl = lambda: _fwd(opencl, args)  # noqa: E731
                run_ref = lambda: _fwd(reference, args)  # noqa: E731
            else:
                run_cl = lambda: _fwd_bwd(opencl, args, grad)  # noqa: E731
                run_ref = lambda: _fwd_bwd(reference, args, grad)  # noqa: E731
            mem_cl = peak_rss_growth_mib(run_cl)
            mem_ref = peak_rss_growth_mib(run_ref)
            t_cl = _median_time(run_cl, repeats)
            t_ref = _median_time(run_ref, repeats)
            rows.append(dict(setting=st["name"], shape=st["shape"], mode=mode,
                             opencl_ms=1e3 * t_cl, reference_ms=1e3 * t_ref,
                             speedup=t_ref / t_cl, opencl_peak_mib=mem_cl,
                             reference_peak_mib=mem_ref,
                             memory_ratio=mem_ref / mem_cl if mem_cl > 0 else float("inf"),
                             cost_abs_err=cost_abs, cost_rel_err=cost_rel,
                             grad_abs_err=grad_abs, grad_rel_err=grad_rel,
                             cost_rel_err_fp64=(cost_cl64, cost_ref64),
                             grad_rel_err_fp64=(grad_cl64, grad_ref64),
                             skipped_samples=stats.skipped_sample_fraction,
                             skipped_candidates=stats.skipped_candidate_fraction))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    rows = run(quick=parser.parse_args().quick)
    from ..runtime import get_runtime
    print(f"OpenCL device: {get_runtime().device_name}; torch threads: {torch.get_num_threads()}\n")
    cols = [("setting", "{}"), ("shape", "{}"), ("mode", "{}"), ("opencl_ms", "{:.1f}"),
            ("reference_ms", "{:.1f}"), ("speedup", "{:.2f}x"), ("opencl_peak_mib", "{:.0f}"),
            ("reference_peak_mib", "{:.0f}"), ("memory_ratio", "{:.1f}x"),
            ("cost_abs_err", "{:.1e}"), ("cost_rel_err", "{:.1e}"), ("grad_abs_err", "{:.1e}"),
            ("grad_rel_err", "{:.1e}"), ("cost_rel_err_fp64", "{0[0]:.1e} / {0[1]:.1e}"),
            ("grad_rel_err_fp64", "{0[0]:.1e} / {0[1]:.1e}"),
            ("skipped_samples", "{:.1%}"), ("skipped_candidates", "{:.1%}")]
    print("| " + " | ".join(c for c, _ in cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f.format(r[c]) for c, f in cols) + " |")


if __name__ == "__main__":
    main()
