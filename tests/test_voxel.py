"""voxel_scatter_mean: OpenCL against the torch reference and against an fp64 oracle."""
import pytest
import torch

from conftest import requires_fp64, requires_opencl
from volsplat_cl.ops import voxel_scatter_mean, voxel_scatter_mean_reference


def _oracle_means(points, feats, voxel_size, batch_index=None):
    """Per-voxel fp64 means by a dictionary, independent of both implementations."""
    ijk = torch.round(points / voxel_size).to(torch.int64)
    b = torch.zeros(len(points), dtype=torch.int64) if batch_index is None else batch_index.long()
    groups = {}
    for p, key in enumerate(zip(b.tolist(), *ijk.T.tolist())):
        groups.setdefault(key, []).append(p)
    keys = sorted(groups)
    means = torch.stack([feats[groups[k]].double().mean(0) for k in keys])
    return torch.tensor(keys, dtype=torch.int32), means


def _assert_same_grid(a, b, feat_tol, point_tol):
    assert torch.equal(a.coords, b.coords)
    assert torch.equal(a.counts, b.counts)
    assert torch.equal(a.point_to_voxel, b.point_to_voxel)
    assert a.batch_size == b.batch_size
    torch.testing.assert_close(a.feats, b.feats, rtol=feat_tol, atol=feat_tol)
    torch.testing.assert_close(a.mean_points, b.mean_points, rtol=point_tol, atol=point_tol)


def _clustered(n, centres=20, spread=0.05):
    c = torch.randn(centres, 3) * 3
    return c[torch.randint(0, centres, (n,))] + spread * torch.randn(n, 3)


# fp32 tolerance: both sides sum in float32, the kernel with Kahan compensation, torch's
# index_add_ plainly, over at most a few hundred points per voxel here: |error| stays within a
# few hundred ulps of values of size ~1, far under 1e-5.
FP32_TOL = 1e-5


@requires_opencl
@pytest.mark.parametrize("case", ["random", "clustered", "one_voxel", "one_point", "negative",
                                  "huge", "half_boundaries"])
def test_matches_reference(case):
    n, vs = 5000, 0.25
    if case == "random":
        pts = torch.rand(n, 3) * 10 - 5
    elif case == "clustered":
        pts = _clustered(n)
    elif case == "one_voxel":
        pts = 0.01 * torch.rand(n, 3)
    elif case == "one_point":
        pts = torch.randn(1, 3)
    elif case == "negative":
        pts = -torch.rand(n, 3) * 50 - 100
    elif case == "huge":  # +-1e6 voxels along each axis
        pts = (torch.rand(n, 3) * 2 - 1) * 1e6 * vs
    else:  # points exactly on voxel boundaries: round-half-even must agree on both sides
        pts = (torch.randint(-20, 20, (n, 3)).float() + 0.5) * vs
    feats = torch.randn(len(pts), 7)
    a = voxel_scatter_mean(pts, feats, vs, backend="opencl")
    b = voxel_scatter_mean_reference(pts, feats, vs)
    _assert_same_grid(a, b, FP32_TOL, 1e-5 * max(1.0, float(pts.abs().max())))
    coords, means = _oracle_means(pts.double(), feats, vs)
    assert torch.equal(a.coords, coords)
    torch.testing.assert_close(a.feats.double(), means, rtol=FP32_TOL, atol=FP32_TOL)


def _rounding_cases(dtype):
    """Values of x / voxel_size where rounding can go wrong: ties k + 0.5 at every scale up to
    where the type stops holding halves (2^23 in fp32, 2^52 in fp64), their neighbours one ulp
    off, the magnitudes around that limit (where every value is an integer) and up to 2^30."""
    exact = 2.0 ** (23 if dtype == torch.float32 else 52)
    limit = min(exact, 2.0 ** 30)  # and the op refuses |x / voxel_size| >= 2^30
    ties = [k + 0.5 for k in (0, 1, 2, 3, 10, 1023, 2 ** 20 + 1, limit / 2 - 1, limit - 2)]
    ties = torch.tensor(ties, dtype=dtype)
    near = torch.cat([torch.nextafter(ties, torch.zeros_like(ties)),
                      torch.nextafter(ties, torch.full_like(ties, 2 ** 31))])
    big = torch.tensor([exact - 1, exact - 0.5, exact, exact + 1, exact + 2, 2 ** 29 + 3,
                        2 ** 30 - 64], dtype=dtype)
    big = big[big < 2 ** 30]
    near = near[near < 2 ** 30]
    values = torch.cat([ties, near, big, torch.tensor([0.0, -0.0, 0.25, 0.75], dtype=dtype)])
    return torch.cat([values, -values])


@requires_opencl
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rounding_is_half_to_even_at_every_scale(dtype, axis):
    # the kernel rounds by adding and subtracting 2^23 (2^52), not with rint: its voxels must be
    # torch.round's wherever the two could differ, on each axis
    if dtype == torch.float64:
        requires_fp64()
    values = _rounding_cases(dtype)
    pts = torch.zeros(len(values), 3, dtype=dtype)
    pts[:, axis] = values
    feats = torch.arange(len(values), dtype=dtype)[:, None]
    a = voxel_scatter_mean(pts, feats, 1.0, backend="opencl")
    b = voxel_scatter_mean_reference(pts, feats, 1.0)
    assert torch.equal(a.coords, b.coords)
    assert torch.equal(a.point_to_voxel, b.point_to_voxel)


@requires_opencl
@pytest.mark.parametrize("channels", [1, 3, 16, 17, 64, 164])
def test_channel_counts_and_batches(channels):
    pts = _clustered(3000, centres=50, spread=0.3)
    feats = torch.randn(3000, channels)
    batch = torch.randint(0, 4, (3000,))
    a = voxel_scatter_mean(pts, feats, 0.1, batch_index=batch, backend="opencl")
    b = voxel_scatter_mean_reference(pts, feats, 0.1, batch_index=batch)
    _assert_same_grid(a, b, FP32_TOL, 1e-5)
    assert a.batch_size == 4
    # voxels are sorted by (b, i, j, k)
    keys = a.coords.long()
    lex = ((keys[:, 0] * 10_000 + keys[:, 1]) * 10_000 + keys[:, 2]) * 10_000 + keys[:, 3]
    assert bool((lex[1:] > lex[:-1]).all())


@requires_opencl
def test_million_points_in_one_voxel():
    # Kahan summation keeps the fp32 mean of 1e6 values within a few ulps of the fp64 mean,
    # where plain sequential fp32 summation drifts by ~1e-4 relative.
    n = 1_000_000
    pts = torch.full((n, 3), 0.3) + 1e-3 * torch.rand(n, 3)
    feats = torch.rand(n, 2) + 1.0
    a = voxel_scatter_mean(pts, feats, 1.0, backend="opencl")
    assert a.num_voxels == 1 and int(a.counts[0]) == n
    exact = feats.double().mean(0)
    torch.testing.assert_close(a.feats[0].double(), exact, rtol=1e-6, atol=0)


@requires_opencl
def test_million_random_points():
    n = 1_000_000
    pts = torch.rand(n, 3) * 20
    feats = torch.randn(n, 4)
    a = voxel_scatter_mean(pts, feats, 0.2, backend="opencl")
    b = voxel_scatter_mean_reference(pts, feats, 0.2)
    _assert_same_grid(a, b, FP32_TOL, 1e-5)


@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_zero_points(backend):
    g = voxel_scatter_mean(torch.zeros(0, 3), torch.zeros(0, 5), 0.1, backend=backend)
    assert g.num_voxels == 0 and g.feats.shape == (0, 5) and g.coords.shape == (0, 4)
    assert g.point_to_voxel.shape == (0,)


@requires_opencl
def test_deterministic_and_float64():
    requires_fp64()
    pts = _clustered(4000).double()
    feats = torch.randn(4000, 9, dtype=torch.float64)
    a = voxel_scatter_mean(pts, feats, 0.05, backend="opencl")
    a2 = voxel_scatter_mean(pts, feats, 0.05, backend="opencl")
    assert torch.equal(a.feats, a2.feats)  # bitwise: fixed summation order, no atomics
    b = voxel_scatter_mean_reference(pts, feats, 0.05)
    _assert_same_grid(a, b, 1e-12, 1e-12)
    assert a.feats.dtype == torch.float64 and a.mean_points.dtype == torch.float64


@requires_opencl
def test_gradcheck_fp64():
    requires_fp64()
    pts = _clustered(60, centres=6, spread=0.02).double()
    feats = torch.randn(60, 3, dtype=torch.float64, requires_grad=True)
    batch = torch.randint(0, 2, (60,))
    fn = lambda f: voxel_scatter_mean(pts, f, 0.1, batch_index=batch, backend="opencl").feats  # noqa: E731
    assert torch.autograd.gradcheck(fn, (feats,), eps=1e-6, atol=1e-8)


def _inside_voxels(n, voxel_size, dtype=torch.float32):
    """Points at least 0.2 voxel from every voxel face: a finite-difference step cannot move
    one into another voxel, so the voxel assignment stays fixed under gradcheck."""
    ijk = torch.randint(-4, 4, (n, 3)).to(dtype)
    return (ijk + (torch.rand(n, 3, dtype=dtype) - 0.5) * 0.6) * voxel_size


@requires_opencl
def test_mean_points_gradcheck_fp64():
    requires_fp64()
    pts = _inside_voxels(80, 0.1, torch.float64).requires_grad_(True)
    feats = torch.randn(80, 2, dtype=torch.float64, requires_grad=True)
    batch = torch.randint(0, 2, (80,))

    def fn(p, f):
        g = voxel_scatter_mean(p, f, 0.1, batch_index=batch, backend="opencl")
        return g.feats, g.mean_points
    assert torch.autograd.gradcheck(fn, (pts, feats), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_mean_points_gradient(backend):
    # d mean_points / d points is 1/count for a point's own voxel and 0 elsewhere; a float32
    # reciprocal of a count below 2^24 is within 1 ulp.
    pts = _clustered(3000).requires_grad_(True)
    g = voxel_scatter_mean(pts, torch.randn(3000, 5), 0.1, backend=backend)
    upstream = torch.randn_like(g.mean_points)
    (grad,) = torch.autograd.grad((g.mean_points * upstream).sum(), pts)
    counts = g.counts[g.point_to_voxel].to(torch.float32)
    torch.testing.assert_close(grad, upstream[g.point_to_voxel] / counts[:, None],
                               rtol=1e-6, atol=0)


@requires_opencl
@pytest.mark.parametrize("channels", [1, 15, 16, 33, 64])  # a partial block alone, whole ones, both
def test_gradient_matches_reference_fp32(channels):
    pts = _clustered(2000)
    feats = torch.randn(2000, channels, requires_grad=True)
    upstream = None
    grads = []
    for backend in ("opencl", "torch"):
        g = voxel_scatter_mean(pts, feats, 0.1, backend=backend)
        if upstream is None:
            upstream = torch.randn_like(g.feats)
        (gf,) = torch.autograd.grad((g.feats * upstream).sum(), feats)
        grads.append(gf)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-6, atol=1e-7)


@requires_opencl
@pytest.mark.parametrize("channels", [36, 64, 68, 164])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_streamed_rows_match_reference(dtype, channels):
    # The streaming stores of cl/voxel.cl on CPU drivers: rows of whole 16-lane blocks (64), rows
    # whose partial blocks at either end are stored plainly (164: those blocks are shared with
    # the rows beside them), and rows too short for that (36, 68). Both outputs come from the
    # host pool here (2.4 MB and more). Many points per voxel, in random order: the prefetch
    # cursor runs across voxels and work-item ranges.
    if dtype == torch.float64:
        requires_fp64()
    n, c = 9000, channels
    pts = _clustered(n, centres=300, spread=0.2).to(dtype)
    feats = torch.randn(n, c, dtype=dtype, requires_grad=True)
    tol = FP32_TOL if dtype == torch.float32 else 1e-12
    a = voxel_scatter_mean(pts, feats, 0.05, backend="opencl")
    b = voxel_scatter_mean_reference(pts, feats, 0.05)
    _assert_same_grid(a, b, tol, tol)
    upstream = torch.randn_like(b.feats)
    (ga,) = torch.autograd.grad((a.feats * upstream).sum(), feats)
    (gb,) = torch.autograd.grad((b.feats * upstream).sum(), feats)
    # each gradient is one product upstream / count on both sides: 1 ulp at most
    torch.testing.assert_close(ga, gb, rtol=2 * torch.finfo(dtype).eps, atol=0)


@requires_opencl
def test_backward_with_temporary_upstream_gradients():
    # out.sum() hands the backward a stride-0 gradient, which it makes contiguous in a temporary:
    # the queue must keep that temporary alive until the kernel has read it (found by the stress
    # suite: later calls read freed memory, ~1e15 garbage).
    pts = _clustered(3000)
    feats = torch.randn(3000, 24, requires_grad=True)
    for _ in range(4):
        g = voxel_scatter_mean(pts, feats, 0.1, backend="opencl")
        (grad,) = torch.autograd.grad(g.feats.sum(), feats)
        counts = g.counts[g.point_to_voxel].to(torch.float32)
        torch.testing.assert_close(grad, (1.0 / counts)[:, None].expand(-1, 24), rtol=1e-6,
                                   atol=0)
        torch.randn(3000, 24).sum()  # churn the allocator between calls


@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_bad_inputs(backend):
    pts, feats = torch.rand(10, 3), torch.rand(10, 4)
    cases = [
        (dict(points=torch.rand(10, 2)), "points"),
        (dict(points=pts.to(torch.int32)), "points"),
        (dict(feats=torch.rand(9, 4)), "feats"),
        (dict(feats=torch.rand(10)), "feats"),
        (dict(voxel_size=0.0), "voxel_size"),
        (dict(voxel_size=-1.0), "voxel_size"),
        (dict(voxel_size=float("nan")), "voxel_size"),
        (dict(batch_index=torch.zeros(9, dtype=torch.int64)), "batch_index"),
        (dict(batch_index=torch.zeros(10)), "batch_index"),
        (dict(batch_index=-torch.ones(10, dtype=torch.int64)), "batch_index"),
    ]
    bad_pts = pts.clone()
    bad_pts[3, 1] = float("nan")
    cases.append((dict(points=bad_pts), "points"))
    inf_pts = pts.clone()
    inf_pts[0, 0] = float("inf")
    cases.append((dict(points=inf_pts), "points"))
    bad_feats = feats.clone()
    bad_feats[2, 2] = float("inf")
    cases.append((dict(feats=bad_feats), "feats"))
    cases.append((dict(points=pts * 1e12, voxel_size=1e-3), "points"))
    for override, name in cases:
        kwargs = dict(points=pts, feats=feats, voxel_size=0.1, batch_index=None)
        kwargs.update(override)
        with pytest.raises(ValueError, match=name):
            voxel_scatter_mean(backend=backend, **kwargs)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_nonfinite_feature_in_any_lane_is_refused(backend, dtype):
    # 37 channels: two full 16-lane blocks of the CPU kernels' vector path and a tail of 5 on
    # the scalar path. One NaN or inf anywhere must be refused; the largest finite values must
    # not (x - x is 0 for them, as for every finite x).
    if backend == "opencl" and dtype == torch.float64:
        requires_fp64()
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(200, 3, generator=g, dtype=dtype)
    feats = torch.randn(200, 37, generator=g, dtype=dtype)
    huge = feats.clone()
    huge[::7] = torch.finfo(dtype).max
    voxel_scatter_mean(pts, huge, 0.1, backend=backend)
    for row, channel in [(0, 0), (17, 15), (199, 16), (64, 31), (5, 32), (123, 36)]:
        for value in (float("nan"), float("inf"), -float("inf")):
            bad = feats.clone()
            bad[row, channel] = value
            with pytest.raises(ValueError, match="feats must be finite"):
                voxel_scatter_mean(pts, bad, 0.1, backend=backend)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_key_overflow_is_refused(backend, dtype):
    # 2^31 voxels per axis in 3 axes need more than 63 bits: refused with an explicit error
    # instead of wrapping around into wrong voxels. (1.07e9 is exact in float32 too.)
    if backend == "opencl" and dtype == torch.float64:
        requires_fp64()
    pts = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], dtype=dtype) * 1.07e9
    with pytest.raises(ValueError, match="63 bits"):
        voxel_scatter_mean(pts, torch.ones(2, 1, dtype=dtype), 1.0, backend=backend)


def test_torch_reference_against_oracle():
    pts = _clustered(500)
    feats = torch.randn(500, 3)
    batch = torch.randint(0, 3, (500,))
    g = voxel_scatter_mean_reference(pts, feats, 0.2, batch_index=batch)
    coords, means = _oracle_means(pts, feats, 0.2, batch)
    assert torch.equal(g.coords, coords)
    torch.testing.assert_close(g.feats.double(), means, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g.centers(), g.coords[:, 1:].float() * 0.2)
