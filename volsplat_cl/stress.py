"""``volsplat-cl stress``: every kernel family under adversarial inputs, forward and backward.

Each case runs in float32 on the chosen backend (the OpenCL device, or the torch backend when
there is none) and in float64 on the torch reference; it reports the max error of the outputs
(forward) and of the gradients of a fixed random projection of them (backward), each relative
to the max |fp64 value| of that tensor, and whether every fp32 value stayed finite. A case
fails on any non-finite value, on an error beyond its stated tolerance, or on an exception.
Magnitudes that legitimately overflow fp32 (features of 1e20 multiplied by features of 1e20
would be 1e40) are defined as a pair scaled by 1e20 and 1e-20, so the exact results are
representable in fp32 while the inputs are extreme.

Sizes: ``test`` (the pytest suite), ``quick`` and ``full`` (the issue's counts: 10^6 points in
one voxel, 10^5 overlapping Gaussians) differ only in the sizes of the large cases.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch

from .testing import relative_error

SCALES = ("test", "quick", "full")


@dataclasses.dataclass
class StressCase:
    family: str
    name: str
    definition: str
    fwd_tol: float      # max |err| / max |fp64| of the outputs
    bwd_tol: float      # the same for the gradients
    why: str            # why the tolerance is what it is
    make: Callable[[str], Tuple]            # scale -> fp64 inputs (tuple of tensors/values)
    run: Callable[[Tuple, str], Tuple[List[torch.Tensor], List[torch.Tensor]]]
    # run(inputs cast to the dtype, backend) -> (outputs, gradients)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _cast(inputs: Tuple, dtype) -> Tuple:
    return tuple(t.to(dtype) if isinstance(t, torch.Tensor) and t.is_floating_point() else t
                 for t in inputs)


def _upstream(shape, dtype, seed=7):
    return torch.randn(shape, generator=_gen(seed), dtype=torch.float64).to(dtype)


def _expanded_ones(shape, dtype, seed=None):
    """The upstream gradient of ``out.sum()``: a stride-0 view, which an op must copy (and
    keep alive) before a device reads it."""
    return torch.ones((), dtype=dtype).expand(shape)


def _repeated(run, times: int):
    """Run forward+backward ``times`` times with an expanded upstream gradient and return every
    call's outputs and gradients: catches buffers reused, or freed, between calls."""
    def wrapped(inputs, backend):
        outs, grads = [], []
        for _ in range(times):
            o, g = run(inputs, backend, upstream=_expanded_ones)
            outs += o
            grads += g
        return outs, grads
    return wrapped


# -------------------------------------------------------------------------------- cost volume

def _cv_cameras(h: int, w: int):
    """Reference camera and 2 sources 0.2 m to each side, looking at the same scene."""
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * h, h / 2], [0, 0, 1]], dtype=torch.float64)
    r2s = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    r2s[0, 0, 3], r2s[1, 0, 3] = -0.2, 0.2
    r2s[1, 1, 3] = 0.05
    return K[None], K.expand(1, 2, 3, 3).clone(), r2s[None]


def _cv_make(ref_scale: float, src_scale: float, near: float, far: float, b_empty=False):
    def make(scale):
        from .ops import inverse_depth_candidates
        h = w = 16 if scale == "test" else 32
        c, d = 16, (8 if scale == "test" else 32)
        g = _gen(1)
        ref = torch.randn(1, c, h, w, generator=g, dtype=torch.float64) * ref_scale
        src = torch.randn(1, 2, c, h, w, generator=g, dtype=torch.float64) * src_scale
        K_ref, K_src, r2s = _cv_cameras(h, w)
        depths = inverse_depth_candidates(torch.tensor([near], dtype=torch.float64),
                                          torch.tensor([far], dtype=torch.float64), d)
        if b_empty:
            ref, src = ref[:0], src[:0]
            K_ref, K_src, r2s, depths = K_ref[:0], K_src[:0], r2s[:0], depths[:0]
        return ref, src, K_ref, K_src, r2s, depths
    return make


def _cv_run(inputs, backend, upstream=None):
    from .ops import plane_sweep_cost_volume
    ref, src = (t.clone().requires_grad_(True) for t in inputs[:2])
    cost = plane_sweep_cost_volume(ref, src, *inputs[2:], backend=backend)
    cost.backward((upstream or _upstream)(cost.shape, cost.dtype))
    return [cost.detach()], [ref.grad, src.grad]


# -------------------------------------------------------------------------------- voxels

def _vox_one_voxel(scale):
    n = {"test": 100_000, "quick": 1_000_000, "full": 1_000_000}[scale]
    g = _gen(2)
    pts = 0.3 + 0.05 * torch.rand(n, 3, generator=g, dtype=torch.float64)  # all in voxel (3,3,3)
    # a large common offset makes naive fp32 summation lose the fluctuations
    feats = 100.0 + torch.randn(n, 4, generator=g, dtype=torch.float64)
    return pts, feats, 0.1


def _vox_make(feat_scale: float, n: int = 5000, empty=False):
    def make(scale):
        g = _gen(3)
        m = 0 if empty else n
        pts = torch.rand(m, 3, generator=g, dtype=torch.float64) * 2.0
        feats = torch.randn(m, 8, generator=g, dtype=torch.float64) * feat_scale
        return pts, feats, 0.1
    return make


def _vox_run(inputs, backend, upstream=None):
    from .ops import voxel_scatter_mean
    pts, feats, vs = inputs
    f = feats.clone().requires_grad_(True)
    grid = voxel_scatter_mean(pts, f, vs, backend=backend)
    if grid.num_voxels:
        grid.feats.backward((upstream or _upstream)(grid.feats.shape, grid.feats.dtype))
        grad = f.grad
    else:
        grad = torch.zeros_like(feats)
    return [grid.feats.detach(), grid.mean_points], [grad]


# -------------------------------------------------------------------------------- sparse conv

def _sc_make(feat_scale: float, weight_scale: float, empty=False, dense=False):
    def make(scale):
        g = _gen(4)
        if dense:  # a full 10^3 block: every site has all 27 neighbours but the faces
            ax = torch.arange(10)
            ijk = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        else:
            ijk = torch.unique(torch.randint(0, 24, (0 if empty else 3000, 3), generator=g), dim=0)
        coords = torch.cat([torch.zeros(ijk.shape[0], 1, dtype=torch.long), ijk], 1).int()
        cin, cout = 16, 16
        feats = torch.randn(coords.shape[0], cin, generator=g, dtype=torch.float64) * feat_scale
        weight = (torch.randn(27, cin, cout, generator=g, dtype=torch.float64)
                  / math.sqrt(27 * cin) * weight_scale)
        bias = torch.randn(cout, generator=g, dtype=torch.float64)
        return feats, coords, weight, bias
    return make


def _sc_run(inputs, backend, upstream=None):
    from .ops import sparse_conv3d
    feats, coords, weight, bias = inputs
    x, w, b = (t.clone().requires_grad_(True) for t in (feats, weight, bias))
    out, _ = sparse_conv3d(x, coords, w, b, 3, 1, backend=backend)
    if out.numel():
        out.backward((upstream or _upstream)(out.shape, out.dtype))
        grads = [x.grad, w.grad, b.grad]
    else:
        grads = []
    return [out.detach()], grads


# -------------------------------------------------------------------------------- rasterizer

_RES = 32


def _camera():
    viewmat = torch.eye(4, dtype=torch.float64)[None]
    f = 0.9 * _RES
    K = torch.tensor([[f, 0, _RES / 2], [0, f, _RES / 2], [0, 0, 1]], dtype=torch.float64)[None]
    return viewmat, K


def _gauss(n, g, z=(2.0, 4.0), scale=0.05):
    means = torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5
    means[:, :2] *= 1.2
    means[:, 2] = z[0] + (z[1] - z[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    scales = scale * torch.exp(0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opac = 0.1 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    return means, quats, scales, opac, colors


def _rs_make(kind: str):
    def make(scale):
        g = _gen(5)
        n = 300
        kw = {}
        if kind == "overlap":
            n = {"test": 10_000, "quick": 100_000, "full": 100_000}[scale]
        if kind == "empty":
            n = 0
        means, quats, scales, opac, colors = _gauss(n, g)
        if kind == "degenerate":
            scales[: n // 2, 2] = 1e-8          # flat disks (rank-2 covariance)
            scales[n // 2:] = 1e-8              # points (rank 0: eps2d alone keeps them)
        elif kind == "huge":
            scales[: n // 3] = 1e3              # covering the camera and the whole view
        elif kind == "needles":
            # needles 10 long, 0.05 wide: covariance condition 4e4, well inside fp32's 1/eps
            # (1.7e7; errors grow ~ condition x eps = 2.4e-3). At length 1e3 (condition 4e8) the covariance itself is not representable
            # in fp32 (its small eigenvalues drown in the rounding of the large one): both fp32
            # backends then differ from fp64 by O(1), which is fp32, not a kernel defect.
            scales[: n // 3, 0] = 10.0
        elif kind == "depths":
            z = torch.exp(torch.empty(n, dtype=torch.float64).uniform_(
                math.log(1e-3), math.log(1e4), generator=g))
            means[:, :2] *= z[:, None]
            means[:, 2] = z
            scales *= z[:, None]                 # similar screen size at every depth
            kw = dict(near_plane=1e-4, far_plane=1e5)
        elif kind == "overlap":
            means[:, :2] = 0.01 * torch.randn(n, 2, generator=g, dtype=torch.float64)
            # anisotropic, so the rotation gradient is not identically zero
            scales[:] = 0.5 * torch.exp(0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64))
            opac[:] = 0.05 + 0.1 * torch.rand(n, generator=g, dtype=torch.float64)
        elif kind == "colors_big":
            colors *= 1e20
        elif kind == "colors_small":
            colors *= 1e-20
        viewmat, K = _camera()
        return means, quats, scales, opac, colors, viewmat, K, kw
    return make


def _rs_run(inputs, backend, upstream=None):
    from .ops import rasterization
    *tensors, viewmat, K, kw = inputs
    leaves = [t.clone().requires_grad_(True) for t in tensors]
    img, alpha, _ = rasterization(*leaves, viewmat, K, _RES, _RES, backend=backend, **kw)
    if leaves[0].shape[0]:
        up = upstream or _upstream
        torch.autograd.backward([img, alpha], [up(img.shape, img.dtype),
                                               up(alpha.shape, alpha.dtype, seed=8)])
        grads = [t.grad for t in leaves]
    else:
        grads = []
    return [img.detach(), alpha.detach()], grads


# -------------------------------------------------------------------------------- the cases

_CV_TOL = ("fp32 sums of C=16 products and bilinear weights: ~1e-6 relative; 1e-4 leaves room "
           "for sample positions rounded in fp32 at the image border")
_VOX_TOL = ("a mean of fp32 values: compensated sums keep ~1e-7; 1e-5 flags naive "
            "accumulation (10^6 values of ~100 drift by ~1e-2)")
_SC_TOL = ("fp32 GEMM over 27*16 products: ~1e-6 relative to the largest output; the weight "
           "gradient sums up to 3000 rows: 1e-4")
_RS_TOL = ("the 1/255 alpha skip and the T < 1e-4 stop are thresholds: one Gaussian may flip "
           "at a pixel between fp32 and fp64, a jump <= 1/255 of the colour scale (4e-3); "
           "gradients of such pixels change by up to the same relative amount of their largest "
           "value, so 2e-2")


def cases() -> List[StressCase]:
    cv, vox, sc, rs = "cost_volume", "voxel", "sparse_conv", "rasterize"
    return [
        StressCase(cv, "depths 1e-3..1e4", "candidates uniform in inverse depth from 1e-3 to "
                   "1e4 m (most land far outside the source images or at infinity)",
                   1e-4, 1e-4, _CV_TOL, _cv_make(1.0, 1.0, 1e-3, 1e4), _cv_run),
        StressCase(cv, "features 1e20 x 1e-20", "reference features x1e20, source features "
                   "x1e-20 (exact costs O(1))", 1e-4, 1e-4, _CV_TOL,
                   _cv_make(1e20, 1e-20, 0.5, 20.0), _cv_run),
        StressCase(cv, "features 1e-20 x 1e20", "reference x1e-20, source x1e20",
                   1e-4, 1e-4, _CV_TOL, _cv_make(1e-20, 1e20, 0.5, 20.0), _cv_run),
        StressCase(cv, "empty batch", "B = 0", 0.0, 0.0, "nothing to compute",
                   _cv_make(1.0, 1.0, 0.5, 20.0, b_empty=True), _cv_run),
        StressCase(vox, "1e6 points in one voxel", "all points in voxel (3,3,3), features "
                   "100 + N(0,1) (10^5 in the test suite)", 1e-5, 1e-5, _VOX_TOL,
                   _vox_one_voxel, _vox_run),
        StressCase(vox, "features 1e20", "5000 points, features x1e20", 1e-5, 1e-5, _VOX_TOL,
                   _vox_make(1e20), _vox_run),
        StressCase(vox, "features 1e-20", "5000 points, features x1e-20", 1e-5, 1e-5,
                   _VOX_TOL, _vox_make(1e-20), _vox_run),
        StressCase(vox, "empty", "P = 0", 0.0, 0.0, "nothing to compute",
                   _vox_make(1.0, empty=True), _vox_run),
        StressCase(sc, "features 1e20 x weights 1e-20", "feats x1e20, weight x1e-20 (outputs "
                   "O(1), weight gradient ~1e20)", 1e-4, 1e-4, _SC_TOL,
                   _sc_make(1e20, 1e-20), _sc_run),
        StressCase(sc, "features 1e-20 x weights 1e20", "feats x1e-20, weight x1e20",
                   1e-4, 1e-4, _SC_TOL, _sc_make(1e-20, 1e20), _sc_run),
        StressCase(sc, "dense 10^3 block", "every interior site has all 27 neighbours",
                   1e-4, 1e-4, _SC_TOL, _sc_make(1.0, 1.0, dense=True), _sc_run),
        StressCase(sc, "empty", "M = 0 sites", 0.0, 0.0, "nothing to compute",
                   _sc_make(1.0, 1.0, empty=True), _sc_run),
        StressCase(rs, "degenerate covariances", "half flat disks (one scale 1e-8), half "
                   "points (all scales 1e-8: only eps2d = 0.3 px^2 keeps them)", 4e-3, 2e-2,
                   _RS_TOL, _rs_make("degenerate"), _rs_run),
        StressCase(rs, "huge covariances", "a third with all scales 1e3 (enclosing the camera "
                   "and the whole view)", 4e-3, 2e-2, _RS_TOL, _rs_make("huge"), _rs_run),
        StressCase(rs, "needle covariances", "a third 10 x 0.05 x 0.05 needles across the view "
                   "(condition 4e4; 1e3-long needles, condition 4e8, exceed fp32 itself)",
                   4e-3, 2e-2, _RS_TOL, _rs_make("needles"), _rs_run),
        StressCase(rs, "depths 1e-3..1e4", "log-uniform depths 1e-3 to 1e4 m, sizes "
                   "proportional to depth, near 1e-4, far 1e5", 4e-3, 2e-2, _RS_TOL,
                   _rs_make("depths"), _rs_run),
        StressCase(rs, "1e5 overlapping Gaussians", "10^5 Gaussians (10^4 in the test suite) "
                   "on the optical axis, scale 0.5: every pixel saturates and stops early",
                   4e-3, 2e-2, _RS_TOL, _rs_make("overlap"), _rs_run),
        StressCase(rs, "colours 1e20", "300 Gaussians, colours x1e20", 4e-3, 2e-2, _RS_TOL,
                   _rs_make("colors_big"), _rs_run),
        StressCase(rs, "colours 1e-20", "300 Gaussians, colours x1e-20", 4e-3, 2e-2, _RS_TOL,
                   _rs_make("colors_small"), _rs_run),
        StressCase(rs, "empty", "N = 0 Gaussians", 0.0, 0.0, "nothing to compute",
                   _rs_make("empty"), _rs_run),
    ] + [
        StressCase(fam, f"{times}x fwd+bwd, upstream of sum()", f"the same call {times} times, each "
                   "backward fed the stride-0 gradient of out.sum() (pooled and temporary "
                   "buffers reused between calls)", tol_f, tol_b, why, make, _repeated(run, times))
        for fam, make, run, tol_f, tol_b, why, times in (
            (cv, _cv_make(1.0, 1.0, 0.5, 20.0), _cv_run, 1e-4, 1e-4, _CV_TOL, 4),
            (vox, _vox_make(1.0), _vox_run, 1e-5, 1e-5, _VOX_TOL, 4),
            (sc, _sc_make(1.0, 1.0), _sc_run, 1e-4, 1e-4, _SC_TOL, 4),
            (rs, _rs_make("plain"), _rs_run, 4e-3, 2e-2, _RS_TOL, 2))]


def _all_finite(tensors: Sequence[torch.Tensor]) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors if t is not None)


def run_case(case: StressCase, backend: str, scale: str = "quick") -> Dict[str, object]:
    """Run one case; the row's ``ok`` is False on non-finite values, errors beyond tolerance
    or an exception (its text in ``error``)."""
    row: Dict[str, object] = {"family": case.family, "case": case.name, "backend": backend,
                              "fwd_tol": case.fwd_tol, "bwd_tol": case.bwd_tol}
    t0 = time.perf_counter()
    try:
        inputs64 = case.make(scale)
        out64, grad64 = case.run(inputs64, "torch")
        out32, grad32 = case.run(_cast(inputs64, torch.float32), backend)
        row["fwd_rel_err"] = relative_error(out32, out64)
        row["bwd_rel_err"] = relative_error(grad32, grad64)
        row["finite"] = _all_finite(out32) and _all_finite(grad32)
        row["ref_finite"] = _all_finite(out64) and _all_finite(grad64)
        shapes_ok = all(a.shape == b.shape for a, b in zip(out32 + grad32, out64 + grad64))
        row["ok"] = bool(row["finite"] and shapes_ok and row["fwd_rel_err"] <= case.fwd_tol
                         and row["bwd_rel_err"] <= case.bwd_tol)
        if not shapes_ok:
            row["error"] = "output shapes differ from the fp64 reference"
    except Exception as exc:  # a crash is a failure of the case, reported, not raised
        row.update(ok=False, finite=False, error=f"{type(exc).__name__}: {exc}")
    row["seconds"] = time.perf_counter() - t0
    return row


def run_stress(backend: Optional[str] = None, scale: str = "quick",
               log: Callable[[str], None] = lambda m: None) -> List[Dict[str, object]]:
    from .runtime import opencl_available
    if backend is None:
        backend = "opencl" if opencl_available() else "torch"
    rows = []
    for case in cases():
        log(f"{case.family}: {case.name} ...")
        rows.append(run_case(case, backend, scale))
    return rows


def main_from_args(args: argparse.Namespace) -> int:
    from .bench import machine_load, markdown
    from .runtime import get_runtime, opencl_available
    if getattr(args, "device", None) is not None:
        os.environ["VOLSPLAT_CL_DEVICE"] = str(args.device)
    have_cl = opencl_available()
    backend = "opencl" if have_cl else "torch"
    device = get_runtime().device_name if have_cl else "none: torch backend in fp32"
    scale = "quick" if args.quick else "full"
    print(f"# volsplat-cl stress ({scale}); device: {device}; load {machine_load()}")
    rows = run_stress(backend, scale, log=lambda m: print(m, file=sys.stderr, flush=True))
    cols = ["family", "case", "backend", "fwd_rel_err", "fwd_tol", "bwd_rel_err", "bwd_tol",
            "finite", "ok", "seconds", "error"]
    print(markdown(rows, cols))
    print("\nDefinitions and tolerances:")
    for c in cases():
        print(f"- {c.family} / {c.name}: {c.definition}. Tolerance fwd {c.fwd_tol:g}, bwd "
              f"{c.bwd_tol:g}: {c.why}.")
    failed = [r for r in rows if not r["ok"]]
    print(f"\n{len(rows) - len(failed)} of {len(rows)} cases passed" +
          (f"; FAILED: {', '.join(r['family'] + '/' + r['case'] for r in failed)}" if failed else ""))
    return 1 if failed else 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=argparse.SUPPRESS,
                        help="OpenCL device index or name substring")
    parser.add_argument("--quick", action="store_true",
                        help="the quick sizes (the large cases keep the issue's counts)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="volsplat-cl stress", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return main_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
