"""Tiled Gaussian rasterizer: OpenCL kernels against the torch references.

Oracles: ``rasterization_reference`` (dense loop over the Gaussians in depth order, readable) on
small scenes, ``rasterization_torch`` (tile lists + cumprod, vectorised) on large ones; the two
are checked against each other first. Gradients are compared through a random linear loss.
"""
import math

import pytest
import torch

import volsplat_cl
from volsplat_cl.ops import rasterization, rasterization_reference, rasterization_torch
from volsplat_cl.runtime import opencl_available
from volsplat_cl.testing import assert_close_scaled
from conftest import requires_fp64

needs_opencl = pytest.mark.skipif(not opencl_available(), reason="no OpenCL device")


def _look_at(eye, target, dtype):
    """World-to-camera matrix of an OpenCV camera at ``eye`` looking at ``target`` (y down)."""
    eye, target = torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype)
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(torch.tensor([0.0, -1.0, 0.0], dtype=dtype), z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    vm = torch.eye(4, dtype=dtype)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ eye
    return vm


def make_scene(n, cams, width, height, dtype=torch.float32, seed=0, sh_degree=None,
               covars=False, scale=0.06):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([2.4, 1.8, 1.6],
                                                                              dtype=dtype)
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=dtype) * 0.4) * scale
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    opacities = torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g, dtype=dtype)
    else:
        colors = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.3
    eyes = [(0.0, 0.0, -4.0), (0.8, -0.3, -3.8), (-0.7, 0.4, -3.9)]
    viewmats = torch.stack([_look_at(eyes[c % 3], (0.0, 0.0, 0.0), dtype) for c in range(cams)])
    f = 1.1 * width
    Ks = torch.tensor([[f, 0, width / 2 + 0.3], [0, f, height / 2 - 0.2], [0, 0, 1]],
                      dtype=dtype).repeat(cams, 1, 1)
    scene = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                 viewmats=viewmats, Ks=Ks)
    if covars:
        from volsplat_cl.gaussian_math import quat_scale_to_covar
        scene["covars"] = quat_scale_to_covar(quats, scales)
        scene["quats"] = scene["scales"] = None
    return scene


_DIFF = ("means", "quats", "scales", "covars", "opacities", "colors", "backgrounds")


def render_and_grads(fn, scene, width, height, seed=1, **kw):
    """Image, alpha and the gradients of a random linear loss of both."""
    leaves = {k: (v.clone().requires_grad_(True) if v is not None and k in _DIFF else v)
              for k, v in scene.items()}
    bg = kw.pop("backgrounds", None)
    if bg is not None:
        bg = bg.clone().requires_grad_(True)
    render, alphas, meta = fn(leaves["means"], leaves["quats"], leaves["scales"],
                              leaves["opacities"], leaves["colors"], leaves["viewmats"],
                              leaves["Ks"], width, height, covars=leaves.get("covars"),
                              backgrounds=bg, **kw)
    g = torch.Generator().manual_seed(seed)
    w_r = torch.randn(render.shape, generator=g, dtype=render.dtype)
    w_a = torch.randn(alphas.shape, generator=g, dtype=render.dtype)
    ((render * w_r).sum() + (alphas * w_a).sum()).backward()
    grads = {k: v.grad for k, v in leaves.items() if isinstance(v, torch.Tensor) and v.requires_grad}
    if bg is not None:
        grads["backgrounds"] = bg.grad
    return render.detach(), alphas.detach(), grads, meta


def ocl(**fixed):
    def fn(*args, **kw):
        return rasterization(*args, backend="opencl", **fixed, **kw)
    return fn


# ---------------------------------------------------------------------------------------------
# the references agree with each other (no OpenCL needed)


@pytest.mark.parametrize("mode,sh", [("RGB", None), ("RGB+ED", 2)])
def test_tiled_torch_matches_dense_reference(mode, sh):
    scene = make_scene(120, 2, 37, 29, torch.float64, seed=4, sh_degree=sh)
    kw = dict(render_mode=mode, sh_degree=sh, tile_size=8,
              backgrounds=torch.rand(2, 3, dtype=torch.float64))
    r1, a1, g1, _ = render_and_grads(rasterization_reference, scene, 37, 29, **kw)
    r2, a2, g2, _ = render_and_grads(rasterization_torch, scene, 37, 29, **kw)
    # same operations on the same values in fp64: only summation order differs
    assert torch.allclose(r1, r2, atol=1e-12) and torch.allclose(a1, a2, atol=1e-12)
    for k in g1:
        assert_close_scaled(g2[k], g1[k], 1e-10, k)


def test_torch_backend_is_the_vectorised_reference():
    scene = make_scene(50, 1, 24, 20, seed=2)
    r1, a1, _ = rasterization(*[scene[k] for k in ("means", "quats", "scales", "opacities",
                                                   "colors", "viewmats", "Ks")], 24, 20,
                              backend="torch")
    r2, a2, _ = rasterization_torch(*[scene[k] for k in ("means", "quats", "scales",
                                                         "opacities", "colors", "viewmats",
                                                         "Ks")], 24, 20)
    assert torch.equal(r1, r2) and torch.equal(a1, a2)


def test_exported_names():
    from volsplat_cl.model.volsplat import VolSplat
    assert volsplat_cl.rasterization is rasterization
    assert volsplat_cl.ops.rasterization is rasterization
    assert volsplat_cl.VolSplat is VolSplat


# ---------------------------------------------------------------------------------------------
# OpenCL against the references, fp32

# image: fp32 compositing of the same terms in the same order, exp within 2 ulp -> 1e-5;
# gradients: sums over up to thousands of pixels in a different order, and the backward's
# transmittance recovered by division (x up to 1000 per Gaussian) -> 2e-3 of the largest entry.
IMG_ATOL, GRAD_RTOL = 2e-5, 2e-3

CASES = [
    # n, cams, W, H, tile, mode, sh, covars, background
    (1, 1, 17, 13, 16, "RGB", None, False, False),
    (300, 2, 45, 31, 8, "RGB+ED", 2, False, True),
    (800, 3, 40, 27, 16, "RGB", 3, True, True),
    (500, 1, 33, 35, 8, "D", None, False, False),
]


@needs_opencl
@pytest.mark.parametrize("n,cams,W,H,tile,mode,sh,covars,bg", CASES)
def test_opencl_matches_dense_reference(n, cams, W, H, tile, mode, sh, covars, bg):
    scene = make_scene(n, cams, W, H, seed=n, sh_degree=sh, covars=covars)
    kw = dict(render_mode=mode, sh_degree=sh, tile_size=tile)
    if bg:
        kw["backgrounds"] = torch.rand(cams, 3)
    r1, a1, g1, meta = render_and_grads(ocl(), scene, W, H, **kw)
    r2, a2, g2, _ = render_and_grads(rasterization_reference, scene, W, H, **kw)
    depth_scale = 5.0 if mode != "RGB" else 1.0  # depth channels are ~4 units, not ~1
    assert (r1 - r2).abs().max() <= IMG_ATOL * depth_scale
    assert (a1 - a2).abs().max() <= IMG_ATOL
    assert set(g1) == set(g2)
    for k in g1:
        assert_close_scaled(g1[k], g2[k], GRAD_RTOL, k)
    assert meta["backend"] == "opencl" and meta["means2d"].shape == (cams, n, 2)


@needs_opencl
def test_opencl_matches_vectorised_reference_20k():
    W, H = 97, 71
    scene = make_scene(20000, 1, W, H, seed=7, sh_degree=1, scale=0.02)
    kw = dict(sh_degree=1, tile_size=16, backgrounds=torch.rand(1, 3))
    r1, a1, g1, meta = render_and_grads(ocl(), scene, W, H, **kw)
    r2, a2, g2, _ = render_and_grads(rasterization_torch, scene, W, H, **kw)
    assert (r1 - r2).abs().max() <= IMG_ATOL and (a1 - a2).abs().max() <= IMG_ATOL
    for k in g1:
        assert_close_scaled(g1[k], g2[k], GRAD_RTOL, k)
    assert meta["pixels_stopped_early"] > 0  # the scene is dense enough to saturate pixels


@needs_opencl
@pytest.mark.parametrize("work_items,tile", [(16, 16), (64, 8)])
def test_gpu_shaped_work_groups_match(work_items, tile):
    """Several work-items per tile (the GPU path, local-memory reductions) = one per tile."""
    scene = make_scene(400, 2, 41, 30, seed=11, sh_degree=1)
    kw = dict(sh_degree=1, tile_size=tile, render_mode="RGB+ED", backgrounds=torch.rand(2, 3))
    r1, a1, g1, _ = render_and_grads(ocl(work_items=work_items), scene, 41, 30, **kw)
    r2, a2, g2, _ = render_and_grads(ocl(work_items=1), scene, 41, 30, **kw)
    assert torch.equal(r1, r2) and torch.equal(a1, a2)  # same per-pixel arithmetic
    for k in g1:
        assert_close_scaled(g1[k], g2[k], 1e-5, k)  # only the per-pair sum order differs


# ---------------------------------------------------------------------------------------------
# fp64 gradcheck on the OpenCL path


@needs_opencl
@pytest.mark.parametrize("covars", [False, True])
def test_gradcheck_fp64(covars):
    requires_fp64()
    # SH degree 3 with quats+scales over two cameras, checked along random directions (fast
    # mode: one backward per check); plain colours with covars on one small camera, full
    # Jacobian. Opacities stay in (0.05, 0.95): no alpha clamp or threshold within eps.
    W, H, cams = (13, 11, 2) if not covars else (8, 7, 1)
    sh = None if covars else 3
    scene = make_scene(6, cams, W, H, torch.float64, seed=5, sh_degree=sh, covars=covars,
                       scale=0.3)
    bg = torch.rand(cams, 3, dtype=torch.float64)
    names = ["means", "covars" if covars else "quats", "opacities", "colors"]
    if not covars:
        names.append("scales")

    def fn(*xs):
        s = dict(scene, **dict(zip(names, xs[:-1])))
        r, a, _ = rasterization(s["means"], s["quats"], s["scales"], s["opacities"],
                                s["colors"], s["viewmats"], s["Ks"], W, H,
                                covars=s.get("covars"), sh_degree=sh, backgrounds=xs[-1],
                                render_mode="RGB+ED", tile_size=8, backend="opencl")
        return r, a

    inputs = [scene[k].clone().requires_grad_(True) for k in names] + [bg.requires_grad_(True)]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4,
                                    fast_mode=not covars)


# ---------------------------------------------------------------------------------------------
# skipping is lossless and reported


@needs_opencl
def test_tile_size_and_culls_do_not_change_the_image():
    W, H = 53, 37
    scene = make_scene(1500, 2, W, H, seed=9, scale=0.05)
    args = [scene[k] for k in ("means", "quats", "scales", "opacities", "colors", "viewmats",
                               "Ks")]
    ref, ref_a, meta16 = rasterization(*args, W, H, tile_size=16, backend="opencl")
    for kw in (dict(tile_size=8), dict(tile_size=5), dict(tile_size=16, ellipse_test=False)):
        r, a, meta = rasterization(*args, W, H, backend="opencl", **kw)
        assert (r - ref).abs().max() <= 1e-6 and (a - ref_a).abs().max() <= 1e-6, kw
        if kw.get("ellipse_test") is False:
            assert meta["n_pairs"] == meta["n_pairs_bbox"] >= meta16["n_pairs"]
    # the dense torch reference has no tiles at all
    r_ref, a_ref, _ = rasterization_reference(*args, W, H)
    assert (ref - r_ref).abs().max() <= IMG_ATOL


@needs_opencl
def test_meta_reports_what_was_skipped():
    W, H = 40, 30
    scene = make_scene(200, 1, W, H, seed=3)
    means, opac = scene["means"].clone(), scene["opacities"].clone()
    means[:10, 2] = -6.0          # behind the camera (camera at z = -4 looking at +z)
    opac[10:20] = 0.0             # can never reach alpha 1/255
    means[20:30, 0] = 50.0        # far outside the frustum
    r, a, meta = rasterization(means, scene["quats"], scene["scales"], opac, scene["colors"],
                               scene["viewmats"], scene["Ks"], W, H, backend="opencl")
    assert meta["culled"]["depth"] >= 10
    assert meta["culled"]["opacity"] >= 10
    assert meta["culled"]["offscreen"] >= 10
    assert meta["n_culled"] == sum(meta["culled"].values())
    assert not meta["valid"][0, :30].any()
    assert 0 < meta["n_pairs"] <= meta["n_pairs_bbox"]
    assert meta["gaussian_pixel_evals"] <= meta["n_pairs"] * meta["tile_size"] ** 2
    assert meta["empty_tiles"] >= 0 and meta["radii"].shape == (1, 200, 2)


@needs_opencl
def test_deterministic():
    scene = make_scene(600, 2, 31, 23, seed=13, sh_degree=2)
    kw = dict(sh_degree=2, tile_size=8)
    r1, _, g1, _ = render_and_grads(ocl(), scene, 31, 23, **kw)
    r2, _, g2, _ = render_and_grads(ocl(), scene, 31, 23, **kw)
    assert torch.equal(r1, r2) and all(torch.equal(g1[k], g2[k]) for k in g1)


# ---------------------------------------------------------------------------------------------
# each stage alone against its torch reference (the same inputs, the other stages left out)


def _stage_inputs(mode="RGB+ED", sh=1, covars=False, seed=3, dtype=torch.float32):
    from volsplat_cl.ops.rasterize import RasterConfig
    scene = make_scene(120, 2, 37, 29, dtype=dtype, seed=seed, sh_degree=sh, covars=covars)
    cfg = RasterConfig(37, 29, tile_size=8, render_mode=mode, sh_degree=sh)
    return scene, cfg


def _projection_args(scene):
    from volsplat_cl.ops.rasterize import covars_upper_triangle
    leaves = {k: (v.clone().requires_grad_(True) if v is not None and k in _DIFF else v)
              for k, v in scene.items()}
    covars6 = None if leaves.get("covars") is None else covars_upper_triangle(leaves["covars"])
    args = (leaves["means"], leaves["quats"], leaves["scales"], covars6, leaves["opacities"],
            leaves["colors"], leaves["viewmats"], leaves["Ks"])
    return leaves, args


@needs_opencl
@pytest.mark.parametrize("mode,sh,covars", [("RGB+ED", 1, False), ("RGB", None, True),
                                            ("D", 3, False)])
def test_projection_stage_matches_reference(mode, sh, covars):
    from volsplat_cl.ops.rasterize import project_opencl, project_reference
    scene, cfg = _stage_inputs(mode, sh, covars)
    outs, grads = [], []
    for project in (project_opencl, project_reference):
        leaves, args = _projection_args(scene)
        proj = project(*args, cfg)
        proj = proj[0] if isinstance(proj, tuple) else proj
        outs.append(proj)
        g = torch.Generator().manual_seed(7)
        loss = sum((getattr(proj, k) * torch.randn(getattr(proj, k).shape, generator=g)).sum()
                   for k in ("means2d", "conics", "feats"))
        loss.backward()
        grads.append({k: v.grad for k, v in leaves.items()
                      if isinstance(v, torch.Tensor) and v.requires_grad})
    got, want = outs
    assert torch.equal(got.valid, want.valid) and got.valid.any()
    v = want.valid
    for k in ("means2d", "conics", "feats", "extents"):
        assert_close_scaled(getattr(got, k)[v], getattr(want, k)[v], 1e-4, k)
    assert_close_scaled(got.depths, want.depths, 1e-5, "depths")
    for k in grads[1]:
        if k == "opacities":  # the projection passes no gradient to them (compositing does)
            assert grads[0][k] is None
            continue
        assert_close_scaled(grads[0][k], grads[1][k], 2e-4, f"grad {k}")


@needs_opencl
@pytest.mark.parametrize("ellipse_test", [False, True])
def test_tile_stage_matches_reference(ellipse_test):
    import dataclasses
    from volsplat_cl.ops.rasterize import (intersect_tiles_opencl, intersect_tiles_reference,
                                           project_opencl)
    scene, cfg = _stage_inputs()
    cfg = dataclasses.replace(cfg, ellipse_test=ellipse_test)
    with torch.no_grad():
        proj, coverage = project_opencl(*_projection_args(scene)[1], cfg)
    got = intersect_tiles_opencl(proj, coverage, scene["opacities"], cfg)
    want = intersect_tiles_reference(proj, cfg)  # the bounding-box pairs
    assert want.n_pairs > 100
    if not ellipse_test:
        for k in ("tile_start", "tile_end", "sorted_gid", "order", "offsets", "counts"):
            assert torch.equal(getattr(got, k), getattr(want, k)), k
        return
    # the exact test keeps a subset of the box pairs, in the same (tile, depth) order
    assert 0 < got.n_pairs < want.n_pairs
    assert bool((got.counts <= want.counts).all())
    for t in torch.nonzero(got.tile_end > got.tile_start).squeeze(1).tolist():
        kept = got.sorted_gid[got.tile_start[t]:got.tile_end[t]].tolist()
        box = want.sorted_gid[want.tile_start[t]:want.tile_end[t]].tolist()
        position = [box.index(g) for g in kept]
        assert position == sorted(position), t


@needs_opencl
@pytest.mark.parametrize("mode,bg", [("RGB+ED", True), ("RGB", False)])
def test_composite_stage_matches_reference(mode, bg):
    from volsplat_cl.ops.rasterize import (Projection, composite_dense_reference,
                                           composite_opencl, intersect_tiles_reference,
                                           project_reference)
    scene, cfg = _stage_inputs(mode)
    with torch.no_grad():
        proj = project_reference(*_projection_args(scene)[1], cfg)
    tiles = intersect_tiles_reference(proj, cfg)  # the torch stage 2: stage 3 alone
    outs, grads = [], []
    for composite in (composite_opencl, composite_dense_reference):
        leaves = {k: getattr(proj, k).clone().requires_grad_(True)
                  for k in ("means2d", "conics", "feats")}
        opac = scene["opacities"].clone().requires_grad_(True)
        # backgrounds of the composited channels: the depth channel's is 0 (as rasterization's)
        back = torch.rand(2, proj.feats.shape[-1], generator=torch.Generator().manual_seed(2))
        back[:, proj.feats.shape[-1] - int(cfg.with_depth):] = 0
        back = back.requires_grad_(True) if bg else None
        p = Projection(leaves["means2d"], leaves["conics"], proj.depths, leaves["feats"],
                       proj.extents, proj.valid)
        args = (p, opac, back, tiles, cfg) if composite is composite_opencl else (p, opac, back,
                                                                                  cfg)
        render, alphas = composite(*args)[:2]
        g = torch.Generator().manual_seed(9)
        loss = ((render * torch.randn(render.shape, generator=g)).sum()
                + (alphas * torch.randn(alphas.shape, generator=g)).sum())
        loss.backward()
        outs.append((render.detach(), alphas.detach()))
        grads.append(dict(leaves, opacities=opac, **({"backgrounds": back} if bg else {})))
    assert_close_scaled(outs[0][0], outs[1][0], 1e-5, "render")
    assert_close_scaled(outs[0][1], outs[1][1], 1e-5, "alphas")
    for k in grads[1]:
        assert_close_scaled(grads[0][k].grad, grads[1][k].grad, 1e-4, f"grad {k}")


def _stage_state(output, inputs):
    """Weak references to what the rasterizer's stage nodes saved for the backward, less the
    caller's own input tensors (which outlive the graph anyway)."""
    import weakref

    seen, todo, refs = set(), [output.grad_fn], []
    while todo:
        node = todo.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        if type(node).__name__.endswith("OpenCLBackward"):
            refs += [weakref.ref(t) for t in node.saved_tensors
                     if t is not None and not any(t is x for x in inputs)]
        todo += [f for f, _ in node.next_functions]
    return refs


@needs_opencl
def test_forward_state_is_freed_with_the_graph():
    """The device buffers of a forward live exactly as long as its autograd graph: without gc
    (a cycle through the C++ graph is invisible to it), dropping the outputs frees them, after
    a backward or without one. Training leaked a few MB per step before this held."""
    import gc

    scene = make_scene(300, 1, 32, 32, seed=5, sh_degree=1)
    params = {k: scene[k].clone().requires_grad_() for k in
              ("means", "quats", "scales", "opacities", "colors")}
    inputs = list(params.values()) + [scene["viewmats"], scene["Ks"]]
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for with_backward in (True, False):
            img, alpha, _ = rasterization(**params, viewmats=scene["viewmats"], Ks=scene["Ks"],
                                          width=32, height=32, sh_degree=1, backend="opencl")
            state = _stage_state(img, inputs)
            # both stage nodes (projection, compositing) hold state until the outputs go
            assert len(state) >= 10 and all(r() is not None for r in state)
            if with_backward:
                (img.sum() + alpha.sum()).backward()
            del img, alpha
            assert all(r() is None for r in state), with_backward
    finally:
        if gc_was_enabled:
            gc.enable()


@needs_opencl
@pytest.mark.parametrize("n", [0, 7])
def test_nothing_visible(n):
    """No Gaussians, or all behind the camera: background image, zero alpha, zero gradients."""
    scene = make_scene(max(n, 1), 2, 19, 14, seed=1)
    scene = {k: (v[:n] if k not in ("viewmats", "Ks") else v) for k, v in scene.items()}
    scene["means"] = scene["means"].clone()
    scene["means"][:, 2] = -10.0
    bg = torch.rand(2, 3)
    r, a, g, meta = render_and_grads(ocl(), scene, 19, 14, backgrounds=bg)
    assert torch.equal(a, torch.zeros_like(a))
    assert torch.allclose(r, bg[:, None, None, :].expand_as(r))
    assert meta["n_pairs"] == 0 and meta["culled"]["depth"] == 2 * n
    for k, v in g.items():
        if k != "backgrounds" and v is not None:
            assert torch.equal(v, torch.zeros_like(v)), k


# ---------------------------------------------------------------------------------------------
# numerical stress: everything finite


def _finite(render, alphas, grads):
    assert torch.isfinite(render).all() and torch.isfinite(alphas).all()
    for k, v in grads.items():
        assert torch.isfinite(v).all(), k


def _stress_scenes():
    W, H = 29, 23
    base = make_scene(60, 1, W, H, seed=21)
    out = {}
    # covariances with condition number 1e8 (eigenvalues 1e-4 .. 1e4 times 1e-4), rotated
    from volsplat_cl.gaussian_math import quat_scale_to_covar
    s = base["scales"].clone()
    s[:, 0], s[:, 1], s[:, 2] = 1e-4, 1e-2 * 1e-0, 1.0
    out["cond1e8"] = dict(base, covars=quat_scale_to_covar(base["quats"], s * 0.1), quats=None,
                          scales=None)
    out["tiny_scales"] = dict(base, scales=torch.full_like(base["scales"], 1e-6))
    big = base["scales"].clone()
    big[:5] = 1e3
    out["huge_scales"] = dict(base, scales=big)
    m = base["means"].clone()
    m[:20, 2] = -4.0 + torch.linspace(-0.5, 0.05, 20)  # straddle the near plane / behind
    out["near_plane"] = dict(base, means=m, scales=base["scales"] * 5)
    o = base["opacities"].clone()
    o[::2] = 0.0
    o[1::2] = 1.0
    out["opacity_0_1"] = dict(base, opacities=o)
    return W, H, out


@needs_opencl
@pytest.mark.parametrize("case", ["cond1e8", "tiny_scales", "huge_scales", "near_plane",
                                  "opacity_0_1"])
def test_stress_finite_and_close(case):
    W, H, scenes = _stress_scenes()
    scene = scenes[case]
    r1, a1, g1, _ = render_and_grads(ocl(), scene, W, H, render_mode="RGB+ED")
    _finite(r1, a1, g1)
    r2, a2, g2, _ = render_and_grads(rasterization_torch, scene, W, H, render_mode="RGB+ED")
    _finite(r2, a2, g2)
    if case != "cond1e8":  # 1e8 conditioning: both round the 2D covariance differently
        assert (a1 - a2).abs().max() <= 1e-4
        assert (r1[..., :3] - r2[..., :3]).abs().max() <= 1e-4


@needs_opencl
def test_stress_1e5_gaussians_on_one_pixel():
    n, W, H = 100_000, 16, 16
    g = torch.Generator().manual_seed(0)
    means = torch.zeros(n, 3)
    means[:, 2] = torch.linspace(1.0, 3.0, n)   # distinct depths on the optical axis
    scales = torch.full((n, 3), 1e-4)
    quats = torch.randn(n, 4, generator=g)
    opac = torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    leaves = [t.requires_grad_(True) for t in (means, quats, scales, opac, colors)]
    K = torch.tensor([[20.0, 0, 8.0], [0, 20.0, 8.0], [0, 0, 1]])[None]
    r, a, meta = rasterization(*leaves, torch.eye(4)[None], K, W, H, backend="opencl")
    (r.sum() + a.sum()).backward()
    _finite(r, a, {i: t.grad for i, t in enumerate(leaves)})
    assert meta["pixels_stopped_early"] >= 1
    # the saturated pixels stop before T <= 1e-4: alpha stays just below 1
    a_max = float(a.detach().max())
    assert 0.99 < a_max <= 1 - 1e-4 + 1e-6
    # every box spans <= 4 x 4 pixels (eps2d blur, sqrt(2 ln 255 * 0.3) < 2 px): without early
    # termination each pair would cost up to 16 evaluations (the one-work-item CPU path walks
    # each box; the GPU-shaped path evaluates whole tiles, so the bound is for the former)
    from volsplat_cl.runtime import get_runtime
    if get_runtime().limits.is_cpu:
        assert meta["gaussian_pixel_evals"] < 0.5 * 16 * meta["n_pairs"]


# ---------------------------------------------------------------------------------------------
# bad inputs


def _args(scene):
    return [scene[k] for k in ("means", "quats", "scales", "opacities", "colors", "viewmats",
                               "Ks")]


@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=needs_opencl)])
@pytest.mark.parametrize("change,match", [
    (lambda a, k: a.__setitem__(0, a[0][:, :2]), "means"),
    (lambda a, k: a.__setitem__(1, a[1][:-1]), "quats"),
    (lambda a, k: a.__setitem__(3, a[3].double()), "opacities"),
    (lambda a, k: a[0].__setitem__((0, 0), math.nan), "means must be finite"),
    (lambda a, k: a.__setitem__(5, a[5][:, :3]), "viewmats"),
    (lambda a, k: k.update(render_mode="RGBD"), "render_mode"),
    (lambda a, k: k.update(tile_size=0), "tile_size"),
    (lambda a, k: k.update(near_plane=2.0, far_plane=1.0), "far_plane"),
    (lambda a, k: k.update(sh_degree=4), "sh_degree"),
    (lambda a, k: k.update(sh_degree=1), "colors"),
    (lambda a, k: k.update(backgrounds=torch.zeros(2, 3)), "backgrounds"),
    (lambda a, k: k.update(covars=torch.zeros(10, 6)), "covars"),
    (lambda a, k: a.__setitem__(1, None), "quats"),
])
def test_value_errors(backend, change, match):
    scene = make_scene(10, 1, 16, 12, seed=0)
    args, kw = _args(scene), {}
    args = [a.clone() for a in args]
    change(args, kw)
    with pytest.raises(ValueError, match=match):
        rasterization(*args, 16, 12, backend=backend, **kw)


def test_value_error_width():
    scene = make_scene(10, 1, 16, 12, seed=0)
    with pytest.raises(ValueError, match="width"):
        rasterization(*_args(scene), 0, 12, backend="torch")
