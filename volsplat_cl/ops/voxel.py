"""Voxel scatter-average: average point features into a sparse voxel grid (docs/design.md,
kernel family 2).

``voxel_scatter_mean`` runs cl/voxel.cl (key packing, radix sort, segmented means) or the torch
reference ``voxel_scatter_mean_reference`` (torch.unique + index_add), which is also the CPU
fallback and the tests' oracle. Both give the same voxels in the same (b, i, j, k) order.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

import numpy as np
import torch

from ..runtime import get_runtime, resolve_backend
from .checks import FLOAT_DTYPES, check_positive, check_tensor
from .primitives import bits_needed, exclusive_scan, launch_chunks, radix_sort_pairs

_PROGRAM = "voxel"
_ERR_POINT_NONFINITE, _ERR_POINT_RANGE, _ERR_FEAT_NONFINITE, _ERR_BATCH_RANGE = 1, 2, 4, 8
# |x / voxel_size| must stay below this so that (i, j, k) and their differences fit in int32.
INDEX_LIMIT = 2 ** 30
_KEY_LIMIT = 2 ** 63


@dataclasses.dataclass
class VoxelGrid:
    """Occupied voxels, sorted by (b, i, j, k).

    coords [M,4] int32 (b, i, j, k); feats [M,C] mean point feature; counts [M] int32 points per
    voxel; mean_points [M,3] mean point position; point_to_voxel [P] int64 voxel row of every
    point. The centre of voxel (i, j, k) is (i, j, k) * voxel_size.
    """

    coords: torch.Tensor
    feats: torch.Tensor
    counts: torch.Tensor
    mean_points: torch.Tensor
    point_to_voxel: torch.Tensor
    voxel_size: float
    batch_size: int

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    def centers(self) -> torch.Tensor:
        return self.coords[:, 1:].to(self.mean_points.dtype) * self.voxel_size


def _check_inputs(points, feats, voxel_size, batch_index, check_finite: bool):
    sizes = {}
    check_tensor("points", points, ("P", 3), FLOAT_DTYPES, sizes, finite=check_finite)
    check_tensor("feats", feats, ("P", None), FLOAT_DTYPES, sizes, finite=check_finite)
    voxel_size = check_positive("voxel_size", voxel_size)
    if batch_index is not None:
        check_tensor("batch_index", batch_index, ("P",), (torch.int32, torch.int64), sizes)
        if check_finite and batch_index.numel() and int(batch_index.min()) < 0:
            raise ValueError(f"batch_index must be >= 0, got min {int(batch_index.min())}")
    return voxel_size


def _key_layout(lo: np.ndarray, hi: np.ndarray, batch_size: int) -> Tuple[np.ndarray, int]:
    """Mixed-radix spans of (b, i, j, k) and the bits of the largest key; refuses overflow."""
    spans = [int(h) - int(l) + 1 for l, h in zip(lo, hi)]
    total = batch_size
    for s in spans:
        total *= s
    if total > _KEY_LIMIT:
        raise ValueError(f"points span {spans} voxels per axis over {batch_size} batch(es): "
                         f"{total} keys do not fit in 63 bits; use a larger voxel_size or "
                         "split the batch")
    return np.array(spans, dtype=np.int64), bits_needed(total - 1)


def _empty_grid(points, feats, voxel_size) -> VoxelGrid:
    return VoxelGrid(coords=torch.zeros(0, 4, dtype=torch.int32),
                     feats=feats.new_zeros(0, feats.shape[1]) + feats.sum() * 0,
                     counts=torch.zeros(0, dtype=torch.int32),
                     mean_points=points.new_zeros(0, 3) + points.sum() * 0,
                     point_to_voxel=torch.zeros(0, dtype=torch.int64),
                     voxel_size=voxel_size, batch_size=0)


# --------------------------------------------------------------------------------------------
# torch reference


def voxel_scatter_mean_reference(points: torch.Tensor, feats: torch.Tensor, voxel_size: float,
                                 batch_index: Optional[torch.Tensor] = None) -> VoxelGrid:
    """The same function in plain torch ops (differentiable through index_add: feats and
    mean_points; the voxel assignment is piecewise constant in the points)."""
    voxel_size = _check_inputs(points, feats, voxel_size, batch_index, check_finite=True)
    if points.shape[0] == 0:
        return _empty_grid(points, feats, voxel_size)
    scaled = points.detach() / voxel_size
    if not bool((scaled.abs() < INDEX_LIMIT).all()):
        raise ValueError(f"points / voxel_size must lie within +-2^30 voxels, got max "
                         f"{float(scaled.abs().max()):.3g}")
    ijk = torch.round(scaled).to(torch.int64)
    b = (torch.zeros(points.shape[0], dtype=torch.int64) if batch_index is None
         else batch_index.to(torch.int64))
    full = torch.cat([b[:, None], ijk], 1)
    lo, hi = full.min(0).values, full.max(0).values
    lo[0] = 0
    spans, _ = _key_layout(lo[1:].numpy(), hi[1:].numpy(), int(hi[0]) + 1)
    rel = full - lo
    s = torch.from_numpy(spans)
    keys = ((rel[:, 0] * s[0] + rel[:, 1]) * s[1] + rel[:, 2]) * s[2] + rel[:, 3]
    uniq, inverse, counts = torch.unique(keys, sorted=True, return_inverse=True,
                                         return_counts=True)
    m = uniq.shape[0]
    sums = torch.zeros(m, feats.shape[1], dtype=feats.dtype).index_add(0, inverse, feats)
    mean_feats = sums / counts[:, None].to(feats.dtype)
    point_sums = torch.zeros(m, 3, dtype=points.dtype).index_add(0, inverse, points)
    mean_points = point_sums / counts[:, None].to(points.dtype)
    k = uniq % s[2]
    rest = uniq // s[2]
    j = rest % s[1]
    rest = rest // s[1]
    i = rest % s[0]
    bb = rest // s[0]
    coords = torch.stack([bb, i + lo[1], j + lo[2], k + lo[3]], 1).to(torch.int32)
    return VoxelGrid(coords=coords, feats=mean_feats, counts=counts.to(torch.int32),
                     mean_points=mean_points, point_to_voxel=inverse, voxel_size=voxel_size,
                     batch_size=int(hi[0]) + 1)


# --------------------------------------------------------------------------------------------
# OpenCL


def _channel_vec(rt) -> int:
    """Channels per work-item: whole row segments on CPU drivers, one channel on GPUs."""
    return 16 if rt.limits.is_cpu else 1


def _rows_ahead(rt) -> int:
    """Rows the gathers prefetch ahead (cl/voxel.cl, ROWS_AHEAD): CPU drivers only."""
    return 8 if rt.limits.is_cpu else 0


def _defines(rt, dtype: torch.dtype):
    """The program's -D flags for features of ``dtype`` (the forward's and backward's alike)."""
    return rt.defines(dtype, CHANNEL_VEC=_channel_vec(rt), ROWS_AHEAD=_rows_ahead(rt))


def _rows_per_item(rt, rows: int) -> int:
    """Rows (voxels or points) per work-item: CPU drivers take ranges, about 64 per core (a
    work-item's own cost there, some 20 ns, is as much as a row's work: the reduction of 20k
    voxels x 64 channels went from 2.3 to 1.5 ms on PoCL 3.1); GPUs one row each."""
    if not rt.limits.is_cpu:
        return 1
    return max(1, -(-rows // (64 * max(1, rt.limits.compute_units))))


def _row_launch(rt, kernel, channels: int, rows: int):
    """Global and local shape of a (channel block, row range) kernel and its rows per range.
    GPUs: a channel block per work-item along dim 0, a few hundred work-items per group. CPU
    drivers: one work-item per group (the groups are what their threads share out) walking
    every channel block of its rows, so that each row is read whole, once."""
    per_item = _rows_per_item(rt, rows)
    ranges = -(-rows // per_item)
    if rt.limits.is_cpu:
        return (1, ranges), (1, 1), per_item
    blocks = -(-channels // _channel_vec(rt))
    cap = rt.local_size(kernel, 256, 256)
    l0 = 1
    while l0 * 2 <= min(blocks, cap):
        l0 *= 2
    return (blocks, ranges), (l0, max(1, cap // l0)), per_item


def _raise_errors(err: int, where: str) -> None:
    if err & _ERR_POINT_NONFINITE:
        raise ValueError("points must be finite, got NaN/inf value(s)")
    if err & _ERR_POINT_RANGE:
        raise ValueError("points / voxel_size must lie within +-2^30 voxels")
    if err & _ERR_BATCH_RANGE:
        raise ValueError("batch_index must be >= 0")
    if err & _ERR_FEAT_NONFINITE:
        raise ValueError("feats must be finite, got NaN/inf value(s)")


def _voxelize_opencl(points: torch.Tensor, feats: torch.Tensor, voxel_size: float,
                     batch_index: Optional[torch.Tensor]):
    rt = get_runtime()
    n, c = points.shape[0], feats.shape[1]
    point_real = torch.float64 if points.dtype == torch.float64 else torch.float32
    defines = _defines(rt, feats.dtype)
    if point_real == torch.float64:
        rt.check_dtype(torch.float64)
        defines["POINT_IS_DOUBLE"] = "1"
    kern = lambda name: rt.kernel(_PROGRAM, name, defines)  # noqa: E731

    has_batch = batch_index is not None
    pts = rt.upload(points)
    batch = rt.upload(batch_index.to(torch.int32)) if batch_index is not None else None
    items, chunk, local = launch_chunks(rt, n)
    ijk = rt.scratch((n, 3), torch.int32)
    minmax = rt.empty((items, 8), torch.int32)
    err = rt.zeros((1,), torch.int32)
    rt.launch(kern("voxel_quantize"), (items,), (local,), pts, batch, has_batch, n,
              chunk, items, voxel_size, ijk, minmax, err)
    code = int(err.torch()[0])
    if code:
        _raise_errors(code, "quantize")
    # numpy, not torch: torch's min over a dim enters an OpenMP region even for a few rows, and
    # its worker then spins for milliseconds on the cores the OpenCL driver's threads need
    mm = minmax.torch().numpy()
    lo = mm[:, :4].min(0).astype(np.int64)
    hi = mm[:, 4:].max(0).astype(np.int64)
    batch_size = int(hi[0]) + 1
    spans, key_bits = _key_layout(lo[1:], hi[1:], batch_size)

    keys = rt.scratch((n,), torch.int64)
    rt.launch(kern("voxel_pack_keys"), (n,), None, ijk, batch, has_batch, n,
              lo[1], lo[2], lo[3], spans[0],
              spans[1], spans[2], keys)
    sorted_keys, perm = radix_sort_pairs(rt, keys, n, key_bits)

    heads = rt.scratch((n,), torch.int32)
    rt.launch(kern("voxel_segment_heads"), (n,), None, sorted_keys, n, heads)
    head_scan = rt.scratch((n,), torch.int32)
    m = exclusive_scan(rt, heads, n, out=head_scan)
    starts = rt.scratch((m + 1,), torch.int32)
    rt.launch(kern("voxel_segment_starts"), (n,), None, heads, head_scan, n, m,
              starts)

    out = rt.empty((m, c), feats.dtype)
    if c:
        fts = rt.upload(feats)
        reduce_k = kern("voxel_reduce_feats")
        shape, local, per_item = _row_launch(rt, reduce_k, c, m)
        rt.launch(reduce_k, shape, local, fts, perm, starts, m, c, per_item, out, err)
    coords = rt.empty((m, 4), torch.int32)
    counts = rt.empty((m,), torch.int32)
    mean_points = rt.empty((m, 3), point_real)
    p2v = rt.empty((n,), torch.int32)
    per_voxel = _rows_per_item(rt, m)
    rt.launch(kern("voxel_finalize"), (-(-m // per_voxel),), None, pts, batch, has_batch, ijk,
              perm, starts, m, per_voxel, coords, counts, mean_points, p2v)
    code = int(err.torch()[0])
    if code:
        _raise_errors(code, "reduce")
    return (out.torch(), coords.torch(), counts.torch(), mean_points.torch().to(points.dtype),
            p2v.torch(), batch_size)


def _voxel_backward_opencl(grad_out: torch.Tensor, point_to_voxel32: torch.Tensor,
                           counts: torch.Tensor) -> torch.Tensor:
    rt = get_runtime()
    n, c = point_to_voxel32.shape[0], grad_out.shape[1]
    grad = rt.empty((n, c), grad_out.dtype)
    if n and c:
        k = rt.kernel(_PROGRAM, "voxel_scatter_mean_backward", _defines(rt, grad_out.dtype))
        shape, local, per_item = _row_launch(rt, k, c, n)
        rt.launch(k, shape, local, rt.upload(grad_out.contiguous()),
                  rt.upload(point_to_voxel32), rt.upload(counts), n, c, per_item, grad)
    return grad.torch()


class _VoxelScatterMeanOpenCL(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, points, voxel_size, batch_index):
        out, coords, counts, mean_points, p2v, batch_size = _voxelize_opencl(
            points, feats, voxel_size, batch_index)
        ctx.save_for_backward(p2v, counts)
        ctx.batch_size = batch_size
        ctx.mark_non_differentiable(coords, counts, p2v)
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None: no launch
        return out, coords, counts, mean_points, p2v

    @staticmethod
    def backward(ctx, grad_out, _coords, _counts, grad_mean_points, _p2v):
        # both outputs are segment means, so both gradients are the same kernel: each point
        # gets its voxel's upstream row over the voxel's count
        p2v, counts = ctx.saved_tensors
        grad_feats = grad_points = None
        if ctx.needs_input_grad[0] and grad_out is not None:
            grad_feats = _voxel_backward_opencl(grad_out, p2v, counts)
        if ctx.needs_input_grad[1] and grad_mean_points is not None:
            grad_points = _voxel_backward_opencl(grad_mean_points, p2v, counts)
        return grad_feats, grad_points, None, None


def voxel_scatter_mean(points: torch.Tensor, feats: torch.Tensor, voxel_size: float,
                       batch_index: Optional[torch.Tensor] = None,
                       backend: Optional[str] = None) -> VoxelGrid:
    """Average ``feats`` of the points falling in each voxel (i, j, k) = round(points / voxel_size).

    points [P,3] and feats [P,C] float32/float64; batch_index [P] int (>= 0) keeps scenes of a
    batch apart. Gradients flow to feats (through ``feats``) and to points (through
    ``mean_points``, the voxels' centroids); the voxel assignment itself has none. Returns a
    :class:`VoxelGrid` sorted by (b, i, j, k).
    """
    tensors = [t for t in (points, feats, batch_index) if isinstance(t, torch.Tensor)]
    dtype = feats.dtype if isinstance(feats, torch.Tensor) else None
    if isinstance(points, torch.Tensor) and points.dtype == torch.float64:
        dtype = torch.float64
    which = resolve_backend(backend, dtype=dtype, tensors=tensors)
    if which == "torch":
        return voxel_scatter_mean_reference(points, feats, voxel_size, batch_index)
    voxel_size = _check_inputs(points, feats, voxel_size, batch_index, check_finite=False)
    if points.shape[0] == 0:
        return _empty_grid(points, feats, voxel_size)
    if points.shape[0] >= 2 ** 31:
        raise ValueError(f"points must have fewer than 2^31 rows, got {points.shape[0]}")
    out, coords, counts, mean_points, p2v = _VoxelScatterMeanOpenCL.apply(
        feats, points, voxel_size, batch_index)
    batch_size = int(coords[-1, 0]) + 1
    return VoxelGrid(coords=coords, feats=out, counts=counts, mean_points=mean_points,
                     point_to_voxel=p2v.to(torch.int64), voxel_size=voxel_size,
                     batch_size=batch_size)
