"""Small cases of every kernel, run on the OpenCL backend and checked against the torch
reference; tests/test_oclgrind.py runs each family in a subprocess on the Oclgrind simulator,
which reports invalid memory accesses, data races and uninitialised reads.

    python tests/oclgrind_cases.py FAMILY     # FAMILY in CASES; exits non-zero on a mismatch

Inputs are tiny (Oclgrind interprets every instruction) but cover each specialisation the code
builds: float and double, channel counts on and off the vector width, batches, empty chunks.
"""
from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from volsplat_cl import runtime  # noqa: E402
from volsplat_cl.ops import (plane_sweep_cost_volume, primitives, rasterization,  # noqa: E402
                             sparse_conv3d, voxel_scatter_mean, voxel_scatter_mean_reference)


def _dtypes():
    rt = runtime.get_runtime()
    return [torch.float32] + ([torch.float64] if rt.limits.fp64 else [])


def case_primitives():
    rt = runtime.get_runtime()
    for n in (1, 37, 300):
        vals = torch.randint(0, 4, (n,), dtype=torch.int32)
        out = rt.empty((n,), torch.int32)
        total = primitives.exclusive_scan(rt, rt.upload(vals), n, out=out)
        assert total == int(vals.sum())
        assert torch.equal(out.torch().long(), primitives.exclusive_scan_reference(vals))
        keys = torch.randint(0, 1 << 12, (n,), dtype=torch.int64)
        sk, perm = primitives.radix_sort_pairs(rt, rt.upload(keys), n, 12)
        host_perm = torch.empty(n, dtype=torch.int32)
        rt.cl.enqueue_copy(rt.queue, host_perm.numpy(), perm.buf, is_blocking=True)
        assert torch.equal(host_perm.long(), primitives.radix_sort_pairs_reference(keys)[1])


def case_voxel():
    for dtype in _dtypes():
        for channels in (1, 5, 16, 19):
            pts = (torch.randn(120, 3) * 0.6).to(dtype)
            feats = torch.randn(120, channels, dtype=dtype, requires_grad=True)
            batch = torch.randint(0, 3, (120,))
            got = voxel_scatter_mean(pts, feats, 0.4, batch_index=batch, backend="opencl")
            ref = voxel_scatter_mean_reference(pts, feats, 0.4, batch_index=batch)
            assert torch.equal(got.coords, ref.coords) and torch.equal(got.counts, ref.counts)
            tol = 1e-5 if dtype == torch.float32 else 1e-12
            torch.testing.assert_close(got.feats, ref.feats, rtol=tol, atol=tol)
            torch.testing.assert_close(got.mean_points, ref.mean_points, rtol=tol, atol=tol)
            up = torch.randn_like(ref.feats)
            (g_cl,) = torch.autograd.grad((got.feats * up).sum(), feats)
            (g_ref,) = torch.autograd.grad((ref.feats * up).sum(), feats)
            torch.testing.assert_close(g_cl, g_ref, rtol=tol, atol=tol)


def _both_backends(fn, inputs, tol):
    """Run ``fn(*inputs, backend)`` on OpenCL and torch; compare outputs and input gradients."""
    results = []
    for backend in ("opencl", "torch"):
        leaves = [t.detach().clone().requires_grad_(t.is_floating_point()) for t in inputs]
        out = fn(*leaves, backend=backend)
        out = out if isinstance(out, tuple) else (out,)
        floats = [o for o in out if isinstance(o, torch.Tensor) and o.is_floating_point()]
        g = torch.Generator().manual_seed(1)
        loss = sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in floats)
        grads = torch.autograd.grad(loss, [t for t in leaves if t.requires_grad],
                                    allow_unused=True)
        results.append((floats, grads))
    (o1, g1), (o2, g2) = results
    for a, b in zip(o1, o2):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    for a, b in zip(g1, g2):
        if a is None or b is None:
            assert a is None and b is None
            continue
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)


def _camera(dtype, h, w):
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]], dtype=dtype)
    return K


def case_cost_volume():
    for dtype in _dtypes():
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        for channels, per_pixel in ((5, False), (16, True)):
            b, s, h, w, d = 1, 2, 6, 7, 4
            ref = torch.randn(b, channels, h, w, dtype=dtype)
            src = torch.randn(b, s, channels, h, w, dtype=dtype)
            K = _camera(dtype, h, w)
            pose = torch.eye(4, dtype=dtype).repeat(b, s, 1, 1)
            pose[:, 0, 0, 3], pose[:, 1, 1, 3] = 0.3, -0.2
            if per_pixel:
                depths = 1.0 + 3.0 * torch.rand(b, d, h, w, dtype=dtype)
            else:
                depths = torch.linspace(1.0, 4.0, d, dtype=dtype).repeat(b, 1)
            Ks_src = K.repeat(b, s, 1, 1)
            _both_backends(lambda r, sr, backend: plane_sweep_cost_volume(
                r, sr, K.repeat(b, 1, 1), Ks_src, pose, depths, backend=backend),
                [ref, src], tol)


def case_sparse_conv():
    for dtype in _dtypes():
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        ijk = torch.unique(torch.randint(-3, 4, (40, 3)), dim=0)
        coords = torch.cat([torch.randint(0, 2, (len(ijk), 1)), ijk], 1)
        coords = torch.unique(coords, dim=0).to(torch.int32)
        m = coords.shape[0]
        for cin, cout, ks, stride in ((3, 4, 3, 1), (5, 17, 2, 2), (4, 3, 3, 2)):
            feats = torch.randn(m, cin, dtype=dtype)
            weight = torch.randn(ks ** 3, cin, cout, dtype=dtype) * 0.3
            bias = torch.randn(cout, dtype=dtype)
            _both_backends(lambda f, wt, bs, backend: sparse_conv3d(
                f, coords, wt, bs, kernel_size=ks, stride=stride, backend=backend)[0],
                [feats, weight, bias], tol)
            if stride == 2:
                coarse, coarse_coords = sparse_conv3d(feats, coords, weight, bias, ks, 2,
                                                      backend="torch")
                wt = torch.randn(ks ** 3, cout, cin, dtype=dtype) * 0.3
                _both_backends(lambda f, w2, backend: sparse_conv3d(
                    f, coarse_coords, w2, None, kernel_size=ks, stride=2, transposed=True,
                    out_coords=coords, backend=backend)[0],
                    [coarse.detach(), wt], tol)

        # a shuffled 5^3 block: its box is small enough for the occupancy bitmap (the
        # submanifold count and 3^3 emit kernels), and the sort's permutation is no identity
        r = torch.arange(5)
        block = torch.cat([torch.zeros(125, 1, dtype=torch.long), torch.cartesian_prod(r, r, r)], 1)
        block = block[torch.randperm(125)].to(torch.int32)
        feats = torch.randn(125, 3, dtype=dtype)
        weight = torch.randn(27, 3, 4, dtype=dtype) * 0.3
        _both_backends(lambda f, wt, backend: sparse_conv3d(
            f, block, wt, None, kernel_size=3, stride=1, backend=backend)[0], [feats, weight], tol)


def case_rasterize():
    for dtype in _dtypes():
        # fp32 gradients of the means sum hundreds of per-pixel terms in another order than the
        # reference (values up to ~3): agreement to ~1e-3 is rounding, not a defect
        tol = 2e-3 if dtype == torch.float32 else 1e-9
        n, h, w = 30, 20, 24
        means = torch.randn(n, 3, dtype=dtype) * 0.6 + torch.tensor([0, 0, 3.0], dtype=dtype)
        quats = torch.nn.functional.normalize(torch.randn(n, 4, dtype=dtype), dim=-1)
        scales = torch.rand(n, 3, dtype=dtype) * 0.2 + 0.05
        opac = torch.rand(n, dtype=dtype) * 0.9 + 0.05
        sh = torch.randn(n, 4, 3, dtype=dtype) * 0.3
        viewmats = torch.eye(4, dtype=dtype).repeat(2, 1, 1)
        viewmats[1, 0, 3] = 0.2
        Ks = _camera(dtype, h, w).repeat(2, 1, 1)
        for tile in (8, 16):
            _both_backends(lambda mu, q, sc, op, c, backend: rasterization(
                mu, q, sc, op, c, viewmats, Ks, w, h, sh_degree=1, render_mode="RGB+ED",
                tile_size=tile, backend=backend)[:2],
                [means, quats, scales, opac, sh], tol)


CASES = {name[len("case_"):]: fn for name, fn in sorted(globals().items())
         if name.startswith("case_")}


def main(argv):
    if len(argv) != 1 or argv[0] not in CASES:
        raise SystemExit(f"usage: oclgrind_cases.py {{{','.join(CASES)}}}")
    torch.manual_seed(0)
    rt = runtime.get_runtime()
    print(f"device: {rt.device_name}; limits: {rt.limits}", flush=True)
    CASES[argv[0]]()
    print(f"{argv[0]}: ok", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
