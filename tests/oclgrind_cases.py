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
from volsplat_cl.ops import primitives, voxel_scatter_mean, voxel_scatter_mean_reference  # noqa: E402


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
