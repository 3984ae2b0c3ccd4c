"""Plane-sweep cost volume: OpenCL kernel vs the MVSplat-style torch reference, gradients,
geometry, skipping statistics and input checks.

Tolerances: float32 cost values are O(1) (unit-variance features, the 1/sqrt(C) scale). Both
backends differ only by summation order over C <= 32 products (~sqrt(C) ulp) and by how the
sample position is rounded (the kernel's camera constants come from float64, the reference
chains float32 matrix products: ~1e-6 relative in pixel coordinates, times the feature
gradient). 1e-4 absolute/relative (scaled by the largest value) leaves a margin of ~100 over
that, while an indexing or tap bug shows up as an O(1) error.
"""
import math

import pytest
import torch

from volsplat_cl.ops import (CostVolumeStats, inverse_depth_candidates, plane_sweep_cost_volume,
                             plane_sweep_cost_volume_reference, soft_argmax_depth)
from volsplat_cl.runtime import opencl_available
from volsplat_cl.testing import assert_close_scaled
from conftest import requires_fp64

needs_opencl = pytest.mark.skipif(not opencl_available(), reason="no OpenCL device found")
TOL = 1e-4


def rotation(axis, angle, dtype=torch.float64):
    axis = torch.as_tensor(axis, dtype=dtype)
    k = axis / axis.norm()
    kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=dtype)
    return torch.eye(3, dtype=dtype) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def intrinsics(h, w, gen, dtype=torch.float64):
    f = 0.8 + 0.4 * torch.rand(2, generator=gen, dtype=dtype)
    c = 0.4 + 0.2 * torch.rand(2, generator=gen, dtype=dtype)
    return torch.tensor([[f[0] * w, 0, c[0] * w], [0, f[1] * h, c[1] * h], [0, 0, 1]], dtype=dtype)


def make_case(B=2, S=2, C=20, h=13, w=17, D=7, kind="random", per_pixel=False, seed=0):
    """Features, cameras and depths in float64 (tests cast). kind picks the poses."""
    gen = torch.Generator().manual_seed(seed)
    K_ref = torch.stack([intrinsics(h, w, gen) for _ in range(B)])
    if kind == "identity":
        K_src = K_ref[:, None].expand(B, S, 3, 3).clone()
    else:
        K_src = torch.stack([torch.stack([intrinsics(h, w, gen) for _ in range(S)])
                             for _ in range(B)])
    T = torch.eye(4, dtype=torch.float64).repeat(B, S, 1, 1)
    for b in range(B):
        for s in range(S):
            if kind == "random":
                axis = torch.randn(3, generator=gen, dtype=torch.float64)
                T[b, s, :3, :3] = rotation(axis, 0.15 * float(torch.rand(1, generator=gen)))
                T[b, s, :3, 3] = 0.3 * torch.randn(3, generator=gen, dtype=torch.float64)
            elif kind == "translation":
                T[b, s, :3, 3] = 0.4 * torch.randn(3, generator=gen, dtype=torch.float64)
            elif kind == "rotation":  # strong: 50-80 degrees about a random axis
                axis = torch.randn(3, generator=gen, dtype=torch.float64)
                angle = math.radians(50 + 30 * float(torch.rand(1, generator=gen)))
                T[b, s, :3, :3] = rotation(axis, angle)
                T[b, s, :3, 3] = 0.1 * torch.randn(3, generator=gen, dtype=torch.float64)
            elif kind == "half_out":  # sideways by about half the field of view at depth 2
                T[b, s, 0, 3] = -1.0
    near, far = torch.full((B,), 0.5, dtype=torch.float64), torch.full((B,), 8.0, dtype=torch.float64)
    depths = inverse_depth_candidates(near, far, D)
    if kind == "half_out":
        depths = torch.full((B, D), 2.0, dtype=torch.float64) + 0.05 * torch.arange(D)
    if per_pixel:
        jitter = 1 + 0.1 * torch.rand(B, D, h, w, generator=gen, dtype=torch.float64)
        depths = depths[:, :, None, None] * jitter
    ref = torch.randn(B, C, h, w, generator=gen, dtype=torch.float64)
    src = torch.randn(B, S, C, h, w, generator=gen, dtype=torch.float64)
    return [ref, src, K_ref, K_src, T, depths]


def cast(args, dtype):
    return [a.to(dtype) for a in args]


def run_both(args, dtype=torch.float32, seed=1):
    """Cost and gradients of both backends for one random upstream gradient."""
    outs = []
    for op in (lambda *a: plane_sweep_cost_volume(*a, backend="opencl", return_stats=True),
               lambda *a: plane_sweep_cost_volume_reference(*a, return_stats=True)):
        a = cast(args, dtype)
        ref = a[0].clone().requires_grad_(True)
        src = a[1].clone().requires_grad_(True)
        cost, stats = op(ref, src, *a[2:])
        grad = torch.randn(cost.shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)
        g_ref, g_src = torch.autograd.grad(cost, (ref, src), grad)
        outs.append((cost.detach(), g_ref, g_src, stats))
    return outs


def check_against_reference(args, tol=TOL, stats_slack=0.0):
    (c1, r1, s1, st1), (c2, r2, s2, st2) = run_both(args)
    assert torch.isfinite(c1).all() and torch.isfinite(r1).all() and torch.isfinite(s1).all()
    assert_close_scaled(c1, c2, tol, "cost")
    assert_close_scaled(r1, r2, tol, "grad ref_feats")
    assert_close_scaled(s1, s2, tol, "grad src_feats")
    assert st1.samples == st2.samples and st1.candidates == st2.candidates
    # Validity is decided in each backend's own float32 rounding: a sample exactly on the image
    # border may flip (it carries zero weight either way).
    assert abs(st1.skipped_samples - st2.skipped_samples) <= stats_slack * st1.samples
    assert abs(st1.skipped_candidates - st2.skipped_candidates) <= stats_slack * st1.candidates
    return st1


# --------------------------------------------------------------------------------------------
# OpenCL vs the torch reference (float32)


@needs_opencl
@pytest.mark.parametrize("kind", ["random", "translation", "rotation"])
def test_matches_reference_poses(kind):
    check_against_reference(make_case(kind=kind, seed=3), stats_slack=1e-3)


@needs_opencl
def test_identity_pose_is_a_per_pixel_dot_product():
    args = make_case(B=1, S=2, C=20, h=9, w=11, D=4, kind="identity")
    (cost, g_ref, g_src, stats), (cost_ref, *_rest) = run_both(args)
    ref, src = cast(args[:2], torch.float32)
    # every sample lands exactly on its own pixel centre, whatever the depth
    expected = (ref[:, None] * src).sum(2).mean(1) / math.sqrt(20)
    for d in range(4):
        assert_close_scaled(cost[:, d], expected, TOL, "identity cost")
    assert_close_scaled(cost, cost_ref, TOL, "identity vs reference")
    assert stats.skipped_samples == 0 and stats.skipped_candidates == 0


@needs_opencl
def test_per_pixel_depths_odd_sizes_and_channels():
    # C=3 and C=20 are not multiples of the vector width; 13x17 and 5x3 are not multiples of
    # any work-group size; S=3 sources.
    check_against_reference(make_case(B=2, S=3, C=3, h=13, w=17, D=5, per_pixel=True, seed=5),
                            stats_slack=1e-3)
    check_against_reference(make_case(B=1, S=1, C=20, h=5, w=3, D=6, per_pixel=True, seed=6),
                            stats_slack=1e-3)


@needs_opencl
@pytest.mark.parametrize("B,S,C,h,w,D", [(2, 3, 33, 17, 23, 12), (1, 1, 1, 7, 5, 3),
                                         (3, 2, 65, 9, 31, 4)])
def test_odd_shapes_values_and_gradients(B, S, C, h, w, D):
    # Channel counts one past a vector width, prime image sides, several sources and batches:
    # every tail of the packing, binning and tile loops. (2, 3, 33, 17, 23, 12) once gave the
    # right costs and gradients off by 0.8 relative on rusticl 22.3.6 (llvmpipe's loop limit).
    check_against_reference(make_case(B=B, S=S, C=C, h=h, w=w, D=D, seed=B * S + C),
                            stats_slack=1e-3)


@needs_opencl
def test_far_and_near_points():
    args = make_case(B=1, S=2, C=20, h=12, w=10, D=4, seed=7)
    args[5] = torch.tensor([[1e-3, 2e-3, 1e3, 1e4]], dtype=torch.float64)
    check_against_reference(args, stats_slack=1e-3)
    # points at 1e4 barely move between views (tiny parallax): almost nothing is skipped there,
    # while at 1e-3 the 0.3-unit baseline throws almost everything out of view
    a = cast(args, torch.float32)
    cost, stats = plane_sweep_cost_volume(*a, backend="opencl", return_stats=True)
    assert torch.isfinite(cost).all()


@needs_opencl
def test_half_of_the_image_out_of_view_is_skipped():
    args = make_case(B=1, S=1, C=20, h=16, w=16, D=3, kind="half_out", seed=8)
    stats = check_against_reference(args, stats_slack=1e-3)
    assert 0.3 < stats.skipped_sample_fraction < 0.7
    assert stats.skipped_candidate_fraction == pytest.approx(stats.skipped_sample_fraction)
    cost = plane_sweep_cost_volume(*cast(args, torch.float32), backend="opencl")
    assert (cost == 0).float().mean() >= stats.skipped_candidate_fraction - 1e-6


@needs_opencl
def test_everything_behind_the_source_camera():
    args = make_case(B=1, S=2, C=4, h=6, w=7, D=3, kind="identity", seed=9)
    args[4][:, :, :3, :3] = rotation([0, 1, 0], math.pi)  # the sources look backwards
    (cost, g_ref, g_src, stats), (cost_ref, gr_ref, gs_ref, _) = run_both(args)
    assert stats.skipped_sample_fraction == 1.0 and stats.skipped_candidate_fraction == 1.0
    assert (cost == 0).all() and (g_ref == 0).all() and (g_src == 0).all()
    assert (cost_ref == 0).all()


@needs_opencl
def test_backward_is_deterministic():
    args = cast(make_case(B=1, S=2, C=20, h=11, w=9, D=16, seed=10), torch.float32)
    grads = []
    for _ in range(2):
        ref = args[0].clone().requires_grad_(True)
        src = args[1].clone().requires_grad_(True)
        cost = plane_sweep_cost_volume(ref, src, *args[2:], backend="opencl")
        grads.append(torch.autograd.grad(cost, (ref, src), torch.ones_like(cost)))
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])


@needs_opencl
def test_single_feature_input_needs_grad():
    args = cast(make_case(B=1, S=2, C=5, h=6, w=5, D=3, seed=11), torch.float32)
    src = args[1].clone().requires_grad_(True)
    cost = plane_sweep_cost_volume(args[0], src, *args[2:], backend="opencl")
    (g,) = torch.autograd.grad(cost.sum(), (src,))
    src_r = args[1].clone().requires_grad_(True)
    (g_r,) = torch.autograd.grad(
        plane_sweep_cost_volume_reference(args[0], src_r, *args[2:]).sum(), (src_r,))
    assert_close_scaled(g, g_r, TOL, "grad src only")


# --------------------------------------------------------------------------------------------
# gradcheck (float64, OpenCL path)


@needs_opencl
@pytest.mark.parametrize("per_pixel", [False, True])
def test_gradcheck_float64(per_pixel):
    requires_fp64()
    args = make_case(B=1, S=2, C=3, h=5, w=6, D=3, per_pixel=per_pixel, seed=12)
    ref = args[0].clone().requires_grad_(True)
    src = args[1].clone().requires_grad_(True)
    fn = lambda r, s: plane_sweep_cost_volume(r, s, *args[2:], backend="opencl")  # noqa: E731
    assert torch.autograd.gradcheck(fn, (ref, src), eps=1e-6, atol=1e-8, rtol=1e-6)


@needs_opencl
def test_float64_matches_reference_tightly():
    requires_fp64()
    (c1, r1, s1, _), (c2, r2, s2, _) = run_both(make_case(seed=13), dtype=torch.float64)
    for got, want, what in ((c1, c2, "cost"), (r1, r2, "grad ref"), (s1, s2, "grad src")):
        assert_close_scaled(got, want, 1e-10, what)


# --------------------------------------------------------------------------------------------
# Geometry: a textured fronto-parallel plane seen by two cameras


def plane_scene(h=24, w=32, C=16, depth_index=9, D=20, seed=14):
    """A plane z = Z0 in the reference camera, textured by C random sinusoids; the source camera
    is the reference moved sideways so that the plane's disparity is exactly 4 pixels (taps land
    on pixel centres at the true depth)."""
    gen = torch.Generator().manual_seed(seed)
    f = 24.0
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float64)
    depths = inverse_depth_candidates(torch.tensor([1.0], dtype=torch.float64),
                                      torch.tensor([10.0], dtype=torch.float64), D)
    z0 = float(depths[0, depth_index])
    baseline = 4.0 * z0 / f
    # wavelengths of about 3-12 pixels on the plane (a pixel spans z0 / f there)
    freq = (2 * math.pi * f / z0) / (3 + 9 * torch.rand(C, 2, generator=gen, dtype=torch.float64)) * \
        torch.where(torch.rand(C, 2, generator=gen) < 0.5, -1.0, 1.0).double()
    phase = 2 * math.pi * torch.rand(C, generator=gen, dtype=torch.float64)

    def texture(X, Y):  # [C, h, w], unit norm over channels
        t = torch.sin(freq[:, 0, None, None] * X + freq[:, 1, None, None] * Y + phase[:, None, None])
        return t / t.norm(dim=0, keepdim=True)

    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5,
                            torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    rx, ry = (xs - w / 2) / f, (ys - h / 2) / f
    ref = texture(rx * z0, ry * z0)
    src = texture(rx * z0 + baseline, ry * z0)  # source centre at x = +baseline, same rotation
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = -baseline
    return (ref[None], src[None, None], K[None], K[None, None], T[None, None], depths, z0)


@needs_opencl
@pytest.mark.parametrize("backend", ["opencl", "torch"])
def test_cost_peaks_at_the_plane_depth(backend):
    ref, src, K_ref, K_src, T, depths, z0 = plane_scene()
    args = cast([ref, src, K_ref, K_src, T, depths], torch.float32)
    cost = plane_sweep_cost_volume(*args, backend=backend)
    best = cost.argmax(1)[0]  # [h, w]
    # the source sees the plane point of reference column x at column x - 4: columns 0..3 are
    # out of its view
    visible = best[:, 4:]
    assert (visible == 9).float().mean() >= 0.98
    # features are unit vectors: at the true depth the correlation is exactly 1 / sqrt(C)
    assert float(cost[0, 9, :, 4:].min()) == pytest.approx(1 / math.sqrt(16), rel=1e-4)
    depth = soft_argmax_depth(cost * 200.0, args[5])[0, :, 4:]
    assert float((depth - z0).abs().median()) < 0.02 * z0


def test_cost_peaks_at_the_plane_depth_reference_only():
    ref, src, K_ref, K_src, T, depths, z0 = plane_scene()
    cost = plane_sweep_cost_volume_reference(ref, src, K_ref, K_src, T, depths)
    assert (cost.argmax(1)[0, :, 4:] == 9).float().mean() >= 0.98


# --------------------------------------------------------------------------------------------
# Helpers


def test_inverse_depth_candidates():
    near, far = torch.tensor([0.5, 1.0]), torch.tensor([10.0, 100.0])
    d = inverse_depth_candidates(near, far, 5)
    assert d.shape == (2, 5)
    torch.testing.assert_close(d[:, 0], far)
    torch.testing.assert_close(d[:, -1], near)
    inv = 1.0 / d.double()
    steps = inv[:, 1:] - inv[:, :-1]
    torch.testing.assert_close(steps, steps[:, :1].expand_as(steps), rtol=1e-5, atol=1e-7)
    for bad in [(torch.tensor([0.0]), torch.tensor([1.0])), (torch.tensor([2.0]), torch.tensor([1.0])),
                (torch.tensor([1.0]), torch.tensor([float("inf")]))]:
        with pytest.raises(ValueError):
            inverse_depth_candidates(*bad, 4)
    with pytest.raises(ValueError):
        inverse_depth_candidates(near, far, 0)


def test_soft_argmax_depth():
    depths = torch.tensor([[8.0, 4.0, 2.0, 1.0]])
    cost = torch.full((1, 4, 2, 3), -1e4)
    cost[:, 2] = 1e4
    torch.testing.assert_close(soft_argmax_depth(cost, depths), torch.full((1, 2, 3), 2.0))
    flat = torch.zeros(1, 4, 2, 3)
    expected = 1.0 / (1.0 / depths).mean()
    torch.testing.assert_close(soft_argmax_depth(flat, depths), expected.expand(1, 2, 3))
    per_pixel = depths[:, :, None, None].expand(1, 4, 2, 3)
    torch.testing.assert_close(soft_argmax_depth(flat, per_pixel), expected.expand(1, 2, 3))


def test_reference_stats_and_torch_backend():
    args = cast(make_case(B=1, S=2, C=4, h=6, w=7, D=3, kind="half_out"), torch.float32)
    cost, stats = plane_sweep_cost_volume(*args, backend="torch", return_stats=True)
    assert isinstance(stats, CostVolumeStats)
    assert stats.samples == 2 * 3 * 42 and stats.candidates == 3 * 42
    assert 0 < stats.skipped_sample_fraction < 1
    torch.testing.assert_close(cost, plane_sweep_cost_volume_reference(*args))


# --------------------------------------------------------------------------------------------
# Bad inputs (the checks run before either backend)


@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=needs_opencl)])
def test_bad_inputs_raise(backend):
    base = cast(make_case(B=1, S=2, C=4, h=6, w=7, D=3), torch.float32)

    def call(**changes):
        names = ["ref_feats", "src_feats", "K_ref", "K_src", "ref_to_src", "depths"]
        args = [changes.get(n, a) for n, a in zip(names, base)]
        return plane_sweep_cost_volume(*args, backend=backend)

    singular = base[2].clone()
    singular[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match="K_ref"):
        call(K_ref=singular)
    singular_src = base[3].clone()
    singular_src[0, 1] = 0.0
    with pytest.raises(ValueError, match="K_src"):
        call(K_src=singular_src)
    for value in (float("nan"), float("inf")):
        pose = base[4].clone()
        pose[0, 0, 1, 3] = value
        with pytest.raises(ValueError, match="ref_to_src"):
            call(ref_to_src=pose)
    with pytest.raises(ValueError, match="src_feats"):
        call(src_feats=base[1][:, :, :3])  # C mismatch
    with pytest.raises(ValueError, match="src_feats"):
        call(src_feats=base[1][..., :5])  # w mismatch
    with pytest.raises(ValueError, match="ref_to_src"):
        call(ref_to_src=base[4][:, :1])  # S mismatch
    with pytest.raises(ValueError, match="depths"):
        call(depths=base[5][None])
    with pytest.raises(ValueError, match="depths"):
        call(depths=-base[5])
    with pytest.raises(ValueError, match="depths"):
        call(depths=torch.ones(1, 3, 5, 7))  # per-pixel with the wrong h
    with pytest.raises(ValueError, match="src_feats"):
        call(src_feats=base[1].double())


# --------------------------------------------------------------------------------------------
# Other vector widths: GPUs run the same kernels with VEC = 1 (one channel per instruction);
# the widths in between are what other CPUs report as native.


@needs_opencl
@pytest.mark.parametrize("vec,dtype", [(1, torch.float32)] + [
    pytest.param(v, d, marks=pytest.mark.slow)
    for v in (1, 2, 4, 8) for d in (torch.float32, torch.float64) if (v, d) != (1, torch.float32)])
def test_other_vector_widths(monkeypatch, vec, dtype):
    import dataclasses
    from volsplat_cl.runtime import get_runtime
    rt = get_runtime()
    if vec > (rt.limits.vector_width_double if dtype == torch.float64
              else rt.limits.vector_width_float):
        pytest.skip(f"the device's native width is below {vec}")
    # the width the launch layer reads (as VOLSPLAT_CL_LIMITS=vector_width_float=... would set)
    monkeypatch.setattr(rt, "limits", dataclasses.replace(
        rt.limits, vector_width_float=vec, vector_width_double=vec))
    tol = TOL if dtype == torch.float32 else 1e-10
    args = make_case(B=1, S=2, C=5, h=7, w=9, D=18, per_pixel=vec % 2 == 0, seed=20 + vec)
    (c1, r1, s1, _), (c2, r2, s2, _) = run_both(args, dtype=dtype)
    for got, want, what in ((c1, c2, "cost"), (r1, r2, "grad ref"), (s1, s2, "grad src")):
        assert_close_scaled(got, want, tol, what)
