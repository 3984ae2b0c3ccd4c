"""``volsplat-cl bench``: run time against error for every kernel family and the whole model.

For each op and size, on the chosen OpenCL device (fp32 and fp64) and on the torch backend
(fp32): median and spread (min..max) of the wall time over repeats after a warm-up, forward and
forward+backward; max abs and relative error against the fp64 torch reference (forward: the
outputs; forward+backward: the gradients; relative = per tensor max|err| / max|ref|, the worst
tensor); speed-up over the torch backend in fp32; achieved throughput under a stated work model;
peak memory = growth of the process's peak resident set (VmHWM, reset through
/proc/self/clear_refs) over one call after the OpenCL buffer pool was emptied. On a CPU device
(PoCL, host-unified memory) that counts torch tensors, OpenCL buffers and driver scratch alike;
on a discrete GPU device memory is NOT included (NaN where /proc is unavailable).

Sweeps of the knobs that trade time for error (tables, and one figure with a panel per sweep when
matplotlib is installed): cost-volume candidates D against depth error on the ground-truth depth
of the packaged synthetic test split; voxel size against Gaussian count, time and PSNR of a
non-learned voxel splat (see :func:`sweep_voxel_size`); rasterizer tile size and the
ellipse-vs-tile cull; fp32 against fp64 per op. ``--ops pipeline`` profiles one forward+backward of
VolSplat per stage (see :func:`pipeline_profile`).

Scene generators and each op's own table come from the modules beside this one
(volsplat_cl/bench/<op>.py; bench/bench_<op>.py in a checkout are thin entry points to them);
with ``--detail`` each module's ``run(quick)`` table is printed as well.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import importlib
import json
import math
import os
import statistics
import sys
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch

from ..testing import max_errors, surface_coords

OPS = ("cost_volume", "voxel", "sparse_conv", "rasterize", "pipeline")


# -------------------------------------------------------------------------------- measuring

def time_stats(fn: Callable[[], object], repeats: int, warmup: int = 1) -> Dict[str, float]:
    """Median and spread (min, max) of fn's wall time in ms after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return _stats(times)


def interleaved_times(fns: List[Callable[[], object]], repeats: int
                      ) -> Tuple[List[List[float]], List[List[float]]]:
    """Wall and process-CPU milliseconds of every call of each function, timed in rounds of one
    call each: when the machine's speed drifts (load, clocks) every engine sees the same drift,
    so their ratios hold. CPU time counts every thread of the process."""
    wall: List[List[float]] = [[] for _ in fns]
    cpu: List[List[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[i].append((time.perf_counter() - t0) * 1e3)
            cpu[i].append((time.process_time() - c0) * 1e3)
    return wall, cpu


def interleaved_stats(fns: List[Callable[[], object]], repeats: int) -> List[Dict[str, float]]:
    """time_stats of each function, from interleaved_times' wall times."""
    return [_stats(t) for t in interleaved_times(fns, repeats)[0]]


def _stats(times: List[float]) -> Dict[str, float]:
    return {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times)}


def _release_pooled_buffers() -> None:
    from ..runtime import get_runtime, opencl_available
    if opencl_available():
        rt = get_runtime()
        pool = getattr(rt, "_pool", None)
        if pool is not None and hasattr(pool, "free_held"):
            pool.free_held()
        rt.host_pool.free_held()


def peak_rss_growth_mib(fn: Callable[[], object]) -> float:
    """MiB the process's peak RSS grows by while fn runs (Linux /proc; NaN elsewhere)."""
    def read(field):
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field):
                    return int(line.split()[1]) / 1024.0
        return float("nan")
    _release_pooled_buffers()
    gc.collect()
    try:  # hand freed heap memory back too, or new allocations reuse it without growing RSS
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        base = read("VmRSS:")
    except OSError:
        return float("nan")
    result = fn()
    peak = read("VmHWM:")
    del result
    return peak - base


def machine_load() -> Dict[str, float]:
    one, five, _ = os.getloadavg()
    return {"load1": one, "load5": five, "cpus": os.cpu_count() or 0,
            "torch_threads": torch.get_num_threads()}


# -------------------------------------------------------------------------------- op cases

class Case:
    """One op at one size. ``prepare(dtype)`` -> state; ``call(state, backend, backward)`` ->
    list of tensors (outputs, or gradients of a fixed random projection of them). ``peers``
    maps a peer library's name to a ``call(state, backward)`` of its own on the same fp32 state
    (rows beside ours, timed in the same run)."""

    def __init__(self, op, size, prepare, call, work_fwd, unit, note="", peers=None):
        self.op, self.size, self.prepare, self.call = op, size, prepare, call
        self.work_fwd, self.unit, self.note = work_fwd, unit, note
        self.peers = peers or {}


def _leaves(tensors, dtype, grad):
    return [t.to(dtype).clone().requires_grad_(grad) for t in tensors]


def cost_volume_cases(quick: bool) -> List[Case]:
    from ..ops import plane_sweep_cost_volume
    from . import cost_volume as bcv
    shapes = ([("2v 32x32 C32 D32", 2, 2, 32, 32, 32, 32, False)] if quick else
              [("4v 48x48 C64 D64", 4, 2, 64, 48, 48, 64, False),
               ("4v 64x64 C64 D32 per-pixel", 4, 2, 64, 64, 64, 32, True)])
    cases = []
    for label, v, s, c, h, w, d, per_pixel in shapes:
        args64 = bcv.make_setting(label, v, s, c, h, w, d, per_pixel)["args"]
        grad64 = torch.randn(v, d, h, w, generator=torch.Generator().manual_seed(1),
                             dtype=torch.float64)

        def prepare(dtype, args64=args64, grad64=grad64):
            return [a.to(dtype) for a in args64], grad64.to(dtype)

        def call(state, backend, backward):
            args, grad = state
            ref, src = _leaves(args[:2], args[0].dtype, backward)
            with torch.set_grad_enabled(backward):
                cost = plane_sweep_cost_volume(ref, src, *args[2:], backend=backend)
                if not backward:
                    return [cost]
                cost.backward(grad)
            return [ref.grad, src.grad]
        samples = v * s * d * h * w
        cases.append(Case("cost_volume", label, prepare, call, 10.0 * c * samples, "GFLOP/s",
                          "10*C flop per (pixel, candidate, source) sample: 4 bilinear taps "
                          "(8C) + dot (2C); fwd+bwd counted as 3x fwd"))
    return cases


def voxel_cases(quick: bool) -> List[Case]:
    from ..ops import voxel_scatter_mean
    from . import voxel as bv
    shapes = [(6 * 64 * 64, 64)] if quick else [(6 * 256 * 256, 64), (6 * 256 * 256, 164)]
    cases = []
    for p, c in shapes:
        # fp32-representable points, none within 1e-4 voxel of a voxel face: fp32 and fp64 see
        # the same input and put every point in the same voxel (x / voxel_size rounds
        # differently in fp32 within an ulp of a face, and that voxel's mean then differs by
        # O(1), in the torch fp32 reference too), so the error column measures the op
        pts = bv.away_from_faces(bv.surface_points(p).double(), 0.04).float().double()
        feats = torch.randn(p, c, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

        def prepare(dtype, pts=pts, feats=feats):
            # the upstream gradient is made here, not in the timed call (an fp64 randn of the
            # output's size took 4x the op's own forward+backward); its row count is this
            # precision's voxel count, which both engines share
            m = voxel_scatter_mean(pts.to(dtype), feats[:, :1].to(dtype), 0.04,
                                   backend="torch").num_voxels
            up = torch.randn(m, feats.shape[1], generator=torch.Generator().manual_seed(3),
                             dtype=torch.float64)
            return pts.to(dtype), feats.to(dtype), up.to(dtype)

        def call(state, backend, backward):
            pts_, feats_, up = state
            f = feats_.clone().requires_grad_(backward)
            with torch.set_grad_enabled(backward):
                grid = voxel_scatter_mean(pts_, f, 0.04, backend=backend)
                if not backward:
                    return [grid.feats, grid.mean_points]
                grid.feats.backward(up)
            return [f.grad]
        cases.append(Case("voxel", f"P={p} C={c} surfaces v=0.04", prepare, call, float(p),
                          "Mpoints/s", "points per second"))
    return cases


def sparse_conv_cases(quick: bool) -> List[Case]:
    from ..ops import build_kernel_map_reference, sparse_conv3d
    shapes = [(4000, 32, 32, 32)] if quick else [(50000, 128, 64, 64)]
    cases = []
    for sites, grid, cin, cout in shapes:
        coords = surface_coords(sites, grid)
        gen = torch.Generator().manual_seed(4)
        feats = torch.randn(coords.shape[0], cin, generator=gen, dtype=torch.float64)
        weight = torch.randn(27, cin, cout, generator=gen, dtype=torch.float64) / math.sqrt(27 * cin)
        bias = torch.randn(cout, generator=gen, dtype=torch.float64)
        up = torch.randn(coords.shape[0], cout, generator=gen, dtype=torch.float64)
        pairs = build_kernel_map_reference(coords, 3, 1).num_pairs

        def prepare(dtype, tensors=(feats, weight, bias, up)):
            return [t.to(dtype) for t in tensors]

        def call(state, backend, backward, coords=coords):
            x, w, b = _leaves(state[:3], state[0].dtype, backward)
            with torch.set_grad_enabled(backward):
                out, _ = sparse_conv3d(x, coords, w, b, 3, 1, backend=backend)
                if not backward:
                    return [out]
                out.backward(state[3])
            return [x.grad, w.grad, b.grad]
        peer = _spconv_peer(coords, grid, cin, cout)
        cases.append(Case("sparse_conv", f"{coords.shape[0]} sites {grid}^3 {cin}->{cout} 3^3",
                          prepare, call, 2.0 * pairs * cin * cout, "GFLOP/s",
                          "2*pairs*Cin*Cout per GEMM (kernel map cached); fwd+bwd 3x fwd",
                          peers={"spconv (1 thread)": peer} if peer else None))
    return cases


def _spconv_peer(coords: torch.Tensor, grid: int, cin: int, cout: int):
    """spconv 2.x's CPU submanifold convolution on the same sites and weights (the optional
    extra ``bench``), or None without it: algorithm Native (the only one on CPU), its indices
    built once and reused (as our kernel map is cached), one torch thread (spconv 2.3.8 gives
    wrong sums with more). Weights [27, Cin, Cout] in our offset order are its
    [Cout, 3, 3, 3, Cin]."""
    try:
        import spconv.pytorch as spconv
        import spconv.pytorch.ops as spconv_ops
        from spconv.core import ConvAlgo
    except ImportError:
        return None
    # its CPU backward asks torch for a CUDA stream handle; 0 is the null stream it accepts
    spconv_ops.get_current_stream = lambda: 0
    conv = spconv.SubMConv3d(cin, cout, 3, bias=True, indice_key="bench", algo=ConvAlgo.Native)
    base = spconv.SparseConvTensor(torch.zeros(coords.shape[0], cin), coords.int(), [grid] * 3, 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            conv(base)  # builds and caches the indices in base.indice_dict
    finally:
        torch.set_num_threads(threads)

    def call(state, backward):
        x = state[0].clone().requires_grad_(backward)
        conv.weight = torch.nn.Parameter(state[1].view(3, 3, 3, cin, cout)
                                         .permute(4, 0, 1, 2, 3).contiguous())
        conv.bias = torch.nn.Parameter(state[2].clone())
        torch.set_num_threads(1)
        try:
            with torch.set_grad_enabled(backward):
                out = conv(base.replace_feature(x)).features
                if not backward:
                    return [out]
                out.backward(state[3])
        finally:
            torch.set_num_threads(threads)
        grad_w = conv.weight.grad.permute(1, 2, 3, 4, 0).reshape(27, cin, cout)
        return [x.grad, grad_w, conv.bias.grad]
    return call


def rasterize_cases(quick: bool) -> List[Case]:
    from ..ops import rasterization
    from . import rasterize as br
    shapes = [(1000, 64)] if quick else [(10_000, 256), (30_000, 256)]
    cases = []
    for n, res in shapes:
        scene = [t.double() for t in br.make_scene(n, res, res, 1)]
        with torch.no_grad():
            _, _, meta = rasterization(*[t.float() for t in scene], res, res,
                                       sh_degree=br.SH_DEGREE, backend="opencl")
        evals = float(meta["gaussian_pixel_evals"])
        w64 = torch.randn(1, res, res, 3, generator=torch.Generator().manual_seed(5),
                          dtype=torch.float64)

        def prepare(dtype, scene=scene, w64=w64):
            return [t.to(dtype) for t in scene], w64.to(dtype)

        def call(state, backend, backward, res=res):
            scene_, w = state
            leaves = _leaves(scene_[:5], scene_[0].dtype, backward) + scene_[5:]
            with torch.set_grad_enabled(backward):
                img, alpha, _ = rasterization(*leaves, res, res, sh_degree=br.SH_DEGREE,
                                              backend=backend)
                if not backward:
                    return [img, alpha]
                ((img * w).sum() + alpha.sum()).backward()
            return [t.grad for t in leaves[:5]]
        cases.append(Case("rasterize", f"N={n} {res}x{res} SH3", prepare, call, evals,
                          "Mevals/s", "Gaussian-pixel alpha evaluations of the OpenCL "
                          "forward (after culling) per second; fwd+bwd counted as 2x"))
    return cases


CASE_BUILDERS = {"cost_volume": cost_volume_cases, "voxel": voxel_cases,
                 "sparse_conv": sparse_conv_cases, "rasterize": rasterize_cases}


def _throughput(case: Case, mode: str, ms: float) -> float:
    mult = 1.0 if mode == "fwd" else (2.0 if case.op == "rasterize" else 3.0)
    if case.op == "voxel":
        mult = 1.0
    scale = 1e9 if case.unit.startswith("G") else 1e6
    return case.work_fwd * mult / (ms * 1e-3) / scale


def bench_case(case: Case, repeats: int, opencl: bool,
               fp64: bool = True) -> List[Dict[str, object]]:
    """Rows for (opencl fp32, opencl fp64, torch fp32, the case's peers in fp32) x (fwd,
    fwd+bwd) of one case (no OpenCL fp64 rows where ``fp64`` is False: a device without
    cl_khr_fp64); every engine is measured the same way, with the same ``repeats`` (one sample
    of the reference made --quick's speed-ups noise)."""
    configs = [("torch", torch.float32)]
    if opencl:
        configs = ([("opencl", torch.float32)] + ([("opencl", torch.float64)] if fp64 else [])
                   + configs)
    # (row name, dtype, call(state, backward)): our engines, then the peers on fp32
    engines = [(backend, dtype, lambda state, backward, backend=backend:
                case.call(state, backend, backward)) for backend, dtype in configs]
    engines += [(name, torch.float32, peer) for name, peer in case.peers.items()]
    rows = []
    state64 = case.prepare(torch.float64)
    for mode in ("fwd", "fwd+bwd"):
        backward = mode == "fwd+bwd"
        want = [t.detach() for t in case.call(state64, "torch", backward)]
        mode_rows, fns = [], []
        for name, dtype, call in engines:
            state = case.prepare(dtype)
            fn = lambda state=state, call=call: call(state, backward)  # noqa: E731
            # the first call: warm-up (kernel builds), the result and the peak memory
            got: List[torch.Tensor] = []
            mem = peak_rss_growth_mib(lambda: got.extend(t.detach() for t in fn()))
            abs_err, rel_err = max_errors(got, want)
            del got
            fns.append(fn)
            mode_rows.append({"op": case.op, "size": case.size, "mode": mode, "backend": name,
                              "dtype": str(dtype).replace("torch.", ""),
                              "max_abs_err": abs_err, "max_rel_err": rel_err, "unit": case.unit,
                              "peak_mib": mem})
        for row, t in zip(mode_rows, interleaved_stats(fns, repeats)):
            row.update(t, throughput=_throughput(case, mode, t["median_ms"]))
        base_ms = next(r["median_ms"] for r in mode_rows if r["backend"] == "torch")
        for row in mode_rows:
            row["speedup_vs_torch"] = base_ms / row["median_ms"]
        rows += mode_rows
    return rows


# -------------------------------------------------------------------------------- sweeps

def _test_scene():
    from ..data import load_re10k_chunk, packaged_test_split
    return load_re10k_chunk(packaged_test_split() / "000000.torch")[0]


def _patch_features(images: torch.Tensor, k: int = 5) -> torch.Tensor:
    """[N,3,h,w] -> [N,3k^2,h,w]: each pixel's k x k RGB patch, mean-free and unit-norm (a
    hand-made matching feature: the sweep needs no trained network)."""
    f = torch.nn.functional.unfold(images, k, padding=k // 2).view(images.shape[0], 3 * k * k,
                                                                   *images.shape[-2:])
    f = f - f.mean(1, keepdim=True)
    return f / f.norm(dim=1, keepdim=True).clamp_min(1e-3)


def sweep_cost_volume_depths(quick: bool, backend: str) -> List[Dict[str, object]]:
    """D candidates against depth error on the packaged test split (128^2, reference frame 12,
    sources 3 and 6 frames to either side), against its true depth: ``wta_*`` is the
    winner-take-all depth of a 5x5-patch-feature cost volume (matching AND quantisation error);
    ``quant_abs_rel`` the error of the candidate nearest the true depth (what D alone costs)."""
    from ..ops import inverse_depth_candidates, plane_sweep_cost_volume
    scene = _test_scene()
    ref_i, src_i = 12, (9, 15, 6, 18)
    feats = _patch_features(scene.images[[ref_i, *src_i]])
    gt = scene.depths[ref_i]
    K = scene.Ks
    w2c = scene.viewmats.double()
    ref_to_src = torch.stack([w2c[s] @ torch.linalg.inv(w2c[ref_i]) for s in src_i])[None].float()
    near, far = torch.tensor([0.5]), torch.tensor([10.0])
    valid = gt > 0
    rows = []
    for d in ((16, 32, 64, 128) if quick else (16, 24, 32, 48, 64, 96, 128)):
        depths = inverse_depth_candidates(near, far, d).float()
        args = (feats[:1], feats[1:][None], K[ref_i][None], K[list(src_i)][None], ref_to_src,
                depths)
        with torch.no_grad():
            cost, stats = plane_sweep_cost_volume(*args, backend=backend, return_stats=True)
            t = time_stats(lambda: plane_sweep_cost_volume(*args, backend=backend),
                           3 if quick else 5)
        est = depths[0][cost[0].argmax(0)]
        rel = ((est - gt).abs() / gt)[valid]
        ratio = torch.maximum(est / gt, gt / est)[valid]
        nearest = depths[0][(1.0 / depths[0][:, None, None] - 1.0 / gt.clamp_min(1e-3)).abs()
                            .argmin(0)]
        quant = ((nearest - gt).abs() / gt)[valid]
        rows.append({"D": d, "backend": backend, **t, "wta_abs_rel_mean": float(rel.mean()),
                     "wta_abs_rel_median": float(rel.median()),
                     "wta_delta_1.25": float((ratio < 1.25).float().mean()),
                     "quant_abs_rel": float(quant.mean()),
                     "skipped_samples": stats.skipped_sample_fraction,
                     "skipped_candidates": stats.skipped_candidate_fraction})
    return rows


def sweep_voxel_size(quick: bool, backend: str) -> List[Dict[str, object]]:
    """Voxel size against Gaussian count, time and PSNR. No trained checkpoint exists, so the
    Gaussians are a non-learned voxel splat: 2 context views of the packaged test split lifted
    with their TRUE depth, one isotropic Gaussian per voxel at the voxels' mean point (sigma =
    0.5 voxel, opacity 0.95, the mean RGB), rendered into a held-out target view; PSNR is
    against that view (it measures what the voxel size keeps, not the model)."""
    from ..metrics import psnr
    from ..model.geometry import unproject_depth
    from ..ops import rasterization, voxel_scatter_mean
    scene = _test_scene()
    ctx, target = (9, 15), 12
    depth = scene.depths[list(ctx)]
    pts = unproject_depth(depth[None], scene.Ks[list(ctx)][None],
                          scene.viewmats[list(ctx)][None]).reshape(-1, 3)
    rgb = scene.images[list(ctx)].permute(0, 2, 3, 1).reshape(-1, 3)
    keep = depth.reshape(-1) > 0
    pts, rgb = pts[keep].contiguous(), rgb[keep].contiguous()
    H, W = scene.images.shape[-2:]
    gt = scene.images[target].permute(1, 2, 0)[None]
    rows = []
    for vs in ((0.02, 0.04, 0.08, 0.16) if quick else (0.01, 0.02, 0.04, 0.08, 0.16, 0.32)):
        reps = 3 if quick else 5
        t_vox = time_stats(lambda: voxel_scatter_mean(pts, rgb, vs, backend=backend), reps)
        grid = voxel_scatter_mean(pts, rgb, vs, backend=backend)
        n = grid.num_voxels
        covars = torch.eye(3).expand(n, 3, 3) * (0.5 * vs) ** 2
        opac = torch.full((n,), 0.95)

        def render():
            return rasterization(grid.mean_points, None, None, opac, grid.feats.clamp(0, 1),
                                 scene.viewmats[target][None], scene.Ks[target][None], W, H,
                                 covars=covars, backend=backend)
        with torch.no_grad():
            t_render = time_stats(render, reps)
            img, _, meta = render()
        rows.append({"voxel_size": vs, "backend": backend, "points": int(pts.shape[0]),
                     "gaussians": n, "voxelize_ms": t_vox["median_ms"],
                     "render_ms": t_render["median_ms"], "psnr_db": float(psnr(img, gt)),
                     "culled": int(meta.get("n_culled", 0)) if isinstance(meta, dict) else 0})
    return rows


def sweep_raster_tiles(quick: bool) -> List[Dict[str, object]]:
    """Tile size x the ellipse-vs-tile cull (OpenCL): time, pairs, alpha evaluations and the
    image error against the fp64 torch reference (the culls are conservative: same image)."""
    from ..ops import rasterization, rasterization_torch
    from . import rasterize as br
    n, res = (1000, 96) if quick else (30_000, 256)
    scene = br.make_scene(n, res, res, 1)
    with torch.no_grad():
        ref, _, _ = rasterization_torch(*[t.double() for t in scene], res, res,
                                        sh_degree=br.SH_DEGREE)
    rows = []
    for tile in (8, 16, 32):
        for ellipse in (True, False):
            def fwd():
                with torch.no_grad():
                    return rasterization(*scene, res, res, sh_degree=br.SH_DEGREE,
                                         tile_size=tile, ellipse_test=ellipse, backend="opencl")
            img, _, meta = fwd()
            t = time_stats(fwd, 3 if quick else 5)
            abs_err, _ = max_errors([img], [ref])
            rows.append({"tile_size": tile, "ellipse_test": ellipse, "gaussians": n,
                         "size": f"{res}x{res}", **t, "max_abs_err": abs_err,
                         "pairs": int(meta["n_pairs"]), "pairs_bbox": int(meta["n_pairs_bbox"]),
                         "empty_tiles": int(meta["empty_tiles"]),
                         "evals": int(meta["gaussian_pixel_evals"]),
                         "stopped_early": int(meta["pixels_stopped_early"])})
    return rows


def fp32_vs_fp64(rows: List[Dict[str, object]]) -> List[Dict[str, object]]:
    """The OpenCL fp32 / fp64 pairs of the op tables side by side."""
    out = []
    for r in rows:
        if r["backend"] != "opencl" or r["dtype"] != "float32":
            continue
        twin = next((q for q in rows if q["backend"] == "opencl" and q["dtype"] == "float64"
                     and q["op"] == r["op"] and q["size"] == r["size"]
                     and q["mode"] == r["mode"]), None)
        if twin:
            out.append({"op": r["op"], "size": r["size"], "mode": r["mode"],
                        "fp32_ms": r["median_ms"], "fp64_ms": twin["median_ms"],
                        "fp64_cost": twin["median_ms"] / r["median_ms"],
                        "fp32_rel_err": r["max_rel_err"], "fp64_rel_err": twin["max_rel_err"]})
    return out


# -------------------------------------------------------------------------------- pipeline

class _StageClock:
    """Per-stage forward times (wrapped callables) and backward times: each stage's outputs get
    a gradient hook recording when their gradient arrives; a stage's backward is the time from
    that arrival to the next arrival upstream (autograd runs stages in reverse order, so this
    attribution is approximate where branches interleave, e.g. features that skip a stage)."""

    def __init__(self):
        self.fwd: Dict[str, float] = {}
        self.arrivals: Dict[str, float] = {}
        self.info: Dict[str, object] = {}

    def wrap(self, name: str, fn: Callable, outputs: Callable[[object], List[torch.Tensor]]):
        def wrapped(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            self.fwd[name] = self.fwd.get(name, 0.0) + time.perf_counter() - t0
            for t in outputs(out):
                if isinstance(t, torch.Tensor) and t.requires_grad:
                    t.register_hook(self._arrival(name))
            return out
        return wrapped

    def _arrival(self, name):
        def hook(grad):
            self.arrivals.setdefault(name, time.perf_counter())  # the first (latest-stage) one
        return hook

    def backward_times(self, t_start: float, t_end: float) -> Dict[str, float]:
        order = sorted(self.arrivals.items(), key=lambda kv: kv[1])
        out: Dict[str, float] = {}
        for i, (name, t) in enumerate(order):
            nxt = order[i + 1][1] if i + 1 < len(order) else t_end
            out[name] = out.get(name, 0.0) + (nxt - t)
        if order:
            out["(before first hook)"] = order[0][1] - t_start
        return out


def _pipeline_inputs(views: int, size: int):
    scene = _test_scene()
    idx = 8 + 3 * torch.arange(views)  # neighbours 3 frames apart on the smooth path
    imgs = torch.nn.functional.interpolate(scene.images[idx], size=(size, size),
                                           mode="bilinear", align_corners=False).clamp(0, 1)
    K = scene.Ks[idx].clone()
    K[:, :2] *= size / scene.images.shape[-1]
    target = idx[:1] + 1
    Kt = scene.Ks[target].clone()
    Kt[:, :2] *= size / scene.images.shape[-1]
    return (imgs[None], K[None], scene.viewmats[idx][None], torch.tensor([0.5]),
            torch.tensor([10.0]), scene.viewmats[target][None], Kt[None])


def pipeline_profile(views: int, size: int, backend: Optional[str]) -> Dict[str, object]:
    """One forward+backward of VolSplat cpu-small (untrained, seeded) plus render of one target
    view; per stage time and share, and what skipping saved; then a no-grad forward (inference)."""
    from ..model import matching as matching_mod, volsplat as volsplat_mod
    from ..runtime import use_backend
    torch.manual_seed(0)
    model = volsplat_mod.VolSplat.from_preset("cpu-small")
    images, Ks, viewmats, near, far, vm_t, K_t = _pipeline_inputs(views, size)
    clock = _StageClock()
    first = lambda o: [o] if isinstance(o, torch.Tensor) else list(o)  # noqa: E731
    cv_stats, raster_meta = [], []
    orig_cv = matching_mod.plane_sweep_cost_volume
    orig_raster = volsplat_mod.rasterization

    def cost_volume(*a, **k):
        cost, stats = orig_cv(*a, return_stats=True, **k)
        cv_stats.append(stats)
        return cost

    def rasterization(*a, **k):
        out = orig_raster(*a, **k)
        raster_meta.append(out[2])
        return out

    enc, tr = model.backbone.encoder, model.backbone.transformer
    patches = [(enc, "forward", clock.wrap("backbone", enc.forward, first)),
               (tr, "forward", clock.wrap("attention", tr.forward, first)),
               (model.depth, "forward",
                clock.wrap("depth", model.depth.forward, lambda o: [o["depth"], o["confidence"]])),
               (matching_mod, "plane_sweep_cost_volume",
                clock.wrap("cost volume", cost_volume, first)),
               (model.lifter, "forward", clock.wrap("lifting", model.lifter.forward,
                                                    lambda g: [g.feats])),
               (model.unet, "refine", clock.wrap("U-Net", model.unet.refine, first)),
               (model.head, "forward", clock.wrap("head", model.head.forward,
                                                  lambda o: list(o.values()))),
               (volsplat_mod, "rasterization", clock.wrap("render", rasterization,
                                                          lambda o: [o[0], o[1]]))]
    saved = [(obj, attr, getattr(obj, attr)) for obj, attr, _ in patches]
    scope = lambda: use_backend(backend) if backend else contextlib.nullcontext()  # noqa: E731
    try:
        for obj, attr, fn in patches:
            setattr(obj, attr, fn)
        for _ in range(2):  # a warm-up (kernel builds, allocator), then the measured pass
            clock.fwd.clear()
            clock.arrivals.clear()
            cv_stats.clear()
            raster_meta.clear()
            model.zero_grad(set_to_none=True)
            with scope():
                t0 = time.perf_counter()
                g, aux = model(images, Ks, viewmats, near, far, return_aux=True)
                img, alpha = model.render(g, vm_t, K_t, size, size)
                loss = img.square().mean() + alpha.mean()
                t1 = time.perf_counter()
                loss.backward()
                t2 = time.perf_counter()
    finally:
        for obj, attr, fn in saved:
            if obj is enc or obj is tr or obj is model.depth or obj is model.lifter \
                    or obj is model.unet or obj is model.head:
                delattr(obj, attr)  # the instance attribute shadowed the class method
            else:
                setattr(obj, attr, fn)
    fwd = dict(clock.fwd)
    # nested stages: the cost volume runs inside depth, attention after the encoder
    fwd["depth"] = fwd.get("depth", 0.0) - fwd.get("cost volume", 0.0)
    bwd = clock.backward_times(t1, t2)
    total_fwd, total_bwd = t1 - t0, t2 - t1
    stages = ["backbone", "attention", "cost volume", "depth", "lifting", "U-Net", "head",
              "render"]
    rows = []
    for s in stages:
        f, b = fwd.get(s, 0.0), bwd.get(s, 0.0)
        rows.append({"stage": s, "fwd_ms": 1e3 * f, "bwd_ms": 1e3 * b, "total_ms": 1e3 * (f + b),
                     "share": (f + b) / (total_fwd + total_bwd)})
    other_f = total_fwd - sum(fwd.get(s, 0.0) for s in stages)
    other_b = total_bwd - sum(bwd.get(s, 0.0) for s in stages)
    rows.append({"stage": "other (glue, loss)", "fwd_ms": 1e3 * other_f, "bwd_ms": 1e3 * other_b,
                 "total_ms": 1e3 * (other_f + other_b),
                 "share": (other_f + other_b) / (total_fwd + total_bwd)})
    grid = aux.get("voxels")
    skipped = {}
    if cv_stats:
        skipped["cost volume: skipped samples"] = (
            f"{sum(s.skipped_samples for s in cv_stats)} of {sum(s.samples for s in cv_stats)}")
        skipped["cost volume: skipped depth candidates"] = (
            f"{sum(s.skipped_candidates for s in cv_stats)} of "
            f"{sum(s.candidates for s in cv_stats)}")
    if grid is not None:
        skipped["lifting: points -> voxels"] = f"{images.shape[1] * size * size} -> {grid.num_voxels}"
        skipped["U-Net: empty kernel offsets (level 0, 3^3)"] = _empty_offsets(grid.coords)
    for m in raster_meta:
        if "n_culled" in m:
            skipped["render: culled Gaussians"] = f"{m['n_culled']} of {g.num}"
            skipped["render: empty tiles"] = f"{m['empty_tiles']} of {m['tile_width'] * m['tile_height']}"
            skipped["render: pixels stopped early"] = f"{m['pixels_stopped_early']} of {size * size}"
            skipped["render: tile pairs (ellipse test vs box)"] = f"{m['n_pairs']} vs {m['n_pairs_bbox']}"
    with scope(), torch.no_grad():
        t_inf = time_stats(lambda: model(images, Ks, viewmats, near, far), 1, warmup=1)
    return {"views": views, "size": size, "gaussians": g.num, "fwd_ms": 1e3 * total_fwd,
            "bwd_ms": 1e3 * total_bwd, "inference_ms": t_inf["median_ms"], "stages": rows,
            "skipped": skipped}


def _empty_offsets(coords: torch.Tensor) -> str:
    from ..ops import build_kernel_map
    kmap = build_kernel_map(coords, 3, 1)
    per = kmap.pairs_per_offset()
    dense = coords.shape[0] * len(per)
    return (f"{sum(1 for p in per if p == 0)} of {len(per)} offsets empty; "
            f"{kmap.num_pairs} pairs vs {dense} dense (site x offset)")


# -------------------------------------------------------------------------------- output

def _fmt(v):
    if isinstance(v, float):
        if math.isnan(v) or math.isinf(v):
            return str(v)
        return f"{v:.3g}" if (abs(v) < 1e-2 and v != 0) or abs(v) >= 1e4 else f"{v:.2f}"
    return str(v)


def markdown(rows: List[Dict[str, object]], columns: Optional[Sequence[str]] = None) -> str:
    if not rows:
        return "(no rows)"
    if columns is None:
        columns = []
        for r in rows:
            columns += [k for k in r if k not in columns]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


OP_COLUMNS = ["op", "size", "mode", "backend", "dtype", "median_ms", "min_ms", "max_ms",
              "speedup_vs_torch", "max_abs_err", "max_rel_err", "throughput", "unit", "peak_mib"]


def plot(results: Dict[str, object], path: str) -> Optional[str]:
    """One figure, a panel per sweep (time against error); returns a message if skipped."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return ("--plot skipped: matplotlib is not installed "
                "(pip install 'volsplat-cl[plot]' or matplotlib)")
    panels = [("cost_volume_D", "median_ms", "wta_abs_rel_median", "D",
               "cost volume: D candidates", "WTA depth abs-rel error (median)"),
              ("voxel_size", "voxelize_ms", "psnr_db", "voxel_size", "voxel size",
               "PSNR of the voxel splat (dB)"),
              ("raster_tiles", "median_ms", "pairs", "tile_size", "rasterizer tile size",
               "tile-Gaussian pairs (error: see table)"),
              ("fp32_vs_fp64", None, None, None, "fp32 vs fp64", "max rel err vs fp64 ref")]
    panels = [p for p in panels if results.get("sweeps", {}).get(p[0])]
    if not panels:
        return "--plot skipped: no sweep ran"
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    for ax, (key, x, y, label, title, ylabel) in zip(axes[0], panels):
        rows = results["sweeps"][key]
        if key == "fp32_vs_fp64":
            for prec in ("fp32", "fp64"):
                xs = [r[f"{prec}_ms"] for r in rows]
                ys = [max(r[f"{prec}_rel_err"], 1e-17) for r in rows]
                ax.scatter(xs, ys, label=prec)
                for r, a, b in zip(rows, xs, ys):
                    ax.annotate(f"{r['op']} {r['mode']}", (a, b), fontsize=6)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.legend()
        elif key == "raster_tiles":
            for ell in (True, False):
                sel = [r for r in rows if r["ellipse_test"] == ell]
                ax.plot([r[x] for r in sel], [r[y] for r in sel], "o-",
                        label=f"ellipse test {'on' if ell else 'off'}")
                for r in sel:
                    ax.annotate(str(r[label]), (r[x], r[y]), fontsize=7)
            ax.legend()
        else:
            ax.plot([r[x] for r in rows], [r[y] for r in rows], "o-")
            for r in rows:
                ax.annotate(str(r[label]), (r[x], r[y]), fontsize=7)
        ax.set_title(title)
        ax.set_xlabel("time (ms)")
        ax.set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return None


def matmul_peak_gflops(n: int = 1024, repeats: int = 5) -> float:
    """torch fp32 matmul GFLOP/s at n² (median of ``repeats``): this run's practical CPU peak,
    against which the kernels' rates are quoted (machines differ between sessions)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    ms = time_stats(lambda: a @ b, repeats, warmup=1)["median_ms"]
    return 2 * n ** 3 / (ms * 1e6)


def run_bench(ops: Sequence[str], quick: bool, detail: bool = False,
              log: Callable[[str], None] = print) -> Dict[str, object]:
    from ..runtime import opencl_available, get_runtime
    have_cl = opencl_available()
    fp64 = True
    if have_cl:
        rt = get_runtime()
        device = f"{rt.device_name} ({rt.info.version}; driver {rt.info.driver})"
        fp64 = rt.supports_dtype(torch.float64)
    else:
        device = "none (torch backend only)"
    results: Dict[str, object] = {"device": device, "quick": quick, "load_before": machine_load(),
                                  "fp64": fp64, "matmul_gflops": matmul_peak_gflops(),
                                  "threads": torch.get_num_threads(),
                                  "ops": [], "sweeps": {}, "pipeline": [], "detail": {}}
    log(f"device: {device}; torch fp32 matmul 1024²: {results['matmul_gflops']:.0f} GFLOP/s; "
        f"load {results['load_before']}")
    if have_cl and not fp64:
        log("the device has no fp64 (cl_khr_fp64): its fp64 rows are skipped")
    repeats = 7 if quick else 5  # quick sizes take milliseconds: more samples, same minute
    t_start = time.perf_counter()
    backend = "opencl" if have_cl else "torch"
    for op in ops:
        if op == "pipeline":
            for views, size in (((2, 64),) if quick else ((2, 64), (6, 256))):
                log(f"pipeline {views} views {size}^2 ...")
                results["pipeline"].append(pipeline_profile(views, size, backend))
            continue
        for case in CASE_BUILDERS[op](quick):
            log(f"{op} {case.size} ...")
            results["ops"] += bench_case(case, repeats, have_cl, fp64)
        log(f"sweep for {op} ...")
        if op == "cost_volume":
            results["sweeps"]["cost_volume_D"] = sweep_cost_volume_depths(quick, backend)
        elif op == "voxel":
            results["sweeps"]["voxel_size"] = sweep_voxel_size(quick, backend)
        elif op == "rasterize" and have_cl:
            results["sweeps"]["raster_tiles"] = sweep_raster_tiles(quick)
        if detail:
            mod = importlib.import_module(f".{op}", __name__)
            results["detail"][op] = mod.run(quick=quick)
    results["sweeps"]["fp32_vs_fp64"] = fp32_vs_fp64(results["ops"])
    results["wall_s"] = time.perf_counter() - t_start
    results["load_after"] = machine_load()
    return results


def report(results: Dict[str, object]) -> str:
    out = [f"# volsplat-cl bench ({'quick' if results['quick'] else 'full'})",
           f"device: {results['device']}; load before {results['load_before']}, after "
           f"{results['load_after']}; wall {results['wall_s']:.1f} s",
           f"torch fp32 matmul 1024² on this machine, same run: {results['matmul_gflops']:.0f} "
           f"GFLOP/s ({results['threads']} threads)"
           + ("" if results["fp64"] else "; the device has no fp64: no OpenCL fp64 rows"),
           "errors: against the fp64 torch reference (fwd: outputs, fwd+bwd: gradients); "
           "peak_mib: growth of the process peak RSS over one call (host memory; includes "
           "OpenCL buffers only on host-unified devices)"]
    if results["ops"]:
        out += ["", "## Kernels", markdown(results["ops"], OP_COLUMNS)]
    titles = {"cost_volume_D": "Sweep: cost-volume candidates D vs depth error (packaged test "
                               "split 128^2, true depth, 5x5 patch features, 4 sources)",
              "voxel_size": "Sweep: voxel size vs Gaussians / time / PSNR (non-learned voxel "
                            "splat of true-depth points, isolating the voxel size from the learned model)",
              "raster_tiles": "Sweep: rasterizer tile size x ellipse-vs-tile cull",
              "fp32_vs_fp64": "Sweep: fp32 vs fp64 (OpenCL)"}
    for key, rows in results["sweeps"].items():
        if rows:
            out += ["", f"## {titles[key]}", markdown(rows)]
    for p in results["pipeline"]:
        out += ["", f"## Pipeline: {p['views']} views {p['size']}^2 ({p['gaussians']} Gaussians)"
                    f": fwd {p['fwd_ms']:.0f} ms, bwd {p['bwd_ms']:.0f} ms, inference "
                    f"(no grad) {p['inference_ms']:.0f} ms",
                markdown(p["stages"]), "", "What skipping saved:"]
        out += [f"- {k}: {v}" for k, v in p["skipped"].items()]
    for op, rows in results["detail"].items():
        out += ["", f"## volsplat_cl/bench/{op}.py run(quick={results['quick']})", markdown(rows)]
    return "\n".join(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ops", default=",".join(OPS),
                        help=f"comma-separated subset of {','.join(OPS)} (default: all)")
    parser.add_argument("--device", default=argparse.SUPPRESS,
                        help="OpenCL device index or name substring")
    parser.add_argument("--quick", action="store_true", help="small sizes (< 1 min unloaded)")
    parser.add_argument("--json", default=None, help="write all results to this JSON file")
    parser.add_argument("--plot", default=None, help="write the sweeps' figure (matplotlib)")
    parser.add_argument("--detail", action="store_true",
                        help="also print each volsplat_cl/bench/<op>.py run(quick) table")


def main_from_args(args: argparse.Namespace) -> int:
    if getattr(args, "device", None) is not None:
        os.environ["VOLSPLAT_CL_DEVICE"] = str(args.device)
    ops = [o.strip() for o in args.ops.split(",") if o.strip()]
    bad = [o for o in ops if o not in OPS]
    if bad:
        raise ValueError(f"--ops: unknown {bad}; choose from {','.join(OPS)}")
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    results = run_bench(ops, args.quick, args.detail, log)
    print(report(results))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1, default=str)
    if args.plot:
        msg = plot(results, args.plot)
        print(msg or f"plot written to {args.plot}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="volsplat-cl bench", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return main_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
