"""Device self-test: does this OpenCL device compute what the torch references compute?

``check_current_device`` runs, on the process's OpenCL device:

* the loop probe: a kernel whose two loops take 40000 iterations each. Mesa's llvmpipe (rusticl
  22.3.6) silently ends every loop of a work-item once its loops have taken 65535 iterations in
  all (tests/llvmpipe_loop_limit_repro.py); every kernel family has loops whose trip count grows
  with the input, so such a device is never trusted;
* each kernel family's small case, values and gradients in float32 against the float64 torch
  reference, with the cases' machinery and tolerances of :mod:`volsplat_cl.stress` (a relative
  max error per case);
* on a device that passes, a calibration: a sparse-convolution and a plane-sweep
  forward+backward (the U-Net's and the depth stage's hot kernels) against the torch reference
  in the same rounds; the geometric mean of the two speedups ranks the trusted devices.

``python -m volsplat_cl.selftest`` prints the report of the device VOLSPLAT_CL_DEVICE names as
one JSON line; :mod:`volsplat_cl.device_choice` runs it in a process of its own per device (a
driver whose compiler crashes takes only that process down) and caches the verdicts.
"""
from __future__ import annotations

import json
import math
import sys
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from . import stress
from .stress import StressCase

LOOP_TRIPS = 40000  # two loops of this many iterations: 80000 in all, past a 65535 limiter

LOOP_PROBE_SOURCE = r"""
__kernel void count_loops(const uint a, const uint b, __global uint *out) {
    uint first = 0, second = 0;
    for (uint i = 0; i < a; ++i) first += 1;
    for (uint i = 0; i < b; ++i) second += 1;
    out[0] = first;
    out[1] = second;
}
"""


def loop_probe(rt) -> Optional[str]:
    """None where both loops run to the end, else the one-line reason not to trust the device."""
    cl = rt.cl
    kernel = cl.Program(rt.context, LOOP_PROBE_SOURCE).build().count_loops
    out = cl.Buffer(rt.context, cl.mem_flags.WRITE_ONLY, 8)
    kernel(rt.queue, (1,), (1,), np.uint32(LOOP_TRIPS), np.uint32(LOOP_TRIPS), out)
    counts = np.zeros(2, np.uint32)
    cl.enqueue_copy(rt.queue, counts, out, is_blocking=True)
    if tuple(int(c) for c in counts) == (LOOP_TRIPS, LOOP_TRIPS):
        return None
    return (f"loops end early: two loops of {LOOP_TRIPS} iterations ran {counts[0]} and "
            f"{counts[1]} (a loop limiter, as llvmpipe's 65535 per work-item)")


def _cv_odd_shape(scale):
    """B=2, 3 sources, C=33 (one past a vector width), 17x23 features, D=12: the shape that
    once gave right costs and gradients off by 0.8 on rusticl."""
    from .ops import inverse_depth_candidates
    B, S, C, h, w, D = 2, 3, 33, 17, 23, 12
    g = stress._gen(11)
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * h, h / 2], [0, 0, 1]], dtype=torch.float64)
    ref_to_src = torch.eye(4, dtype=torch.float64).repeat(B, S, 1, 1)
    ref_to_src[:, :, :3, 3] = 0.2 * torch.randn(B, S, 3, generator=g, dtype=torch.float64)
    ref = torch.randn(B, C, h, w, generator=g, dtype=torch.float64)
    src = torch.randn(B, S, C, h, w, generator=g, dtype=torch.float64)
    depths = inverse_depth_candidates(torch.full((B,), 0.5, dtype=torch.float64),
                                      torch.full((B,), 10.0, dtype=torch.float64), D)
    return ref, src, K.expand(B, 3, 3).clone(), K.expand(B, S, 3, 3).clone(), ref_to_src, depths


def cases() -> List[StressCase]:
    """Each kernel family's small case (a few hundred ms each on a CPU driver, builds aside)."""
    cv, vox, sc, rs = "cost_volume", "voxel", "sparse_conv", "rasterize"
    return [
        StressCase(cv, "odd shape", "B=2, S=3, C=33, 17x23, D=12", 1e-4, 1e-4, stress._CV_TOL,
                   _cv_odd_shape, stress._cv_run),
        StressCase(vox, "2000 points", "2000 random points, 8 channels", 1e-5, 1e-5,
                   stress._VOX_TOL, stress._vox_make(1.0, n=2000), stress._vox_run),
        StressCase(vox, "1e5 points in one voxel", "features 100 + N(0,1)", 1e-5, 1e-5,
                   stress._VOX_TOL, stress._vox_one_voxel, stress._vox_run),
        StressCase(sc, "3000 sites", "3000 random sites in 24^3, 16 -> 16 channels", 1e-4, 1e-4,
                   stress._SC_TOL, stress._sc_make(1.0, 1.0), stress._sc_run),
        StressCase(rs, "300 Gaussians", "300 Gaussians, 32x32", 4e-3, 2e-2, stress._RS_TOL,
                   stress._rs_make("plain"), stress._rs_run),
    ]


# The calibration workloads, each GEMM- or bandwidth-bound rather than launch-bound on CPU
# drivers: the sparse convolution on 12k sites on surfaces in 64^3 (the bench's 50k-site case at
# a quarter of the size, the same density), 64 -> 64 channels, 3^3 submanifold (about 25 ms
# forward+backward on PoCL 3.1, 2 cores); and a plane sweep shaped as the depth stage's (64
# channels, 2 sources) at a calibration's size: 2 views of 24^2 features, 32 candidates
# (CALIBRATION_SWEEP). A device is ranked by the geometric mean of the two speedups: one fast on
# sparse convolution alone (Intel's CPU runtime, 4.2x there) was 5x slower than PoCL on the cost
# volume, and 2.3x slower on 6 views at 256^2.
CALIBRATION_SITES, CALIBRATION_GRID, CALIBRATION_CHANNELS = 12000, 64, 64
CALIBRATION_SWEEP = dict(views=2, sources=2, channels=64, size=24, depths=32)


def _sparse_conv_step():
    from .ops import sparse_conv3d
    from .testing import surface_coords
    g = stress._gen(12)
    coords = surface_coords(CALIBRATION_SITES, CALIBRATION_GRID)
    c = CALIBRATION_CHANNELS
    feats = torch.randn(coords.shape[0], c, generator=g).requires_grad_(True)
    weight = (torch.randn(27, c, c, generator=g) / math.sqrt(27 * c)).requires_grad_(True)

    def step(backend):
        out, _ = sparse_conv3d(feats, coords, weight, None, 3, 1, backend=backend)
        out.sum().backward()
    return step


def _cost_volume_step():
    from .ops import inverse_depth_candidates, plane_sweep_cost_volume
    p = CALIBRATION_SWEEP
    b, s, c, n, d = p["views"], p["sources"], p["channels"], p["size"], p["depths"]
    g = stress._gen(13)
    ref = torch.randn(b, c, n, n, generator=g).requires_grad_(True)
    src = torch.randn(b, s, c, n, n, generator=g).requires_grad_(True)
    K_ref, K_src, ref_to_src = (t.float() for t in stress._cv_cameras(n, n))
    K_ref, K_src = K_ref.expand(b, 3, 3), K_src.expand(b, s, 3, 3)
    ref_to_src = ref_to_src.expand(b, s, 4, 4)
    depths = inverse_depth_candidates(torch.full((b,), 0.5), torch.full((b,), 10.0), d)

    def step(backend):
        cost = plane_sweep_cost_volume(ref, src, K_ref, K_src, ref_to_src, depths,
                                       backend=backend)
        cost.sum().backward()
    return step


def _timed(step, repeats: int) -> Dict[str, float]:
    """The fastest of ``repeats`` of ``step`` on the device and, in the same rounds, in the
    torch reference (a busy machine only adds time)."""
    times = {"opencl": [], "torch": []}
    for backend in times:  # builds, and the kernel map's cache entry
        step(backend)
    for _ in range(repeats):
        for backend, got in times.items():
            t0 = time.perf_counter()
            step(backend)
            got.append((time.perf_counter() - t0) * 1e3)
    return {"device_ms": min(times["opencl"]), "reference_ms": min(times["torch"])}


def calibration(repeats: int = 5) -> Dict[str, float]:
    """Sparse-conv and plane-sweep forward+backward (the depth stage's and the U-Net's hot
    kernels) on the device and in the torch reference, timed in the same rounds, and the
    geometric mean of their ratios. Devices are ranked by that ``speedup``, which a machine busy
    while one device was calibrated, and idle while another was, changes far less than the
    times."""
    sc = _timed(_sparse_conv_step(), repeats)
    cv = _timed(_cost_volume_step(), repeats)
    sc_speedup = sc["reference_ms"] / sc["device_ms"]
    cv_speedup = cv["reference_ms"] / cv["device_ms"]
    return {"calibration_ms": sc["device_ms"] + cv["device_ms"],
            "reference_ms": sc["reference_ms"] + cv["reference_ms"],
            "sparse_conv_speedup": sc_speedup, "cost_volume_speedup": cv_speedup,
            "speedup": math.sqrt(sc_speedup * cv_speedup)}


def check_current_device() -> Dict[str, object]:
    """The report for the process's OpenCL device (raises OpenCLUnavailable without one)."""
    from .runtime import get_runtime
    rt = get_runtime()
    report: Dict[str, object] = {"device": rt.device_name, "driver": rt.info.driver,
                                 "version": rt.info.version, "cases": []}
    t0 = time.perf_counter()
    reason = loop_probe(rt)
    rows = report["cases"]
    rows.append({"family": "loops", "case": "probe", "ok": reason is None,
                 **({"error": reason} if reason else {})})
    for case in cases():
        row = stress.run_case(case, "opencl", "test")
        rows.append({k: row[k] for k in ("family", "case", "ok", "fwd_rel_err", "fwd_tol",
                                         "bwd_rel_err", "bwd_tol", "error") if k in row})
    failed = [r for r in rows if not r["ok"]]
    report["trusted"] = not failed
    if failed:
        first = failed[0]
        why = first.get("error") or (f"errors {first.get('fwd_rel_err', math.nan):.2g} (values), "
                                     f"{first.get('bwd_rel_err', math.nan):.2g} (gradients)")
        report["reason"] = (f"{len(failed)} of {len(rows)} checks failed, first "
                            f"{first['family']}/{first['case']}: {why}")
    else:
        report["reason"] = f"all {len(rows)} checks passed"
        report.update(calibration())
    report["seconds"] = time.perf_counter() - t0
    return report


def main() -> int:
    report = check_current_device()
    sys.stdout.write("VOLSPLAT_SELFTEST " + json.dumps(report, allow_nan=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
