"""The VolSplat model: stage shapes, gradients through every stage and op, backend parity,
empty grids, bad inputs; and the Gaussians' PLY round trip."""
import math
import warnings

import pytest
import torch

from conftest import load_tool, requires_opencl
from volsplat_cl.model.backbone import Backbone, BackboneConfig
from volsplat_cl.gaussian_math import (quat_scale_to_covar, quat_to_rotmat, rotmat_to_quat,
                                       scale_rot_from_covariance)
from volsplat_cl.model.gaussians import Gaussians
from volsplat_cl.model.geometry import nearest_views, unproject_depth
from volsplat_cl.model.volsplat import VolSplat, VolSplatConfig
from volsplat_cl.runtime import use_backend


def _scene(b=1, v=2, h=32, w=32, seed=0):
    """Cameras on a short baseline looking down +z at a textured scene 2-6 units away."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(b, v, 3, h, w, generator=g)
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    Ks = K.repeat(b, v, 1, 1)
    viewmats = torch.eye(4).repeat(b, v, 1, 1)
    viewmats[..., 0, 3] = -0.15 * torch.arange(v, dtype=torch.float32)
    near, far = torch.full((b,), 1.0), torch.full((b,), 8.0)
    return images, Ks, viewmats, near, far


def _small_model(head="seed18", voxel_size=0.2):
    cfg = VolSplatConfig.preset("cpu-small", head)
    cfg.backbone = BackboneConfig(stem_channels=16, stage_channels=(16, 32), feature_channels=32,
                                  attention_layers=2, attention_heads=2, window_size=4)
    cfg.depth.num_depths = 8
    cfg.depth.cnn_channels = 16
    cfg.depth.cnn_blocks = 1
    cfg.depth.refine_channels = 8
    cfg.lift.channels = 8
    cfg.lift.hidden = 8
    cfg.lift.voxel_size = voxel_size
    cfg.unet_channels = (8, 16)
    cfg.head.hidden = 16
    return VolSplat(cfg)


def test_geometry_helpers():
    _, Ks, viewmats, _, _ = _scene(v=3)
    depth = torch.full((1, 3, 4, 4), 2.0)
    pts = unproject_depth(depth, Ks, viewmats)
    # every point projects back to its own pixel centre in its own view
    cam = torch.einsum("bvij,bvhwj->bvhwi", viewmats[..., :3, :3], pts) + viewmats[..., None, None, :3, 3]
    uv = torch.einsum("bvij,bvhwj->bvhwi", Ks, cam)
    uv = uv[..., :2] / uv[..., 2:]
    ys, xs = torch.meshgrid(torch.arange(4) + 0.5, torch.arange(4) + 0.5, indexing="ij")
    torch.testing.assert_close(uv[0, 1], torch.stack([xs, ys], -1).float(), atol=1e-4, rtol=0)
    nb = nearest_views(viewmats, 2)
    assert nb[0, 0].tolist() == [1, 2] and nb[0, 2].tolist() == [1, 0]
    with pytest.raises(ValueError, match="k must be"):
        nearest_views(viewmats, 3)


def test_backbone_shapes_and_window_locality():
    cfg = BackboneConfig(stem_channels=16, stage_channels=(16, 32), feature_channels=32,
                         attention_layers=2, attention_heads=2, window_size=4)
    net = Backbone(cfg).eval()
    images, _, viewmats, _, _ = _scene(b=2, v=3, h=32, w=48)
    half, mono, fused = net(images, viewmats)
    assert half.shape == (2, 3, 16, 16, 24)
    assert mono.shape == fused.shape == (2, 3, 32, 8, 12)
    # the attention mixes views: changing view 2 changes view 0's fused features but not its mono
    images2 = images.clone()
    images2[:, 2] = torch.rand_like(images2[:, 2])
    _, mono2, fused2 = net(images2, viewmats)
    assert torch.equal(mono2[:, 0], mono[:, 0])
    assert not torch.allclose(fused2[:, 0], fused[:, 0])


def test_quaternion_and_covariance_helpers():
    q = torch.nn.functional.normalize(torch.randn(100, 4, dtype=torch.float64), dim=-1)
    q = torch.where(q[:, :1] < 0, -q, q)
    torch.testing.assert_close(rotmat_to_quat(quat_to_rotmat(q)), q)
    s = torch.rand(100, 3, dtype=torch.float64) + 0.1
    cov = quat_scale_to_covar(q, s)
    s2, q2 = scale_rot_from_covariance(cov)
    torch.testing.assert_close(quat_scale_to_covar(q2, s2), cov)


def test_ply_round_trip(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    n = 50
    g = Gaussians(means=torch.randn(n, 3), opacities=torch.rand(n) * 0.98 + 0.01,
                  sh=torch.randn(n, 9, 3), batch_index=torch.zeros(n, dtype=torch.int64),
                  scales=torch.rand(n, 3) + 0.05,
                  quats=torch.nn.functional.normalize(torch.randn(n, 4), dim=-1))
    path = tmp_path / "scene.ply"
    g.save_ply(str(path))
    # the INRIA layout, as 3DGS viewers read it
    ply = plyfile.PlyData.read(str(path))
    names = [p.name for p in ply["vertex"].properties]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:33] == [f"f_rest_{i}" for i in range(24)]
    assert names[33:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2",
                          "rot_3"]
    back = Gaussians.load_ply(str(path))
    torch.testing.assert_close(back.means, g.means)
    torch.testing.assert_close(back.sh, g.sh)
    torch.testing.assert_close(back.opacities, g.opacities, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(back.covariances(), g.covariances(), rtol=1e-4, atol=1e-6)
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(ValueError, match="bad.ply"):
        Gaussians.load_ply(str(tmp_path / "bad.ply"))


@pytest.mark.parametrize("head", ["seed18", "sh38", "pixel_aligned"])
def test_forward_shapes_and_render(head):
    torch.manual_seed(0)
    model = _small_model(head)
    images, Ks, viewmats, near, far = _scene(b=2)
    g, aux = model(images, Ks, viewmats, near, far, return_aux=True)
    assert aux["depth"].shape == (2, 2, 32, 32)
    assert bool(((aux["depth"] >= 1.0 - 1e-4) & (aux["depth"] <= 8.0 + 1e-3)).all())
    assert g.batch_size == 2 and g.sh.shape[1:] == (9, 3)
    if head == "pixel_aligned":
        assert g.num == 2 * 2 * 32 * 32
    else:
        grid = aux["voxels"]
        assert g.num == grid.num_voxels and g.num < 2 * 2 * 32 * 32
        # every Gaussian stays within its voxel's offset range r = 3 v_s of its anchor (the
        # preset's: the centroid of the voxel's points, itself within half a voxel of the centre)
        assert model.config.head.mean_anchor == "centroid"
        r = model.config.head.offset_range * grid.voxel_size
        assert bool(((g.means - grid.mean_points).abs() <= r / 2 + 1e-5).all())
        assert bool(((grid.mean_points - grid.centers()).abs() <= grid.voxel_size / 2 + 1e-5).all())
    if head == "seed18":
        assert bool((torch.linalg.eigvalsh(g.covars) > 0).all())  # SPD by construction
    imgs, alphas = model.render(g, viewmats, Ks, 32, 32)
    assert imgs.shape == (2, 2, 32, 32, 3) and alphas.shape == (2, 2, 32, 32, 1)
    assert bool(torch.isfinite(imgs).all())


def test_voxel_size_by_input_size():
    """``lift.voxel_size_side`` (0: fixed): the voxel edge is voxel_size * side / short side, so
    a view at twice the pixels gets half the edge (as many pixel footprints per voxel); the
    grid the model builds and the head's units follow it; negative sides are refused."""
    from volsplat_cl.model.lifting import LiftConfig
    assert LiftConfig(voxel_size=0.02).voxel_size_for(256, 256) == 0.02
    cfg = LiftConfig(voxel_size=0.02, voxel_size_side=128)
    assert cfg.voxel_size_for(128, 192) == pytest.approx(0.02)
    assert cfg.voxel_size_for(256, 384) == pytest.approx(0.01)
    assert cfg.voxel_size_for(64, 64) == pytest.approx(0.04)
    with pytest.raises(ValueError, match="voxel_size_side"):
        LiftConfig(voxel_size_side=-1)
    torch.manual_seed(0)
    model = _small_model("sh38", voxel_size=0.2).eval()
    model.config.lift.voxel_size_side = 32
    for size, edge in ((32, 0.2), (64, 0.1)):
        images, Ks, viewmats, near, far = _scene(h=size, w=size)
        with torch.no_grad(), use_backend("torch"):
            g, aux = model(images, Ks, viewmats, near, far, return_aux=True)
        assert aux["voxels"].voxel_size == pytest.approx(edge)
        # the head's offsets stay within r = 3 edges of their anchors at this input size's edge
        r = model.config.head.offset_range * edge
        assert bool(((g.means - aux["voxels"].mean_points).abs() <= r / 2 + 1e-5).all())


def test_voxel_edge_capped_by_pixel_footprints():
    """``lift.voxel_footprints`` c (0: off): the edge is at most c median pixel footprints
    (depth / fx), so a scene seen from close up gets finer voxels and one seen from afar keeps
    the configured edge; the rule is unit-free (a world in units 7 times smaller gets an edge 7
    times smaller); the model builds its grid at that edge; negative c is refused."""
    from volsplat_cl.model.lifting import LiftConfig
    Ks = torch.tensor([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]).repeat(1, 2, 1, 1)
    depth = torch.full((1, 2, 128, 128), 3.0)
    depth[:, 1] = 1.0
    depth[:, 1, :, :64] = 5.0               # a quarter at 1, half at 3, a quarter at 5: median 3
    cfg = LiftConfig(voxel_size=0.02, voxel_size_side=128, voxel_footprints=0.5)
    # footprint 3 / 100 = 0.03; 0.5 of it = 0.015 < 0.02 -> capped
    assert cfg.voxel_size_at(depth, Ks) == pytest.approx(0.015)
    assert cfg.voxel_size_at(depth * 2, Ks) == pytest.approx(0.02)      # 0.03 > 0.02: kept
    assert cfg.voxel_size_at(depth / 7, Ks) == pytest.approx(0.015 / 7)
    # the size rule still applies first: at 256 px the edge is 0.01, below the cap
    big = torch.nn.functional.interpolate(depth, scale_factor=2.0)
    assert cfg.voxel_size_at(big, Ks * torch.tensor([2.0, 2.0, 1.0])[:, None]) == \
        pytest.approx(0.0075)               # footprint 3 / 200, half of it
    off = LiftConfig(voxel_size=0.02, voxel_size_side=128)
    assert off.voxel_size_at(depth / 7, Ks) == 0.02
    with pytest.raises(ValueError, match="voxel_footprints"):
        LiftConfig(voxel_footprints=-0.5)
    torch.manual_seed(0)
    model = _small_model("sh38", voxel_size=10.0).eval()   # 10 units: the cap always binds
    model.config.lift.voxel_footprints = 0.8
    images, Ks, viewmats, near, far = _scene()
    with torch.no_grad(), use_backend("torch"):
        g, aux = model(images, Ks, viewmats, near, far, return_aux=True)
    expected = 0.8 * float((aux["depth"] / Ks[..., 0, 0][..., None, None]).median())
    assert aux["voxels"].voxel_size == pytest.approx(expected)
    # the head's units follow the edge: offsets within r = 3 edges of the centroids
    r = model.config.head.offset_range * expected
    assert bool(((g.means - aux["voxels"].mean_points).abs() <= r / 2 + 1e-5).all())


def test_reconstruct_in_units_takes_a_given_edge_without_the_cap():
    """``reconstruct --voxel-size`` is literal: a given edge (``SceneUnits.voxel_size_given``)
    builds the same Gaussians as a model without the footprint cap at that edge; an edge from
    the data keeps the cap; the model's config is restored either way."""
    from volsplat_cl.inference import reconstruct_in_units
    from volsplat_cl.units import SceneUnits
    torch.manual_seed(0)
    model = _small_model("sh38", voxel_size=0.3).eval()
    images, Ks, viewmats, near, far = _scene()
    args = (images[0], Ks[0], viewmats[0])
    units = dict(scale=1.0, near=1.0, far=8.0, voxel_size=0.3, median_depth=None, source="test")
    with torch.no_grad(), use_backend("torch"):
        plain = reconstruct_in_units(model, *args, SceneUnits(**units))
        model.config.lift.voxel_footprints = 0.2      # well below 0.3 at these depths: binds
        capped = reconstruct_in_units(model, *args, SceneUnits(**units))
        given = reconstruct_in_units(model, *args, SceneUnits(**units, voxel_size_given=True))
    assert model.config.lift.voxel_footprints == 0.2 and model.config.lift.voxel_size == 0.3
    assert capped.num > plain.num                     # finer voxels: more of them
    torch.testing.assert_close(given.means, plain.means, rtol=0, atol=0)


def test_centroid_anchor_places_gaussians_at_the_points_mean_and_reaches_the_depth():
    """``head.mean_anchor="centroid"`` (the preset's): with a zero offset the Gaussian sits at the mean of its
    voxel's unprojected points (recomputed here from the depth), not at the voxel centre, and the
    means' gradient reaches the depth network; an unknown anchor is refused."""
    torch.manual_seed(0)
    model = _small_model("sh38")
    images, Ks, viewmats, near, far = _scene()
    with use_backend("torch"):
        g, aux = model(images, Ks, viewmats, near, far, return_aux=True)
    grid = aux["voxels"]
    points = unproject_depth(aux["depth"].detach(), Ks, viewmats).reshape(-1, 3)
    sums = torch.zeros(grid.num_voxels, 3).index_add_(0, grid.point_to_voxel, points)
    centroids = sums / grid.counts[:, None].float()
    torch.testing.assert_close(grid.mean_points.detach(), centroids, rtol=0, atol=1e-5)
    # the head's last layer starts at ~0 (std 1e-3), so the offsets are ~0: means ~ centroids,
    # while the centroids are up to half a voxel from the centres
    assert float((g.means.detach() - centroids).abs().max()) < 0.01 * grid.voxel_size
    assert float((centroids - grid.centers()).abs().max()) > 0.1 * grid.voxel_size
    g.means.square().sum().backward()
    grads = [p.grad for p in model.depth.refine[-1].parameters()]
    assert all(gr is not None and float(gr.abs().sum()) > 0 for gr in grads)
    model.config.head.mean_anchor = "center"  # the paper's (and stored configs' default)
    with use_backend("torch"):
        g_c = model(images, Ks, viewmats, near, far)
    assert float((g_c.means.detach() - grid.centers()).abs().max()) < 0.01 * grid.voxel_size
    from volsplat_cl.model.heads import HeadConfig
    assert HeadConfig(kind="sh38").mean_anchor == "center"
    with pytest.raises(ValueError, match="mean_anchor must be one of"):
        HeadConfig(kind="sh38", mean_anchor="corner")


@pytest.mark.parametrize("overrides", [
    dict(ncc_resolution="ncc"),
    dict(ncc_resolution="ncc", learned_cost=False),
    dict(ncc_resolution="ncc", learned_cost=False, regressor_features=False),
    dict(second_scale=True),
    dict(vgg_prior=True),
    dict(cost_unet_levels=2)])
def test_depth_variants_shapes_and_gradients(overrides):
    """Regressing at the NCC's stride 2, without the learned cost, without image features in
    the regressor, a second scale with per-pixel candidates (and the NCC prior there too), the
    VGG16 prior beside the others, the cost-volume U-Net: the coarse outputs at the
    regressor's stride, and every depth parameter gets a gradient."""
    torch.manual_seed(0)
    model = _small_model("sh38")
    for k, val in overrides.items():
        setattr(model.config.depth, k, val)
    model.config.depth.__post_init__()
    model = VolSplat(model.config)
    images, Ks, viewmats, near, far = _scene()
    with use_backend("torch"):
        d = model.predict_depth(images, Ks, viewmats, near, far)
    side = 16 if overrides.get("ncc_resolution") == "ncc" else 8  # the NCC's stride 2, or 4
    assert d["coarse_depth"].shape == (1, 2, side, side)
    assert d["coarse_logits"].shape == (1, 2, 8, side, side)
    assert d["candidates"].shape == (1, 2, 8)
    if overrides.get("second_scale"):
        assert model.depth.regressor2.prior_scale is not None  # the NCC prior at stride 2
    (d["depth"].mean() + d["coarse_logits"].square().mean()).backward()
    # (the refinement's and the U-Net's inner layers get none at first: the last layer of
    # each starts at zero)
    for name, p in model.depth.named_parameters():
        inner_unet = name.startswith("regressor.unet.") and not name.startswith(
            "regressor.unet.up.0.")
        if not name.startswith(("refine.0", "refine.2")) and not inner_unet:
            assert p.grad is not None and bool(p.grad.abs().sum() > 0), name


def test_depth_config_refuses_inconsistent_options():
    from volsplat_cl.model.depth import DepthConfig
    for kw, match in ((dict(ncc_resolution="half"), "ncc_resolution must be"),
                      (dict(learned_cost=False), "needs a matching cost"),
                      (dict(ncc_resolution="ncc"), "needs ncc_prior"),
                      (dict(ncc_prior=True, ncc_resolution="ncc", second_scale=True),
                       "second_scale must be False"),
                      (dict(vgg_prior=True, second_scale=True), "vgg_prior is a stride-4"),
                      (dict(ncc_prior=True, vgg_prior=True, ncc_resolution="ncc"),
                       "vgg_prior is a stride-4"),
                      (dict(cost_unet_levels=-1), "cost_unet_levels must be")):
        with pytest.raises(ValueError, match=match):
            DepthConfig(**kw)


def test_adding_the_vgg_prior_to_trained_weights_keeps_the_depth():
    """add_vgg_prior: zero input weights for the VGG cost and a zero scale, so the model with
    the prior on computes the depth of the weights without it (fp32; the convolution's sums
    gain zero terms, a change of summation order at most: 1e-5), and training can move them
    (both get a gradient)."""
    from volsplat_cl.model.depth import add_vgg_prior
    torch.manual_seed(0)
    model = _small_model("sh38")
    images, Ks, viewmats, near, far = _scene()
    with use_backend("torch"), torch.no_grad():
        before = model.predict_depth(images, Ks, viewmats, near, far)
    cfg = model.config
    cfg.depth.vgg_prior = True
    grown = VolSplat(cfg)
    grown.load_state_dict(add_vgg_prior(model.state_dict()))
    with use_backend("torch"):
        after = grown.predict_depth(images, Ks, viewmats, near, far)
        torch.testing.assert_close(after["depth"], before["depth"], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(after["coarse_logits"], before["coarse_logits"], atol=1e-4,
                                   rtol=1e-5)
        after["coarse_logits"].square().mean().backward()
    reg = grown.depth.regressor
    assert bool(reg.vgg_scale.grad.abs() > 0)
    assert bool(reg.inp.weight.grad[:, -8:].abs().sum() > 0)  # the 8 candidates' VGG columns
    with pytest.raises(ValueError, match="already"):
        add_vgg_prior(grown.state_dict())


@pytest.mark.parametrize("side", [64, 36])
def test_cost_unet_starts_as_no_change_and_keeps_odd_sizes(side):
    """The cost-volume U-Net's last projection starts at zero: a model with it computes the
    depth of the same weights without it, exactly (its branch adds zeros); at 36² the stride-4
    maps are 9² and its levels 5² and 3², each brought back to its skip's size. Once its last
    projection is not zero, the depth changes and the inner levels get gradients."""
    torch.manual_seed(0)
    model = _small_model("sh38")
    images, Ks, viewmats, near, far = _scene(h=side, w=side)
    with use_backend("torch"), torch.no_grad():
        before = model.predict_depth(images, Ks, viewmats, near, far)
    cfg = model.config
    cfg.depth.cost_unet_levels = 2
    grown = VolSplat(cfg)
    missing = grown.load_state_dict(model.state_dict(), strict=False).missing_keys
    assert missing and all(".unet." in k for k in missing)
    with use_backend("torch"):
        with torch.no_grad():
            after = grown.predict_depth(images, Ks, viewmats, near, far)
        assert torch.equal(after["depth"], before["depth"])
        up0 = grown.depth.regressor.unet.up[0]
        with torch.no_grad():
            up0.weight.normal_(std=0.1)
        moved = grown.predict_depth(images, Ks, viewmats, near, far)
        moved["coarse_logits"].square().mean().backward()
    assert not torch.equal(moved["depth"], before["depth"])
    inner = grown.depth.regressor.unet.down[-1][0].weight.grad
    assert inner is not None and bool(inner.abs().sum() > 0)


def _param_groups(model):
    return {"backbone": model.backbone.encoder, "attention": model.backbone.transformer,
            "depth": model.depth, "lifting": model.lifter, "unet": model.unet, "head": model.head}


@requires_opencl
def test_gradient_reaches_every_stage_through_opencl_ops():
    torch.manual_seed(0)
    model = _small_model("seed18")
    images, Ks, viewmats, near, far = _scene()
    with use_backend("opencl"):
        g = model(images, Ks, viewmats, near, far)
        pred, _ = model.render(g, viewmats, Ks, 32, 32)
    loss = ((pred - images.permute(0, 1, 3, 4, 2)) ** 2).mean()
    loss.backward()
    for name, module in _param_groups(model).items():
        grads = [p.grad for p in module.parameters()]
        assert all(gr is not None for gr in grads), f"{name}: a parameter got no gradient"
        assert sum(float(gr.abs().sum()) for gr in grads) > 0, f"{name}: all-zero gradient"


@requires_opencl
def test_opencl_and_torch_backends_agree():
    torch.manual_seed(0)
    model = _small_model("seed18").eval()
    images, Ks, viewmats, near, far = _scene()
    results = {}
    for backend in ("opencl", "torch"):
        model.zero_grad()
        with use_backend(backend):
            g = model(images, Ks, viewmats, near, far)
            pred, _ = model.render(g, viewmats, Ks, 32, 32)
        pred.sum().backward()
        results[backend] = (g, pred, [p.grad.clone() for p in model.parameters()])
    (g_cl, p_cl, gr_cl), (g_t, p_t, gr_t) = results["opencl"], results["torch"]
    assert g_cl.num == g_t.num
    # fp32 through ~40 layers and four ops, each agreeing to ~1e-6 relative: the images agree to
    # 1e-4 and each parameter's gradient to 1e-3 of its own scale. Parameters whose true gradient
    # is zero (a bias right before a normalisation) hold only rounding noise on both sides, so
    # the bound also admits 1e-5 of the largest gradient of the model.
    torch.testing.assert_close(g_cl.means, g_t.means, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(p_cl, p_t, rtol=1e-4, atol=1e-4)
    global_scale = max(float(b.abs().max()) for b in gr_t)
    for a, b in zip(gr_cl, gr_t):
        scale = float(b.abs().max())
        assert float((a - b).abs().max()) <= 1e-3 * scale + 1e-5 * global_scale


def test_empty_voxel_grid_gives_zero_gaussians_and_background(monkeypatch):
    # Real inputs always occupy voxels (every pixel lifts to a point), so the lifting stage is
    # made to return an empty grid to exercise the model's handling of it.
    from volsplat_cl.ops.voxel import voxel_scatter_mean
    model = _small_model("seed18")
    images, Ks, viewmats, near, far = _scene()
    empty = voxel_scatter_mean(torch.zeros(0, 3), torch.zeros(0, model.lifter.out_channels), 0.2)
    monkeypatch.setattr(model.lifter, "forward", lambda *a, **k: empty)
    bg = torch.tensor([0.2, 0.4, 0.6]).expand(1, 2, 3)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        g = model(images, Ks, viewmats, near, far)
        imgs, alphas = model.render(g, viewmats, Ks, 32, 32, backgrounds=bg)
    assert g.num == 0
    messages = [str(x.message) for x in w]
    assert any("voxel grid is empty" in m for m in messages)
    assert any("no Gaussians" in m for m in messages)
    torch.testing.assert_close(imgs[0, 1], torch.tensor([0.2, 0.4, 0.6]).expand(32, 32, 3))
    assert float(alphas.abs().max()) == 0.0
    # the depth modes as the rasterizer gives them: the background colours RGB only
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        both, _ = model.render(g, viewmats, Ks, 32, 32, backgrounds=bg, render_mode="RGB+ED")
        depth, _ = model.render(g, viewmats, Ks, 32, 32, render_mode="ED")
    assert both.shape == (1, 2, 32, 32, 4) and depth.shape == (1, 2, 32, 32, 1)
    torch.testing.assert_close(both[0, 1, ..., :3], imgs[0, 1])
    assert float(both[..., 3].abs().max()) == 0.0 and float(depth.abs().max()) == 0.0


def test_bad_inputs():
    model = _small_model("seed18")
    images, Ks, viewmats, near, far = _scene()
    bad = dict(images=images, Ks=Ks, viewmats=viewmats, near=near, far=far)
    cases = []
    cases.append((dict(bad, images=images[:, :1], Ks=Ks[:, :1], viewmats=viewmats[:, :1]), "V >= 2"))
    cases.append((dict(bad, images=torch.rand(1, 2, 3, 30, 32)), "multiples of 4"))
    cases.append((dict(bad, Ks=torch.zeros_like(Ks)), "singular"))
    vm = viewmats.clone()
    vm[0, 1, 0, 3] = float("nan")
    cases.append((dict(bad, viewmats=vm), "viewmats"))
    cases.append((dict(bad, Ks=Ks[:, :1]), "Ks"))
    cases.append((dict(bad, near=far, far=near), "near < far"))
    vm2 = viewmats.clone()
    vm2[0, 0, :3, :3] *= 2
    cases.append((dict(bad, viewmats=vm2), "rigid"))
    for kwargs, msg in cases:
        with pytest.raises(ValueError, match=msg):
            model(**kwargs)


def _grow_tool():
    return load_tool("grow_checkpoint")


def test_grow_checkpoint_tool_vgg_prior(tmp_path, capsys):
    """tools/grow_checkpoint.py --add depth.vgg_prior: a checkpoint in, one with the prior on out, whose weights
    `train --init-from` takes into a model with the prior and whose depth is the original's;
    bad input gives one line and exit status 2."""
    import dataclasses

    from volsplat_cl.train import init_weights
    tool = _grow_tool()
    torch.manual_seed(0)
    model = _small_model("sh38")
    src, dst = tmp_path / "src.pt", tmp_path / "dst.pt"
    torch.save({"model": model.state_dict(), "model_config": dataclasses.asdict(model.config),
                "step": 7}, src)
    assert tool.main([str(src), str(dst), "--add", "depth.vgg_prior"]) == 0
    cfg = model.config
    cfg.depth.vgg_prior = True
    grown = VolSplat(cfg)
    assert init_weights(grown, str(dst)) == []
    images, Ks, viewmats, near, far = _scene()
    with use_backend("torch"), torch.no_grad():
        a = model.predict_depth(images, Ks, viewmats, near, far)["depth"]
        b = grown.predict_depth(images, Ks, viewmats, near, far)["depth"]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    capsys.readouterr()
    assert tool.main([str(dst), str(tmp_path / "again.pt"), "--add", "depth.vgg_prior"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vgg_prior is on already" in err[0]
    torch.save({"weights": {}}, tmp_path / "bad.pt")
    assert tool.main([str(tmp_path / "bad.pt"), str(tmp_path / "x.pt"), "--add",
                      "depth.vgg_prior"]) == 2


@pytest.mark.parametrize("head", ["sh38", "seed18", "pixel_aligned"])
def test_density_inputs_grown_into_trained_weights(head, tmp_path):
    """head.density_inputs grown into trained weights (tools/grow_checkpoint.py): the same
    Gaussians exactly until trained (the new input columns are zero), then the head's first
    layer gets a gradient in them; the inputs say log(V / 2) (and log of each voxel's point
    count), so 2 and 3 views give the head different inputs."""
    import copy
    import dataclasses

    from volsplat_cl.model.heads import density_inputs
    from volsplat_cl.train import init_weights
    torch.manual_seed(0)
    model = _small_model(head)
    src, dst = tmp_path / "src.pt", tmp_path / "dst.pt"
    torch.save({"model": model.state_dict(), "model_config": dataclasses.asdict(model.config)},
               src)
    assert _grow_tool().main([str(src), str(dst), "--add", "head.density_inputs"]) == 0
    cfg = copy.deepcopy(model.config)
    cfg.head.density_inputs = True
    grown = VolSplat(cfg)
    assert init_weights(grown, str(dst)) == []
    images, Ks, viewmats, near, far = _scene(v=3)
    with use_backend("torch"):
        with torch.no_grad():
            a = model(images, Ks, viewmats, near, far)
        b = grown(images, Ks, viewmats, near, far)
        for f in ("means", "opacities", "sh"):
            assert torch.equal(getattr(a, f), getattr(b, f)), f
        (b.means.square().sum() + b.opacities.sum() + b.sh.square().sum()).backward()
    first = grown.head.mlp[0] if grown.head.voxel_aligned else grown.head.net[0]
    extra = 2 if grown.head.voxel_aligned else 1
    assert bool(first.weight.grad[:, -extra:].abs().sum() > 0)
    d2 = density_inputs(2, 3, torch.float32, torch.tensor([1, 2, 8]))
    torch.testing.assert_close(d2, torch.tensor([[0.0, 0.0], [0.0, math.log(2)],
                                                 [0.0, math.log(8)]]))
    assert float(density_inputs(6, 1, torch.float32)[0, 0]) == pytest.approx(math.log(3))
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "again.pt").exists()


def test_view_adjustments_scale_and_composite_the_gaussians():
    """heads.adjust_gaussians: scales (covariances by the square) times the multiplier; an
    opacity power p gives the opacity of p copies composited (for p = 2, o + o(1 - o)); tiny
    opacities keep their relative precision, and the gradient stays finite at o = 1. The
    tuples index by view count, the last entry for more views."""
    from volsplat_cl.model.heads import HeadConfig, adjust_for_views, adjust_gaussians
    o = torch.tensor([0.0, 1e-9, 0.3, 0.9, 1.0], dtype=torch.float64, requires_grad=True)
    fields = dict(opacities=o, scales=torch.ones(5, 3, dtype=torch.float64),
                  covars=torch.eye(3, dtype=torch.float64).expand(5, 3, 3))
    two = adjust_gaussians(fields, 1.5, 2.0)
    torch.testing.assert_close(two["scales"], fields["scales"] * 1.5)
    torch.testing.assert_close(two["covars"], fields["covars"] * 2.25)
    torch.testing.assert_close(two["opacities"][:4], (o + o * (1 - o))[:4].detach(),
                               rtol=1e-12, atol=0)
    assert float(two["opacities"][4].detach()) == pytest.approx(1.0, abs=1e-11)
    adjust_gaussians(fields, 1.0, 0.5)["opacities"].sum().backward()
    assert torch.isfinite(o.grad).all()
    assert adjust_gaussians(fields)["opacities"] is o  # no adjustment, the same tensors
    cfg = HeadConfig(kind="sh38", view_scales=(1.2, 1.0), view_opacities=(1.5, 1.25, 1.0))
    for views, (s, p) in ((2, (1.2, 1.5)), (3, (1.0, 1.25)), (6, (1.0, 1.0))):
        out = adjust_for_views(cfg, fields, views)
        torch.testing.assert_close(out["scales"], fields["scales"] * s)
        torch.testing.assert_close(out["opacities"], adjust_gaussians(fields, 1, p)["opacities"])
    with pytest.raises(ValueError, match="view_opacities must be positive"):
        HeadConfig(kind="sh38", view_opacities=(1.5, -1.0))


def test_colour_residual_weight_blends_the_dc_between_input_and_learned():
    """adjust_gaussians' colour_residual w: the DC becomes sh_input + w (sh_dc - sh_input) (0 the
    input colour alone, 1 as trained), higher SH orders untouched, sh_input always consumed;
    heads with a residual return sh_input, and the model's Gaussians follow the configured
    weight per view count."""
    from volsplat_cl.model.heads import HeadConfig, adjust_for_views, adjust_gaussians
    gen = torch.Generator().manual_seed(5)
    sh = torch.randn(7, 9, 3, generator=gen, dtype=torch.float64)
    base = torch.randn(7, 3, generator=gen, dtype=torch.float64)
    fields = dict(opacities=torch.rand(7, dtype=torch.float64), sh=sh, sh_input=base)
    for w in (0.0, 0.25, 1.0, 1.5):
        out = adjust_gaussians(fields, colour_residual=w)
        assert "sh_input" not in out
        torch.testing.assert_close(out["sh"][:, 0], base + w * (sh[:, 0] - base), rtol=1e-12, atol=0)
        torch.testing.assert_close(out["sh"][:, 1:], sh[:, 1:])
    cfg = HeadConfig(kind="sh38", view_colour_residuals=(0.0, 0.5))
    torch.testing.assert_close(adjust_for_views(cfg, fields, 2)["sh"][:, 0], base)
    torch.testing.assert_close(adjust_for_views(cfg, fields, 6)["sh"][:, 0], 0.5 * (base + sh[:, 0]))
    with pytest.raises(ValueError, match="view_colour_residuals must be numbers >= 0"):
        HeadConfig(kind="sh38", view_colour_residuals=(-0.5,))
    # both heads with a residual: at weight 0 the DC is the input colour exactly
    from volsplat_cl.model.volsplat import VolSplat, VolSplatConfig
    images = torch.rand(1, 2, 3, 32, 32, generator=gen)
    Ks = torch.tensor([[28.8, 0, 16], [0, 28.8, 16], [0, 0, 1.0]]).repeat(1, 2, 1, 1)
    viewmats = torch.eye(4).repeat(1, 2, 1, 1)
    viewmats[0, 1, 0, 3] = -0.1
    near, far = torch.tensor([0.5]), torch.tensor([10.0])
    for head in ("sh38", "pixel_aligned"):
        mcfg = VolSplatConfig.preset("cpu-small", head)
        mcfg.lift.voxel_size = 0.25
        mcfg.head.view_colour_residuals = (0.0,)
        torch.manual_seed(0)
        model = VolSplat(mcfg).eval()
        with torch.no_grad():
            torch.nn.init.normal_(model.head.mlp[-1].weight if head == "sh38" else model.head.net[-1].weight)
            g, aux = model(images, Ks, viewmats, near, far, return_aux=True)
        torch.testing.assert_close(g.sh[:, 0], aux["head_fields"]["sh_input"])
        assert float((aux["head_fields"]["sh"][:, 0] - g.sh[:, 0]).abs().max()) > 1e-2
