"""Training: overfitting one scene lowers the loss, resume continues exactly, flips are
consistent, and 2-process DDP averages gradients as one process on the union batch does."""
import dataclasses
import math
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from volsplat_cl.config import apply_overrides
from volsplat_cl.data import packaged_test_split, read_raw_chunk, write_index, write_re10k_chunk
from volsplat_cl.model.geometry import unproject_depth
from volsplat_cl.model.volsplat import VolSplatConfig
from volsplat_cl.train import (CONSISTENCY_BAND, StepExamples, TrainConfig, _collate, _RankSlots,
                               build_model, candidate_cross_entropy, check_config, compute_loss,
                               flip_views, multiview_depth_consistency, photometric_jitter,
                               render_targets, train)

from conftest import load_tool


def _tiny(**overrides) -> TrainConfig:
    """32x32 images, short context gaps, no LPIPS (its weights are a separate download)."""
    values = dict(image_size=(32, 32), lpips_weight=0.0, progress=False, min_gap=2, max_gap=4,
                  near=0.5, far=10.0, voxel_size=0.25)
    values.update(overrides)
    return TrainConfig(**values)


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory):
    """A dataset directory holding the first scene of the packaged split only."""
    root = tmp_path_factory.mktemp("one_scene")
    src = packaged_test_split()
    raw = read_raw_chunk(sorted(src.glob("*.torch"))[0])[0]
    write_re10k_chunk(root / "000000.torch", [raw])
    write_index(root, {"000000.torch": [str(raw["key"])]})
    return str(root)


def test_overfit_one_scene_lowers_loss(one_scene, tmp_path):
    # One fixed example, lr 1e-3. Measured here the MSE falls ~3x (0.0079 -> 0.0028) once the
    # depth locks in, which took 8 steps in one run and longer in another (the voxel set jumps
    # as the depth moves), so the run is 30 steps and the bound a 40% drop of the means.
    # Without the NCC prior: at 32x32 its 7x7 patches at stride 2 span half the image, and the
    # prior moves the depth (and the voxel set) for longer than 30 steps.
    cfg = _tiny(data=one_scene, out=str(tmp_path), steps=30, lr=1e-3, checkpoint_every=1000,
                flip=False, seed=1, overfit=True, voxel_size=0.1,
                model_overrides="depth.ncc_prior=false")
    hist = train(cfg)
    first = sum(h["mse"] for h in hist[:3]) / 3
    last = sum(h["mse"] for h in hist[-5:]) / 5
    assert last < 0.6 * first, (first, last)
    assert os.path.exists(os.path.join(tmp_path, "checkpoint.pt"))  # written at the last step


def test_resume_continues_exactly(one_scene, tmp_path):
    base = _tiny(data=one_scene, steps=4, checkpoint_every=2, seed=3)
    full = train(dataclasses.replace(base, out=str(tmp_path / "full")))
    # the log records the speed of every step
    assert all(h["sec_per_step"] > 0 and h["images_per_sec"] > 0 for h in full)
    part = dataclasses.replace(base, out=str(tmp_path / "part"))
    train(part, stop_at=2)  # interrupted right after the step-2 checkpoint
    resumed = train(part, resume=True)
    assert [h["step"] for h in resumed] == [3, 4]
    for a, b in zip(full[2:], resumed):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6, abs=1e-9)


def test_flip_keeps_geometry_consistent():
    """A mirrored image pair with mirrored cameras: pixels that match across views still match."""
    ds = StepExamples(_tiny(data=str(packaged_test_split()), depth_weight=1.0, flip=False))
    views = ds[0]["context"]
    flipped = flip_views(views)
    assert bool((torch.linalg.det(flipped["viewmats"][:, :3, :3]) > 0.999).all())
    for v in (views, flipped):
        pts = unproject_depth(v["depths"], v["Ks"], v["viewmats"])  # [V, H, W, 3]
        cam = torch.einsum("ij,hwj->hwi", v["viewmats"][1, :3, :3], pts[0]) + v["viewmats"][1, :3, 3]
        uv = torch.einsum("ij,hwj->hwi", v["Ks"][1], cam)
        v["uv01"] = uv[..., :2] / uv[..., 2:]
    w = views["images"].shape[-1]
    # view 0's pixel (i, W-1-j) in the flipped pair lands at x' = W - x of the original landing
    mirrored = flipped["uv01"].flip(1)
    ok = views["depths"][0] > 0
    torch.testing.assert_close(mirrored[..., 0][ok], (w - views["uv01"][..., 0])[ok], atol=2e-3,
                               rtol=0)
    torch.testing.assert_close(mirrored[..., 1][ok], views["uv01"][..., 1][ok], atol=2e-3, rtol=0)


def _plane_pair(dtype=torch.float64):
    """Two cameras 0.2 apart sideways, both facing the plane z = 3: both true depths are 3."""
    k = torch.tensor([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]], dtype=dtype)
    mats = torch.eye(4, dtype=dtype).repeat(2, 1, 1)
    mats[1, 0, 3] = -0.2  # world-to-camera: camera 1 sits at x = +0.2
    return torch.full((1, 2, 32, 32), 3.0, dtype=dtype), k.repeat(1, 2, 1, 1), mats[None]


def test_depth_consistency_is_zero_when_views_agree_and_the_log_ratio_when_not():
    depth, ks, mats = _plane_pair()
    # agreeing views: every pair lands on a constant map, so bilinear reads are exact
    assert float(multiview_depth_consistency(depth, ks, mats)) < 1e-12
    # view 0 10 % too far: z_01 = 3.3 against 3, and z_10 = 3 against 3.3 (a sideways baseline
    # keeps z): every counted pixel contributes log 1.1, in both directions
    scaled = depth.clone()
    scaled[:, 0] *= 1.1
    torch.testing.assert_close(multiview_depth_consistency(scaled, ks, mats),
                               torch.tensor(math.log(1.1), dtype=torch.float64), rtol=1e-9, atol=0)
    # beyond the band (an occlusion, or a gross error) nothing counts: no gradient either
    far = depth.clone().requires_grad_(True)
    far_scaled = far * torch.tensor([CONSISTENCY_BAND * 1.05, 1.0], dtype=torch.float64)[:, None, None]
    loss = multiview_depth_consistency(far_scaled, ks, mats)
    loss.backward()
    assert float(loss.detach()) == 0.0 and float(far.grad.abs().sum()) == 0.0


def test_depth_consistency_gradient_pulls_the_views_together():
    """A step against the gradient lowers the loss and moves view 0's too-far depth nearer and
    view 1's farther; the rooms' true depth scores far below a 5 % disagreement."""
    depth, ks, mats = _plane_pair()
    d = depth.clone()
    d[:, 0] *= 1.05
    d.requires_grad_(True)
    loss = multiview_depth_consistency(d, ks, mats)
    loss.backward()
    assert float(d.grad[:, 0].sum()) > 0 > float(d.grad[:, 1].sum())
    with torch.no_grad():
        assert float(multiview_depth_consistency(d - 0.05 * d.grad / d.grad.abs().max(), ks, mats)) < float(loss.detach())
    views = StepExamples(_tiny(data=str(packaged_test_split()), depth_weight=1.0, flip=False))[0]["context"]
    true = multiview_depth_consistency(views["depths"][None], views["Ks"][None], views["viewmats"][None])
    off = views["depths"].clone()
    off[0] *= 1.05
    wrong = multiview_depth_consistency(off[None], views["Ks"][None], views["viewmats"][None])
    # true depth: the bilinear reads across depth edges only (measured 0.004 at 32x32)
    assert float(true) < 0.5 * float(wrong), (float(true), float(wrong))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _grads(cfg: TrainConfig, rank: int, world: int):
    torch.manual_seed(cfg.seed)
    model = build_model(cfg)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model)
    ds = StepExamples(cfg)
    examples = list(_RankSlots(0, 1, cfg.batch_size, rank, world))
    batch = _collate([ds[e] for e in examples])
    pred, _, aux = render_targets(model, batch)
    loss, _ = compute_loss(cfg, pred, batch, aux)
    loss.backward()
    return [p.grad.clone() for p in model.parameters()]


def _ddp_worker(rank, world, port, cfg, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    try:
        grads = _grads(cfg, rank, world)
        if rank == 0:
            torch.save(grads, out)
    finally:
        torch.distributed.destroy_process_group()


def test_ddp_two_processes_average_gradients(tmp_path):
    cfg = _tiny(data=str(packaged_test_split()), batch_size=1, seed=5, flip=True)
    out = str(tmp_path / "ddp_grads.pt")
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg, out), nprocs=2, join=True)
    ddp = torch.load(out)
    single = _grads(dataclasses.replace(cfg, batch_size=2), 0, 1)
    assert len(ddp) == len(single)
    scale = max(float(g.abs().max()) for g in single)
    for a, b in zip(ddp, single):
        # the same sums in another order (all-reduce) and per-scene rendering: fp32 rounding only
        assert float((a - b).abs().max()) <= 1e-4 * scale


def test_context_view_count_is_drawn_per_example_and_reproducible(one_scene):
    ds = StepExamples(_tiny(data=one_scene, context_views=2, context_views_max=4, min_gap=4,
                            max_gap=8))
    counts = [len(ds[e]["context"]["index"]) for e in range(24)]
    assert set(counts) == {2, 3, 4}
    again = StepExamples(_tiny(data=one_scene, context_views=2, context_views_max=4, min_gap=4,
                               max_gap=8))
    for e in (0, 5, 11):
        assert torch.equal(ds[e]["context"]["index"], again[e]["context"]["index"])
        assert torch.equal(ds[e]["context"]["images"], again[e]["context"]["images"])


def test_near_far_jitter_scales_within_bounds_and_keeps_the_examples(one_scene):
    plain = StepExamples(_tiny(data=one_scene, photometric_aug=True))
    jit = StepExamples(_tiny(data=one_scene, photometric_aug=True, near_far_jitter=2.0))
    val = StepExamples(_tiny(data=one_scene, near_far_jitter=2.0), stage="val")
    scales = []
    for e in range(32):
        a, b = plain[e], jit[e]
        # drawn after everything else: the same views, images and poses as without it
        assert torch.equal(a["context"]["images"], b["context"]["images"])
        assert torch.equal(a["target"]["index"], b["target"]["index"])
        near, far = b["context"]["near"], b["context"]["far"]
        assert bool((near == near[0]).all() and (far == far[0]).all())  # one range per example
        assert torch.equal(b["target"]["near"][:1], near[:1])
        scales.append((float(near[0]) / 0.5, float(far[0]) / 10.0))
        assert float(val[e]["context"]["near"][0]) == 0.5  # validation keeps the fixed range
    s = torch.tensor(scales).log2()
    assert bool((s.abs() <= 1 + 1e-6).all())
    # log-uniform in [-1, 1]: 32 draws span most of it, and near and far move independently
    assert float(s.min()) < -0.5 and float(s.max()) > 0.5
    assert abs(float(torch.corrcoef(s.T)[0, 1])) < 0.6


def test_near_far_jitter_that_could_cross_near_and_far_is_refused(one_scene):
    with pytest.raises(ValueError, match="--near-far-jitter"):
        check_config(_tiny(data=one_scene, near=1.0, far=4.0, near_far_jitter=2.5))
    with pytest.raises(ValueError, match="--near-far-jitter"):
        check_config(_tiny(data=one_scene, near_far_jitter=0.5))


def test_photometric_jitter_is_bounded_per_view_and_reproducible():
    g = torch.Generator().manual_seed(0)
    images = 0.1 + 0.8 * torch.rand(6, 3, 16, 16, generator=g)
    a = photometric_jitter(images, torch.Generator().manual_seed(5))
    b = photometric_jitter(images, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.shape == images.shape
    assert float(a.min()) >= 0 and float(a.max()) <= 1
    # each view its own exposure: the mean brightness ratios differ between views, within the
    # gain (0.7-1.3), white balance (±8%) and gamma (0.8-1.25) ranges
    ratio = a.mean((1, 2, 3)) / images.mean((1, 2, 3))
    assert float(ratio.std()) > 0.01
    assert bool(((ratio > 0.4) & (ratio < 1.8)).all())


def test_depth_stage_then_full_stage_from_its_weights(one_scene, tmp_path):
    depth_cfg = _tiny(data=one_scene, out=str(tmp_path / "depth"), steps=3, stage="depth",
                      eval_every=3, eval_examples=1, photometric_aug=True)
    hist = train(depth_cfg)
    assert [h["step"] for h in hist] == [1, 2, 3]
    assert all(h["gaussians"] == 0 and h["depth"] > 0 for h in hist)
    assert 0 < hist[-1]["val_abs_rel"] < 10
    full_cfg = _tiny(data=one_scene, out=str(tmp_path / "full"), steps=1, head="pixel_aligned",
                     init_from=str(tmp_path / "depth" / "checkpoint.pt"), lr=1e-12)
    model = build_model(full_cfg)
    from volsplat_cl.train import init_weights
    left = init_weights(model, full_cfg.init_from)
    depth_state = torch.load(tmp_path / "depth" / "checkpoint.pt", weights_only=False)["model"]
    assert torch.equal(model.state_dict()["depth.regressor.out.weight"],
                       depth_state["depth.regressor.out.weight"])
    assert left and all(not k.startswith(("backbone.", "depth.")) for k in left)
    with pytest.raises(ValueError, match="stage"):
        train(_tiny(data=one_scene, out=str(tmp_path / "x"), steps=1, stage="gaussians"))


def test_model_overrides_set_typed_nested_fields():
    cfg = VolSplatConfig.preset("cpu-small", "sh38")
    apply_overrides(cfg, "depth.ncc_prior=false, depth.num_depths=48,lift.voxel_size=0.08")
    assert cfg.depth.ncc_prior is False and cfg.depth.num_depths == 48
    assert cfg.lift.voxel_size == 0.08
    for bad, match in (("depth.nope=1", "no field"), ("depth.num_depths=many", "takes a int"),
                       ("depth.ncc_prior=maybe", "true or false"), ("depth", "field=value")):
        with pytest.raises(ValueError, match=match):
            apply_overrides(cfg, bad)
    # tuples: colon-separated, the empty value for none; the head refuses non-positive scales
    apply_overrides(cfg, "head.view_scales=1.3:1.1:1")
    assert cfg.head.view_scales == (1.3, 1.1, 1.0)
    apply_overrides(cfg, "head.view_scales=")
    assert cfg.head.view_scales == ()
    with pytest.raises(ValueError, match="floats separated by ':'"):
        apply_overrides(cfg, "head.view_scales=big")
    with pytest.raises(ValueError, match="view_scales must be positive"):
        apply_overrides(cfg, "head.view_scales=1.2:0")
    # a combination the depth config refuses is refused as an override too
    with pytest.raises(ValueError, match="needs ncc_prior"):
        apply_overrides(VolSplatConfig.preset("cpu-small", "sh38"),
                        "depth.ncc_prior=false,depth.ncc_resolution=ncc")


def test_candidate_cross_entropy_targets_the_two_nearest_candidates():
    """Against a hand-computed case: one cell whose ground truth sits 30% of the way from
    candidate 1 to 2 (in inverse depth); a cell with no ground truth is left out."""
    depths = torch.tensor([8.0, 4.0, 2.0, 1.0])  # inverse 0.125, 0.25, 0.5, 1.0
    inv_gt = 0.25 + 0.3 * (0.5 - 0.25)
    gt = torch.zeros(1, 1, 2, 4)
    gt[..., :2] = 1.0 / inv_gt  # cell 0 (2x2 pixels) known, cell 1 unknown
    logits = torch.randn(1, 1, 4, 1, 2, dtype=torch.float64, requires_grad=True)
    ce = candidate_cross_entropy(logits, depths.view(1, 1, 4).double(), gt.double())
    logp = torch.log_softmax(logits[0, 0, :, 0, 0], 0)
    expected = -(0.7 * logp[1] + 0.3 * logp[2])
    assert torch.allclose(ce, expected, atol=1e-12)
    # the order of the candidates does not matter
    flipped = candidate_cross_entropy(logits.flip(2), depths.flip(0).view(1, 1, 4).double(),
                                      gt.double())
    assert torch.allclose(flipped, expected, atol=1e-12)
    # unlike the soft-argmax, its gradient does not vanish on a softmax saturated on a wrong
    # candidate: that is what it is there for
    saturated = torch.tensor([0.0, 0.0, 0.0, 60.0], dtype=torch.float64).view(1, 1, 4, 1, 1)
    saturated = saturated.expand(1, 1, 4, 1, 2).clone().requires_grad_(True)
    candidate_cross_entropy(saturated, depths.view(1, 1, 4).double(), gt.double()).backward()
    assert saturated.grad[0, 0, :, 0, 0].abs().max() > 0.5
    assert saturated.grad[0, 0, :, 0, 1].abs().max() == 0  # the unknown cell


def test_calibrate_view_scales_tool(one_scene, tmp_path, capsys):
    """tools/calibrate_view_scales.py on a short run's checkpoint: per view count the multiplier,
    opacity power and colour residual weight the descent ends at, the loss of every triple tried
    recorded (the chosen one is the least of them, and its grid neighbours along each axis were
    tried), the override printed last; that override set on the model scales its Gaussians,
    raises its opacities and weighs its DC residual by the entries for its view count; bad
    arguments give one line and status 2."""
    import json

    from volsplat_cl.inference import load_model
    tool = load_tool("calibrate_view_scales")
    cfg = _tiny(data=one_scene, out=str(tmp_path / "run"), head="sh38", steps=2, lr=1e-3,
                checkpoint_every=2, seed=3, context_views=2, context_views_max=3)
    train(cfg)
    ck = str(tmp_path / "run" / "checkpoint.pt")
    out = tmp_path / "cal"
    assert tool.main([ck, "--data", one_scene, "--out", str(out), "--views", "2", "3",
                      "--examples", "2", "--factors", "0.5:2:0.5", "--powers", "0.5:1.5:0.5",
                      "--residuals", "0:1:0.5", "--rounds", "12"]) == 0  # settled by then
    override = capsys.readouterr().out.strip().splitlines()[-1]
    rec = json.loads((out / "calibration.json").read_text())
    assert rec["factors"] == [0.5, 1.0, 1.5, 2.0] and rec["powers"] == [0.5, 1.0, 1.5]
    assert rec["residuals"] == [0.0, 0.5, 1.0] and rec["views"] == [2, 3]
    for v, f, p, r in zip(("2", "3"), rec["view_scales"], rec["view_opacities"],
                          rec["view_colour_residuals"]):
        losses = rec["loss"][v]
        assert losses[f"{f:g}:{p:g}:{r:g}"] == min(losses.values())
        fs, ps, rs = rec["factors"], rec["powers"], rec["residuals"]
        for g, x, key in ((fs, f, lambda y: f"{y:g}:{p:g}:{r:g}"),
                          (ps, p, lambda y: f"{f:g}:{y:g}:{r:g}"),
                          (rs, r, lambda y: f"{f:g}:{p:g}:{y:g}")):
            i = g.index(x)
            assert all(key(g[j]) in losses for j in (i - 1, i + 1) if 0 <= j < len(g))
    assert override == rec["override"] and override.startswith("head.view_scales=")
    assert ",head.view_opacities=" in override and ",head.view_colour_residuals=" in override
    plain = load_model(ck, tool._IDENTITY).model
    scaled = load_model(ck, override).model
    images, Ks, viewmats = (torch.rand(1, 3, 3, 32, 32), torch.tensor(
        [[[28.8, 0, 16], [0, 28.8, 16], [0, 0, 1.0]]]).repeat(1, 3, 1, 1), torch.eye(4).repeat(1, 3, 1, 1))
    viewmats[..., 0, 3] = -0.1 * torch.arange(3, dtype=torch.float32)
    near, far = torch.tensor([0.5]), torch.tensor([10.0])
    with torch.no_grad():
        a = plain(images, Ks, viewmats, near, far)
        b = scaled(images, Ks, viewmats, near, far)
    torch.testing.assert_close(b.scales, a.scales * rec["view_scales"][1])  # V = 3
    p3 = rec["view_opacities"][1]
    torch.testing.assert_close(b.opacities, 1 - (1 - a.opacities) ** p3)
    torch.testing.assert_close(b.means, a.means)
    # the DC: the input colour's plus the weight times the residual, the residual read from a
    # model whose weight is 0 (the input colour alone); higher SH orders untouched
    base = load_model(ck, tool._IDENTITY.replace("residuals=", "residuals=0")).model
    with torch.no_grad():
        c = base(images, Ks, viewmats, near, far)
    r3 = rec["view_colour_residuals"][1]
    torch.testing.assert_close(b.sh[:, 0], c.sh[:, 0] + r3 * (a.sh[:, 0] - c.sh[:, 0]))
    torch.testing.assert_close(b.sh[:, 1:], a.sh[:, 1:])
    for bad in (["--factors", "2:1:0.5"], ["--powers", "none"], ["--views", "2", "4"],
                ["--examples", "0"], ["--rounds", "0"], ["--residuals=-0.5:1:0.5"],
                ["--powers", "0:1:0.5"]):
        capsys.readouterr()
        assert tool.main([ck, "--data", one_scene, "--out", str(out)] + bad) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_depth_max_span_keeps_the_depth_loss_to_narrow_examples(one_scene):
    """--depth-max-span S: the depth loss of a batch whose first example's cameras span 0.1 m and
    second's 2 m equals the loss with the second's depth unknown when 0.1 < S <= 2, the full
    loss when S > 2 or 0 (off), and nothing when S <= 0.1; the renders' part is unchanged."""
    from volsplat_cl.train import depth_loss
    torch.manual_seed(0)
    b, v, d, h, w, H, W = 2, 2, 8, 4, 4, 8, 8
    viewmats = torch.eye(4).repeat(b, v, 1, 1)
    viewmats[0, 1, 0, 3] = -0.1             # identity rotations: centres are -t
    viewmats[1, 1, 0, 3] = -2.0
    gt = torch.rand(b, v, H, W) * 4 + 1
    aux = {"depth": torch.rand(b, v, H, W) * 4 + 1, "coarse_logits": torch.randn(b, v, d, h, w),
           "candidates": (1.0 / torch.linspace(1 / 0.5, 1 / 10, d)).expand(b, v, d)}
    batch = {"context": {"depths": gt, "viewmats": viewmats},
             "target": {"images": torch.rand(b, 1, 3, H, W)}}
    pred = torch.rand(b, 1, H, W, 3)
    base = _tiny(depth_weight=0.5)
    full = depth_loss(base, aux, gt)[0]
    narrow_only = depth_loss(base, aux, gt * torch.tensor([1.0, 0.0])[:, None, None, None])[0]
    assert not torch.isclose(full, narrow_only)
    for span, want in ((0.0, full), (3.0, full), (1.0, narrow_only), (0.05, torch.tensor(0.0))):
        loss, parts = compute_loss(dataclasses.replace(base, depth_max_span=span), pred, batch, aux)
        assert parts["depth"] == pytest.approx(float(want), rel=1e-6, abs=1e-12)
        assert float(loss) == pytest.approx(float(parts["mse"] + 0.5 * parts["depth"]), rel=1e-6)
    with pytest.raises(ValueError, match="--depth-max-span"):
        check_config(_tiny(data=one_scene, depth_max_span=-1.0))
