"""sparse_conv3d against a dense torch conv3d / conv_transpose3d oracle, OpenCL against the torch
reference, gradcheck in fp64 on the OpenCL path, kernel-map equality and caching, bad inputs."""
import os

import pytest
import torch
import torch.nn.functional as F

from volsplat_cl.ops import sparse_conv as sc
from volsplat_cl.ops.sparse_conv import (build_kernel_map, build_kernel_map_opencl,
                                         build_kernel_map_reference, kernel_map_cache,
                                         sparse_conv3d, sparse_conv3d_reference)
from volsplat_cl.runtime import get_runtime, opencl_available
from volsplat_cl.testing import surface_coords

requires_opencl = pytest.mark.skipif(
    os.environ.get("VOLSPLAT_BACKEND", "").lower() == "torch" or not opencl_available(),
    reason="no OpenCL device (or VOLSPLAT_BACKEND=torch)")

BACKENDS = ["torch", pytest.param("opencl", marks=requires_opencl)]

# fp32 tolerances: each output sums at most k^3 * Cin (<= 27 * 8) products of O(1) values, so
# the rounding error of any summation order stays below ~1e-5; 1e-4 leaves room.
ATOL, RTOL = 1e-4, 1e-4


def random_coords(n, extent=6, batches=2, negative=True, seed=0, shuffle=True):
    g = torch.Generator().manual_seed(seed)
    lo = -extent if negative else 0
    c = torch.randint(lo, extent, (n, 3), generator=g)
    b = torch.randint(0, batches, (n, 1), generator=g)
    c = torch.unique(torch.cat([b, c], 1), dim=0)
    if shuffle:
        c = c[torch.randperm(c.shape[0], generator=g)]
    return c.to(torch.int32).contiguous()


def _dense_grid(feats, coords, origin, size, batches):
    grid = feats.new_zeros(batches, feats.shape[1], *size)
    c = coords.long() - origin
    grid[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = feats
    return grid


def dense_conv_oracle(feats, coords, weight, bias, ks, stride, out_coords):
    """conv3d(stride, padding=r) on the scattered grid, read at out_coords (coarse sites)."""
    r = (ks - 1) // 2
    cin, cout = weight.shape[1:]
    c = coords.long()
    bmin = int(torch.cat([c[:, 0], out_coords[:, 0].long()]).min())
    lo = torch.div(torch.minimum(c[:, 1:].min(0).values, out_coords[:, 1:].long().min(0).values
                                 * stride), stride, rounding_mode="floor") * stride
    hi = torch.maximum(c[:, 1:].max(0).values, out_coords[:, 1:].long().max(0).values * stride)
    size = (hi - lo + 1 + ks + stride).tolist()
    origin = torch.cat([torch.tensor([bmin]), lo])
    batches = int(max(c[:, 0].max(), out_coords[:, 0].max())) - bmin + 1
    grid = _dense_grid(feats, coords, origin, size, batches)
    w = weight.reshape(ks, ks, ks, cin, cout).permute(4, 3, 0, 1, 2)
    out = F.conv3d(grid, w, bias, stride=stride, padding=r)
    q = out_coords.long()
    qo = torch.cat([q[:, :1] - bmin, q[:, 1:] - lo // stride], 1)
    return out[qo[:, 0], :, qo[:, 1], qo[:, 2], qo[:, 3]]


def dense_transposed_oracle(feats, coords, weight, bias, ks, stride, out_coords):
    """conv_transpose3d(stride, padding=0) on the coarse grid, read at the fine out_coords."""
    r = (ks - 1) // 2
    cin, cout = weight.shape[1:]
    c = coords.long()
    q = out_coords.long()
    bmin = int(torch.cat([c[:, 0], q[:, 0]]).min())
    lo = c[:, 1:].min(0).values
    size = (c[:, 1:].max(0).values - lo + 1).tolist()
    batches = int(max(c[:, 0].max(), q[:, 0].max())) - bmin + 1
    grid = _dense_grid(feats, coords, torch.cat([torch.tensor([bmin]), lo]), size, batches)
    w = weight.reshape(ks, ks, ks, cin, cout).permute(3, 4, 0, 1, 2)
    out = F.conv_transpose3d(grid, w, None, stride=stride)
    g = torch.cat([q[:, :1] - bmin, q[:, 1:] - stride * lo + r], 1)
    inside = ((g[:, 1:] >= 0) & (g[:, 1:] < torch.tensor(out.shape[2:]))).all(1)
    res = feats.new_zeros(q.shape[0], cout)
    gi = g[inside]
    res[inside] = out[gi[:, 0], :, gi[:, 1], gi[:, 2], gi[:, 3]]
    return res + (bias if bias is not None else 0)


def _data(coords, cin=5, cout=7, ks=3, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(coords.shape[0], cin, generator=g, dtype=dtype)
    weight = torch.randn(ks ** 3, cin, cout, generator=g, dtype=dtype)
    bias = torch.randn(cout, generator=g, dtype=dtype)
    return feats, weight, bias


def _line(n=20):
    t = torch.arange(n, dtype=torch.int32)
    return torch.stack([torch.zeros_like(t), t - 7, 2 * torch.ones_like(t), -t], 1)


def _block(n=5):
    r = torch.arange(n)
    ijk = torch.cartesian_prod(r, r, r) - 2
    return torch.cat([torch.zeros(ijk.shape[0], 1, dtype=torch.long), ijk], 1).to(torch.int32)


COORD_SETS = {
    "random": lambda: random_coords(150),
    "three_batches_positive": lambda: random_coords(120, extent=5, batches=3, negative=False),
    "single": lambda: torch.tensor([[0, -3, 4, -1]], dtype=torch.int32),
    "line": _line,
    "dense_block": _block,
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", list(COORD_SETS))
@pytest.mark.parametrize("ks,stride", [(3, 1), (1, 1), (2, 1), (2, 2), (3, 2)])
def test_forward_matches_dense_conv(backend, name, ks, stride):
    coords = COORD_SETS[name]()
    feats, weight, bias = _data(coords, ks=ks)
    out, out_coords = sparse_conv3d(feats, coords, weight, bias, ks, stride, backend=backend)
    if stride == 1:
        assert out_coords is coords
    else:
        expect = coords.long().clone()
        expect[:, 1:] = torch.div(expect[:, 1:], stride, rounding_mode="floor")
        assert torch.equal(out_coords, torch.unique(expect, dim=0).int())
    ref = dense_conv_oracle(feats, coords, weight, bias, ks, stride, out_coords)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=RTOL)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["random", "line", "dense_block", "single"])
@pytest.mark.parametrize("ks,stride", [(2, 2), (3, 2), (3, 1)])
def test_transposed_matches_dense_conv_transpose(backend, name, ks, stride):
    fine = COORD_SETS[name]()
    coarse = fine.long().clone()
    coarse[:, 1:] = torch.div(coarse[:, 1:], stride, rounding_mode="floor")
    coarse = torch.unique(coarse, dim=0).int()
    feats, weight, bias = _data(coarse, ks=ks)
    out, oc = sparse_conv3d(feats, coarse, weight, bias, ks, stride, transposed=True,
                            out_coords=fine, backend=backend)
    assert oc is fine
    ref = dense_transposed_oracle(feats, coarse, weight, bias, ks, stride, fine)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=RTOL)


@pytest.mark.parametrize("backend", BACKENDS)
def test_transposed_onto_unrelated_fine_sites(backend):
    coarse = random_coords(60, extent=3)
    fine = random_coords(200, extent=7, seed=5)
    feats, weight, bias = _data(coarse, ks=3)
    out, _ = sparse_conv3d(feats, coarse, weight, bias, 3, 2, transposed=True, out_coords=fine,
                           backend=backend)
    ref = dense_transposed_oracle(feats, coarse, weight, bias, 3, 2, fine)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=RTOL)


@requires_opencl
def test_transposed_map_onto_children_stores_each_row_once():
    """Kernel 2, stride 2, transposed onto the sites whose parents are the coarse sites: every
    fine row has one pair in all (outputs_once), so every offset's launch stores its rows with
    the bias and nothing fills the output first. The output buffer comes from the pool holding
    the previous call's numbers (two calls, the first with large values): a row left unwritten
    would keep them. Onto sites that include rows without a parent, the map is not
    outputs_once and those rows get the bias alone."""
    fine = random_coords(400, extent=9, seed=12)
    coarse = fine.long().clone()
    coarse[:, 1:] = torch.div(coarse[:, 1:], 2, rounding_mode="floor")
    coarse = torch.unique(coarse, dim=0).int()
    kmap = build_kernel_map(coarse, 2, 2, True, fine, backend="opencl")
    assert kmap.outputs_once and kmap.num_pairs == fine.shape[0]
    for scale in (1e6, 1.0):
        feats, weight, bias = _data(coarse, ks=2)
        out, _ = sparse_conv3d(feats * scale, coarse, weight, bias, 2, 2, True, fine,
                               backend="opencl")
        ref = sparse_conv3d_reference(feats * scale, kmap, weight, bias)
        torch.testing.assert_close(out, ref, atol=ATOL * scale, rtol=RTOL)
        del out  # back to the pool for the next call
    orphans = torch.cat([fine, torch.tensor([[0, 40, 40, 40], [1, -40, 3, 3]],
                                            dtype=torch.int32)])
    kmap = build_kernel_map(coarse, 2, 2, True, orphans, backend="opencl")
    assert not kmap.outputs_once
    out, _ = sparse_conv3d(feats, coarse, weight, bias, 2, 2, True, orphans, backend="opencl")
    torch.testing.assert_close(out[-2:], bias.expand(2, -1), atol=0, rtol=0)
    torch.testing.assert_close(out, sparse_conv3d_reference(feats, kmap, weight, bias),
                               atol=ATOL, rtol=RTOL)


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_by_one_conv_is_a_dense_linear_layer(backend):
    """A 1x1x1 submanifold convolution pairs each row with itself: sparse_conv3d computes it as
    one matrix product on the input's row order, with no map, returning the coords object;
    values and gradients equal the kernel-map reference's (shuffled sites; fp64, or fp32 where
    the device has no fp64: sums of 5 products, 1e-5 covers their rounding)."""
    coords = random_coords(300, seed=13)
    fp64 = backend == "torch" or get_runtime().limits.fp64
    tol = 1e-12 if fp64 else 1e-5
    feats, weight, bias = _data(coords, ks=1, dtype=torch.float64 if fp64 else torch.float32)
    misses = kernel_map_cache.misses
    x, w, b = (t.clone().requires_grad_() for t in (feats, weight, bias))
    out, oc = sparse_conv3d(x, coords, w, b, 1, 1, backend=backend)
    assert oc is coords and kernel_map_cache.misses == misses
    kmap = build_kernel_map_reference(coords, 1, 1)
    xr, wr, br = (t.clone().requires_grad_() for t in (feats, weight, bias))
    ref = sparse_conv3d_reference(xr, kmap, wr, br)
    torch.testing.assert_close(out, ref, atol=tol, rtol=tol)
    probe = torch.randn(out.shape, dtype=out.dtype)
    (out * probe).sum().backward()
    (ref * probe).sum().backward()
    for got, want in ((x, xr), (w, wr), (b, br)):
        torch.testing.assert_close(got.grad, want.grad, atol=tol * 100, rtol=tol)


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_input(backend):
    coords = torch.zeros(0, 4, dtype=torch.int32)
    feats, weight, bias = _data(coords)
    out, oc = sparse_conv3d(feats, coords, weight, bias, backend=backend)
    assert out.shape == (0, 7) and oc.shape == (0, 4)
    out, oc = sparse_conv3d(feats, coords, weight, bias, 3, 2, backend=backend)
    assert out.shape == (0, 7) and oc.shape == (0, 4)
    # transposed from no coarse sites: the fine sites get the bias only
    fine = random_coords(10)
    out, _ = sparse_conv3d(feats, coords, weight, bias, 3, 2, transposed=True, out_coords=fine,
                           backend=backend)
    torch.testing.assert_close(out, bias.expand(fine.shape[0], -1))


@requires_opencl
@pytest.mark.parametrize("lookup", ["bitmap", "search"])
@pytest.mark.parametrize("shuffle", [True, False], ids=["shuffled", "sorted"])
@pytest.mark.parametrize("ks,stride,transposed", [(3, 1, False), (1, 1, False), (2, 1, False),
                                                   (5, 1, False), (8, 1, False), (2, 2, False),
                                                   (3, 2, False), (3, 2, True), (2, 2, True)])
def test_device_map_equals_reference_map(ks, stride, transposed, shuffle, lookup, monkeypatch):
    # sorted coords take the path that skips the device sort (its permutation is the identity);
    # forward maps read an occupancy bitmap of the box when it is small (its cells, about 15k
    # here, end inside a 32-bit word), else search the sorted keys. Submanifold maps of every
    # size up to 8 (offsets -3..4, the keys' padding) find neighbours by their key shift; 3^3
    # with the bitmap has its own emit kernel. 300 sites make three parts of 128 queries.
    monkeypatch.setattr(sc, "_DENSE_CELLS_PER_SITE", 10 ** 9 if lookup == "bitmap" else 0)
    fine = random_coords(300, extent=8, batches=3, seed=3, shuffle=shuffle)
    if transposed:
        coarse = build_kernel_map_reference(fine, ks, stride).out_coords
        a = build_kernel_map_reference(coarse, ks, stride, True, fine)
        b = build_kernel_map_opencl(coarse, ks, stride, True, fine)
    else:
        a = build_kernel_map_reference(fine, ks, stride)
        b = build_kernel_map_opencl(fine, ks, stride)
        assert torch.equal(a.out_coords, b.out_coords)
    assert a.offsets == b.offsets
    # the same pairs per offset; their order within an offset is free (every output row
    # appears once per offset), so compare them sorted by output row
    for lo, hi in zip(a.offsets[:-1], a.offsets[1:]):
        oa, ia = a.pair_out[lo:hi], a.pair_in[lo:hi]
        ob, order = torch.sort(b.pair_out[lo:hi])
        assert torch.equal(oa, ob) and torch.equal(ia, b.pair_in[lo:hi][order])


@requires_opencl
@pytest.mark.parametrize("shuffle", [True, False], ids=["shuffled", "sorted"])
def test_submanifold_map_parts_and_mirror_halves(shuffle, monkeypatch):
    # The 3^3 bitmap map searches offsets 0..14 and writes 15..26 as mirror images of 11..0.
    # The per-part GEMM reads the pairs of (offset k, part p) from part_slots, so every offset's
    # pairs must run in sorted order of their outputs, each part's slice holding exactly the
    # outputs of its 128 sorted positions; and offset 26 - k must be offset k exchanged.
    monkeypatch.setattr(sc, "_DENSE_CELLS_PER_SITE", 10 ** 9)
    coords = random_coords(700, extent=6, batches=2, seed=5, shuffle=shuffle)
    kmap = build_kernel_map_opencl(coords, 3, 1)
    key = ((coords[:, 0].long() * 64 + coords[:, 1] + 20) * 64 + coords[:, 2] + 20) * 64 \
        + coords[:, 3] + 20
    position = torch.empty_like(key)
    position[torch.argsort(key)] = torch.arange(len(key))
    chunk, nparts = sc._QUERY_CHUNK, kmap.nparts
    assert nparts == -(-len(coords) // chunk)
    slots = kmap.part_slots.torch()[:27 * nparts].long()
    for k in range(27):
        lo, hi = kmap.offsets[k], kmap.offsets[k + 1]
        out_pos = position[kmap.pair_out[lo:hi].long()]
        assert bool((out_pos[1:] > out_pos[:-1]).all())
        bounds = slots[k * nparts:(k + 1) * nparts].tolist() + [hi]
        for p in range(nparts):
            part = position[kmap.pair_out[bounds[p]:bounds[p + 1]].long()]
            assert bool(((part >= p * chunk) & (part < (p + 1) * chunk)).all())
        mlo, mhi = kmap.offsets[26 - k], kmap.offsets[27 - k]
        assert torch.equal(kmap.pair_in[lo:hi], kmap.pair_out[mlo:mhi])
        assert torch.equal(kmap.pair_out[lo:hi], kmap.pair_in[mlo:mhi])


@requires_opencl
def test_device_map_of_sorted_coords_is_in_row_order():
    coords = random_coords(300, extent=8, batches=2, seed=3, shuffle=False)
    a = build_kernel_map_reference(coords, 3, 1)
    b = build_kernel_map_opencl(coords, 3, 1)
    assert torch.equal(a.pair_in, b.pair_in) and torch.equal(a.pair_out, b.pair_out)


@requires_opencl
@pytest.mark.parametrize("ks,stride,transposed", [(3, 1, False), (3, 2, False), (2, 2, True)])
def test_opencl_forward_backward_match_reference(ks, stride, transposed):
    fine = random_coords(400, extent=8, batches=2, seed=4)
    coords = fine
    out_coords = None
    if transposed:
        coords = build_kernel_map_reference(fine, ks, stride).out_coords
        out_coords = fine
    feats, weight, bias = _data(coords, cin=24, cout=40, ks=ks)
    kmap = build_kernel_map_reference(coords, ks, stride, transposed, out_coords)
    grads = []
    for backend in ("opencl", "torch"):
        f, w, b = (t.clone().requires_grad_() for t in (feats, weight, bias))
        out, _ = sparse_conv3d(f, coords, w, b, ks, stride, transposed, out_coords,
                               backend=backend)
        probe = torch.randn(out.shape, generator=torch.Generator().manual_seed(9))
        (out * probe).sum().backward()
        grads.append((out.detach(), f.grad, w.grad, b.grad))
    # sums of up to ~400 products of O(1) values (weight gradient): fp32 error ~1e-4 relative
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=2e-4, rtol=2e-4)
    assert kmap.num_pairs > 0


@requires_opencl
def test_gemm_tiles_cover_channels_without_empty_columns():
    """The output-channel tile: as few tiles as the widest (the device's, as a very wide
    layer gets it) gives, and no wider than needed: 96 channels are two tiles of 48 on a
    16-wide CPU, not 64 and a half-empty 64; each width is a whole number of vectors."""
    rt = get_runtime()
    widest = sc.gemm_config(rt, 32, 4096, torch.float32).ct
    for cout in (16, 48, 64, 96, 128, 176, 256):
        cfg = sc.gemm_config(rt, 32, cout, torch.float32)
        tiles = -(-cout // cfg.ct)
        assert tiles == -(-cout // min(widest, cout)), (cout, cfg.ct)
        assert tiles * cfg.ct <= tiles * min(widest, cout) and cfg.ct % cfg.vw == 0
        assert tiles * cfg.ct - cout < cfg.vw * tiles or cout % cfg.vw, (cout, cfg.ct)


@requires_opencl
@pytest.mark.parametrize("cfg", [
    sc.GemmConfig(ct=16, vw=4, rows=3, blocks=2, tk=8, local=4, ri=3, pch=5, fused=True),
    sc.GemmConfig(ct=8, vw=8, rows=1, blocks=5, tk=24, local=1, ri=1, pch=64, fused=True),
    # more shapes (each one is a kernel build): run with -m slow
    pytest.param(sc.GemmConfig(ct=40, vw=1, rows=4, blocks=1, tk=24, local=16, ri=5, pch=3,
                               fused=False), marks=pytest.mark.slow),
    sc.GemmConfig(ct=32, vw=8, rows=4, blocks=3, tk=24, local=8, ri=4, pch=16, fused=False),
])
@pytest.mark.parametrize("parts", [True, False])
def test_gemm_launch_shapes(cfg, parts):
    """The GEMM (all offsets in one launch, or one launch per offset) and weight-gradient
    kernels are correct for every tile shape (GPU-like, chunked input channels, column tails,
    unfused gather, pair chunks), not only the one this device picks."""
    coords = random_coords(300, extent=7, seed=6)
    feats, weight, bias = _data(coords, cin=24, cout=40, ks=3)
    kmap = build_kernel_map(coords, 3, 1, backend="opencl")
    out = sc.conv_opencl(feats, weight, bias, kmap, cfg=cfg, parts=parts)
    torch.testing.assert_close(out, sparse_conv3d_reference(feats, kmap, weight, bias),
                               atol=ATOL, rtol=RTOL)
    if not parts:
        return
    grad_out = torch.randn(out.shape)
    w = weight.clone().requires_grad_()
    (sparse_conv3d_reference(feats, kmap, w) * grad_out).sum().backward()
    # sums over up to ~300 pairs of O(1) products
    torch.testing.assert_close(sc._weight_grad_opencl(feats, grad_out, kmap, cfg=cfg)[0],
                               w.grad, atol=5e-4, rtol=1e-4)


@requires_opencl
@pytest.mark.parametrize("per_item,max_items", [(1, 32), (2, 32), (1, 3)])
def test_weight_grad_over_parts_in_several_work_items(monkeypatch, per_item, max_items):
    """The CPU weight gradient over a query-ordered map's parts: the partial sums of several
    work-items (one or two parts each, or regrouped under a cap of 3 items: 3, 3 and 2 parts),
    reduced in order, equal the reference in fp64 and agree with the per-offset kernel in fp32."""
    if not get_runtime().limits.is_cpu:
        pytest.skip("the parts kernel is the CPU drivers' path")
    coords = surface_coords(900, grid=24, seed=2)  # 8 parts of 128 queries
    for dtype, tol in ((torch.float64, 1e-11), (torch.float32, 1e-4)):
        if dtype == torch.float64 and not get_runtime().limits.fp64:
            continue
        feats, weight, _ = _data(coords, cin=6, cout=9, ks=3, dtype=dtype)
        kmap = build_kernel_map(coords, 3, 1, backend="opencl")
        assert kmap.part_slots is not None and kmap.nparts == 8
        grad_out = torch.randn(coords.shape[0], 9, dtype=dtype)
        w = weight.clone().requires_grad_()
        (sparse_conv3d_reference(feats, kmap, w) * grad_out).sum().backward()
        monkeypatch.setattr(sc, "WGRAD_PARTS_PER_ITEM", per_item)
        monkeypatch.setattr(sc, "WGRAD_MAX_ITEMS", max_items)
        got, got_bias = sc._weight_grad_opencl(feats, grad_out, kmap, with_bias=True)
        # sums of ~900 O(1) products: fp32 rounding ~1e-5 relative
        torch.testing.assert_close(got, w.grad, atol=tol, rtol=tol)
        # the bias gradient from the same pass (the map's centre offset)
        torch.testing.assert_close(got_bias, grad_out.sum(0), atol=tol, rtol=tol)
        with monkeypatch.context() as m:  # the per-(offset, split) kernel (the map is cached)
            m.setattr(kmap, "part_slots", None)
            torch.testing.assert_close(got, sc._weight_grad_opencl(feats, grad_out, kmap)[0],
                                       atol=tol, rtol=tol)


@requires_opencl
@pytest.mark.parametrize("per_item", [1, 2])
def test_weight_grad_over_parts_with_empty_offsets(monkeypatch, per_item):
    """Sparse sites, where most (part, offset) pairs are empty: a work-item's sums of an offset
    start at its first pairs of it and are zero where it has none; the partial sums' buffers
    come back from the pool holding the previous call's numbers, and no stale number survives
    (two calls on different data, each against the reference); the strided map (no centre
    offset) gives no fused bias gradient."""
    if not get_runtime().limits.is_cpu:
        pytest.skip("the parts kernel is the CPU drivers' path")
    monkeypatch.setattr(sc, "WGRAD_PARTS_PER_ITEM", per_item)
    coords = random_coords(500, extent=40, seed=11)  # ~0.8 % of cells: few pairs per offset
    kmap = build_kernel_map(coords, 3, 1, backend="opencl")
    assert kmap.part_slots is not None and kmap.nparts >= 3
    counts = torch.tensor(kmap.pairs_per_offset())
    assert int((counts < kmap.nparts).sum()) > 0  # some offset misses some parts
    for seed in (0, 1):
        torch.manual_seed(seed)
        feats, weight, _ = _data(coords, cin=5, cout=8, ks=3)
        grad_out = torch.randn(coords.shape[0], 8) * (seed + 1) * 100
        w = weight.clone().requires_grad_()
        (sparse_conv3d_reference(feats, kmap, w) * grad_out).sum().backward()
        got, got_bias = sc._weight_grad_opencl(feats, grad_out, kmap, with_bias=True)
        # sums of a few O(100) products: fp32 rounding well under 1e-3 absolute
        torch.testing.assert_close(got, w.grad, atol=1e-3, rtol=1e-5)
        torch.testing.assert_close(got_bias, grad_out.sum(0), atol=1e-2, rtol=1e-5)
    strided = build_kernel_map(coords, 2, 2, backend="opencl")
    feats, weight, _ = _data(coords, cin=5, cout=8, ks=2)
    grad_out = torch.randn(strided.n_out, 8)
    assert sc._weight_grad_opencl(feats, grad_out, strided, with_bias=True)[1] is None


@requires_opencl
@pytest.mark.parametrize("ks,stride,transposed", [(3, 1, False), (3, 2, False), (2, 2, True),
                                                   (3, 2, True)])
def test_gradcheck_fp64_opencl(ks, stride, transposed):
    if not get_runtime().limits.fp64:
        pytest.skip("the OpenCL device has no fp64 (cl_khr_fp64)")
    fine = random_coords(40, extent=3, batches=2, seed=7)
    coords, out_coords = fine, None
    if transposed:
        coords = build_kernel_map_reference(fine, ks, stride).out_coords
        out_coords = fine
    feats, weight, bias = _data(coords, cin=3, cout=2, ks=ks, dtype=torch.float64)
    feats.requires_grad_()
    weight.requires_grad_()
    bias.requires_grad_()

    def fn(f, w, b):
        return sparse_conv3d(f, coords, w, b, ks, stride, transposed, out_coords,
                             backend="opencl")[0]

    assert torch.autograd.gradcheck(fn, (feats, weight, bias), eps=1e-6, atol=1e-8)


@requires_opencl
def test_kernel_map_cache_reuse():
    kernel_map_cache.clear()
    coords = random_coords(200, seed=8)
    feats, weight, bias = _data(coords, ks=2)
    _, coarse = sparse_conv3d(feats, coords, weight, bias, 2, 2, backend="opencl")
    misses = kernel_map_cache.misses
    _, coarse2 = sparse_conv3d(feats, coords, weight, bias, 2, 2, backend="opencl")
    assert coarse2 is coarse and kernel_map_cache.misses == misses
    # the transposed map back onto the fine sites is the adjoint of the cached strided map
    up_w = torch.randn(8, 7, 5)
    sparse_conv3d(torch.randn(coarse.shape[0], 7), coarse, up_w, None, 2, 2, True, coords,
                  backend="opencl")
    assert kernel_map_cache.misses == misses
    # another tensor with the same values is another key, and so is a tensor modified in place
    coords2 = coords.clone()
    sparse_conv3d(feats, coords2, weight, bias, 2, 2, backend="opencl")
    assert kernel_map_cache.misses == misses + 1
    coords2[:, 1] += 1
    sparse_conv3d(feats, coords2, weight, bias, 2, 2, backend="opencl")
    assert kernel_map_cache.misses == misses + 2


def test_empty_offsets_have_no_pairs():
    coords = _line(10)  # a line along (i, -k): only 3 of the 27 offsets have neighbours
    kmap = build_kernel_map_reference(coords, 3, 1)
    counts = kmap.pairs_per_offset()
    assert sum(c > 0 for c in counts) == 3 and kmap.num_pairs == 10 + 2 * 9


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_inputs(backend):
    coords = random_coords(30)
    feats, weight, bias = _data(coords)
    dup = torch.cat([coords, coords[:1]])
    with pytest.raises(ValueError, match="duplicate"):
        sparse_conv3d(torch.randn(dup.shape[0], 5), dup, weight, bias, backend=backend)
    # a duplicate in sorted coords, which skip the device sort
    ordered = random_coords(30, shuffle=False)
    dup_sorted = torch.cat([ordered[:5], ordered[4:]])
    with pytest.raises(ValueError, match="duplicate"):
        sparse_conv3d(torch.randn(dup_sorted.shape[0], 5), dup_sorted, weight, bias,
                      backend=backend)
    with pytest.raises(ValueError, match="weight"):
        sparse_conv3d(feats, coords, weight[:, :4], bias, backend=backend)
    with pytest.raises(ValueError, match="weight"):
        sparse_conv3d(feats, coords, weight[:8], bias, backend=backend)
    with pytest.raises(ValueError, match="coords"):
        sparse_conv3d(feats, coords.long(), weight, bias, backend=backend)
    with pytest.raises(ValueError, match="coords"):
        sparse_conv3d(feats, coords[:-1], weight, bias, backend=backend)
    with pytest.raises(ValueError, match="bias"):
        sparse_conv3d(feats, coords, weight, bias[:3], backend=backend)
    with pytest.raises(ValueError, match="out_coords"):
        sparse_conv3d(feats, coords, weight, bias, 3, 2, transposed=True, backend=backend)
    with pytest.raises(ValueError, match="stride"):
        sparse_conv3d(feats, coords, weight, bias, 3, 0, backend=backend)
    far = coords.clone()
    far[0, 1] = 2 ** 30
    with pytest.raises(ValueError, match="2\\^30"):
        sparse_conv3d(feats, far, weight, bias, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("ks,stride", [(3, 1), (3, 2)])
def test_forward_onto_given_out_coords(backend, ks, stride):
    """Forward convolution read at given output sites (any order, any subset)."""
    coords = random_coords(150, seed=11)
    out_coords = random_coords(80, extent=6 // stride + 1, seed=12)
    feats, weight, bias = _data(coords, ks=ks)
    out, oc = sparse_conv3d(feats, coords, weight, bias, ks, stride, out_coords=out_coords,
                            backend=backend)
    assert oc is out_coords
    ref = dense_conv_oracle(feats, coords, weight, bias, ks, stride, out_coords)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=RTOL)
