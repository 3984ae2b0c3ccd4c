"""Benchmark of sparse_conv3d (run by hand): OpenCL vs the torch reference vs dense conv3d.

A surface-like set of active sites (a sphere, a floor and a box surface voxelised into a 128^3
grid, 50k sites; --quick: 12.5k sites in 64^3), 3x3x3 submanifold 64->64 and 164->64, and a
stride-2 layer.
Every row: median milliseconds over repeats after warm-up, forward with a cached kernel map and
forward+backward, the ratio to the torch reference (index_select + mm + index_add_ per offset)
and to dense torch conv3d on the full grid, max abs / rel error against the reference, achieved
GFLOP/s (2 * pairs * Cin * Cout per GEMM) against torch matmul GFLOP/s measured in the same run,
and the kernel-map build time (device vs torch).

    python -m volsplat_cl.bench.sparse_conv [--quick]
"""
from __future__ import annotations

import argparse
import math
import statistics
from typing import Callable, Dict, List, Tuple

import torch
import torch.nn.functional as F

from ..ops.sparse_conv import (build_kernel_map, build_kernel_map_opencl,
                               build_kernel_map_reference, conv_opencl, sparse_conv3d,
                               sparse_conv3d_reference)
from ..runtime import get_runtime, opencl_available
from ..testing import max_errors, surface_coords
from . import interleaved_times, time_stats


def _interleaved_medians(fns: Dict[str, Callable[[], object]], repeats: int
                         ) -> Tuple[Dict[str, float], Dict[str, float]]:
    """Median wall and process-CPU milliseconds of each function, run round-robin (one call of
    each per round, after one warm-up round) so that every engine sees the same load on a
    shared machine. CPU time counts every thread of the process (torch's spinning included)."""
    for fn in fns.values():
        fn()
    wall, cpu = interleaved_times(list(fns.values()), repeats)
    med = lambda lists: {name: statistics.median(t) for name, t in zip(fns, lists)}  # noqa: E731
    return med(wall), med(cpu)


def _dense(feats, coords, weight, ks, stride, grid):
    cin = feats.shape[1]
    dense = torch.zeros(1, cin, grid, grid, grid)
    c = coords.long()
    dense[0, :, c[:, 1], c[:, 2], c[:, 3]] = feats.t()
    w = weight.reshape(ks, ks, ks, cin, -1).permute(4, 3, 0, 1, 2).contiguous()
    return F.conv3d(dense, w, stride=stride, padding=(ks - 1) // 2)


def run(quick: bool = False) -> List[Dict[str, object]]:
    if not opencl_available():
        raise RuntimeError("the benchmark needs an OpenCL device")
    # quick: a quarter of the sites in a 64^3 grid (the same surface density)
    n_sites, grid = (12500, 64) if quick else (50000, 128)
    repeats = 3 if quick else 7
    coords = surface_coords(n_sites, grid)
    rt = get_runtime()
    # torch fp32 matmul at 1024^2, timed within each case's rounds: the machine's practical peak
    mm_a, mm_b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    rows = []
    cases = [("64->64 3^3 subm", 64, 64, 3, 1), ("164->64 3^3 subm", 164, 64, 3, 1),
             ("64->64 2^3 stride 2", 64, 64, 2, 2)]
    if quick:
        cases = cases[:1] + cases[2:]
    for name, cin, cout, ks, stride in cases:
        torch.manual_seed(0)
        feats = torch.randn(coords.shape[0], cin)
        weight = torch.randn(ks ** 3, cin, cout) / math.sqrt(cin * ks ** 3)
        bias = torch.randn(cout)
        kmap = build_kernel_map(coords, ks, stride, backend="opencl")
        flops = 2.0 * kmap.num_pairs * cin * cout

        def fwd_cl():
            return sparse_conv3d(feats, coords, weight, bias, ks, stride, backend="opencl")[0]

        def fwd_ref():
            return sparse_conv3d_reference(feats, kmap, weight, bias)

        fr = feats.clone().requires_grad_()
        wr = weight.clone().requires_grad_()
        br = bias.clone().requires_grad_()
        # one upstream gradient for every call, and the leaves' gradients dropped before each
        # backward, as a training step's zero_grad(set_to_none=True) does: the timing is the
        # op's, not an allocation of ones and an accumulation into .grad per call
        upstream = torch.randn(kmap.n_out, cout, generator=torch.Generator().manual_seed(1))

        def fb(conv):
            fr.grad = wr.grad = br.grad = None
            out = conv()
            out.backward(upstream)
            return out

        def fb_cl():
            return fb(lambda: sparse_conv3d(fr, coords, wr, br, ks, stride, backend="opencl")[0])

        def fb_ref():
            return fb(lambda: sparse_conv3d_reference(fr, kmap, wr, br))

        ms, cpu = _interleaved_medians({
            "fwd": fwd_cl,
            # the unfused variant: a gathered copy of the input rows, then the same GEMM
            "unfused": lambda: conv_opencl(feats, weight, bias, kmap, fused=False),
            "ref": fwd_ref,
            # the bare GEMMs of the reference, no gather/scatter (a pair count never exceeds M)
            "gemm": lambda: [feats[:b - a] @ weight[k] for k, (a, b) in
                             enumerate(zip(kmap.offsets[:-1], kmap.offsets[1:])) if b > a],
            "fb": fb_cl, "fb_ref": fb_ref,
            "build": lambda: build_kernel_map_opencl(coords, ks, stride),
            "build_ref": lambda: build_kernel_map_reference(coords, ks, stride),
            "matmul": lambda: mm_a @ mm_b,
        }, repeats)
        ms_cl, ms_fb_cl = ms["fwd"], ms["fb"]
        peak = 2 * 1024 ** 3 / (ms["matmul"] * 1e6)
        dense_ms = float("nan")
        if cin <= 64:  # the dense 164-channel grid alone would take 1.4 GB
            with torch.no_grad():
                dense_ms = time_stats(lambda: _dense(feats, coords, weight, ks, stride, grid), 1,
                                      warmup=0)["median_ms"]
        out_cl = fwd_cl()
        ref = fwd_ref()
        abs_err, rel_err = max_errors([out_cl], [ref])
        # gradient errors
        fb_cl()
        g_cl = (fr.grad.clone(), wr.grad.clone(), br.grad.clone())
        fb_ref()
        g_err = max(max_errors([a], [b])[1] for a, b in zip(g_cl, (fr.grad, wr.grad, br.grad)))
        rows.append({
            "case": name, "sites": coords.shape[0], "pairs": kmap.num_pairs,
            "fwd_ms": ms_cl, "unfused_fwd_ms": ms["unfused"], "ref_fwd_ms": ms["ref"],
            "fwd_speedup": ms["ref"] / ms_cl, "gemm_only_ms": ms["gemm"],
            "fwdbwd_ms": ms_fb_cl, "ref_fwdbwd_ms": ms["fb_ref"],
            "fwdbwd_speedup": ms["fb_ref"] / ms_fb_cl, "bwd_over_fwd": (ms_fb_cl - ms_cl) / ms_cl,
            "dense_fwd_ms": dense_ms, "vs_dense": dense_ms / ms_cl,
            "fwd_gflops": flops / (ms_cl * 1e6), "fwdbwd_gflops": 3 * flops / (ms_fb_cl * 1e6),
            "matmul_gflops": peak, "fwd_peak_frac": flops / (ms_cl * 1e6) / peak,
            "max_abs_err": abs_err, "max_rel_err": rel_err, "grad_max_rel_err": g_err,
            "map_build_ms": ms["build"], "ref_map_build_ms": ms["build_ref"],
            "fwd_cpu_ms": cpu["fwd"], "ref_fwd_cpu_ms": cpu["ref"],
            "fwdbwd_cpu_ms": cpu["fb"], "ref_fwdbwd_cpu_ms": cpu["fb_ref"],
            "map_build_cpu_ms": cpu["build"],
            "device": rt.device_name,
        })
    return rows


WALL_COLUMNS = ["case", "pairs", "fwd_ms", "unfused_fwd_ms", "ref_fwd_ms", "fwd_speedup",
                "gemm_only_ms", "fwdbwd_ms", "ref_fwdbwd_ms", "fwdbwd_speedup", "bwd_over_fwd",
                "dense_fwd_ms", "vs_dense", "map_build_ms", "ref_map_build_ms"]
RATE_COLUMNS = ["case", "fwd_gflops", "fwdbwd_gflops", "matmul_gflops", "fwd_peak_frac",
                "max_rel_err", "grad_max_rel_err", "fwd_cpu_ms", "ref_fwd_cpu_ms",
                "fwdbwd_cpu_ms", "ref_fwdbwd_cpu_ms", "map_build_cpu_ms"]


def _table(rows, cols) -> str:
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="12.5k sites in 64^3, fewer repeats")
    parser.add_argument("--torch-threads", type=int, default=0,
                        help="torch intra-op threads for the torch engines (default: torch's)")
    args = parser.parse_args(argv)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    rows = run(quick=args.quick)
    print(f"device: {rows[0]['device']}, sites {rows[0]['sites']}, "
          f"torch threads {torch.get_num_threads()}")
    print(_table(rows, WALL_COLUMNS))
    print()
    print(_table(rows, RATE_COLUMNS))


if __name__ == "__main__":
    main()
