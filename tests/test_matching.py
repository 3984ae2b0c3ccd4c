"""The no-learning matching cost (normalised patches, NCC plane sweep) and the stereo depth
evaluation built on it, on a textured fronto-parallel plane whose depth is known exactly."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from volsplat_cl.metrics import depth_metrics
from volsplat_cl.model.matching import (ncc_cost_volume, normalized_patches, vgg_cost_volume,
                                        vgg_features)
from volsplat_cl.model.geometry import nearest_views
from volsplat_cl.ops.cost_volume import inverse_depth_candidates
from volsplat_cl.runtime import opencl_available, use_backend
from volsplat_cl.stereo_eval import load_middlebury, patch_matcher_depth, read_pfm, resize_pair

BACKENDS = ["torch"] + (["opencl"] if opencl_available() else [])


def _texture(h, w, seed=0):
    """Smooth random texture in [0.1, 0.9] (no flat patches, no clipping under gain 1.1)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 3, h // 4 + 1, w // 4 + 1, generator=g)
    x = torch.nn.functional.interpolate(x, size=(h, w), mode="bicubic", align_corners=False)
    x = x + 0.3 * torch.rand(1, 3, h, w, generator=g)
    x = (x - x.min()) / (x.max() - x.min())
    return (0.1 + 0.8 * x)[0]


def test_patches_are_normalised_and_invariant_to_gain_and_offset():
    img = _texture(32, 40)[None]
    d = normalized_patches(img, 5, 1)
    assert d.shape == (1, 25, 32, 40)
    assert torch.allclose(d.mean(1), torch.zeros(1, 32, 40), atol=1e-6)
    assert torch.allclose(d.norm(dim=1), torch.ones(1, 32, 40), atol=1e-5)
    # gain 0.8 and offset +0.05 on the grey values: NCC descriptors do not change (float32
    # round-off of values near 1 only)
    d2 = normalized_patches(img * 0.8 + 0.05, 5, 1)
    assert (d2 - d).abs().max() < 1e-4
    # a flat image has no descriptor at all (it must match nothing, not everything)
    flat = normalized_patches(torch.full((1, 3, 16, 16), 0.5), 5, 1)
    assert flat.abs().max() == 0
    with pytest.raises(ValueError, match="odd"):
        normalized_patches(img, 4, 1)


def _plane_pair(h=64, w=96, disparity=4, f=80.0, baseline=0.1):
    """Left/right views of a textured plane parallel to the image: x_right = x_left - d."""
    tex = _texture(h, w + disparity, seed=3)
    left, right = tex[:, :, :w], tex[:, :, disparity:disparity + w]
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return left, right, K, f * baseline / disparity, baseline


@pytest.mark.parametrize("backend", BACKENDS)
def test_ncc_cost_volume_peaks_at_the_true_depth(backend):
    left, right, K, depth, baseline = _plane_pair()
    images = torch.stack([left, right])[None]
    Ks = K.repeat(1, 2, 1, 1)
    viewmats = torch.eye(4).repeat(1, 2, 1, 1)
    viewmats[0, 1, 0, 3] = -baseline
    src = nearest_views(viewmats, 1)
    depths = inverse_depth_candidates(torch.tensor([0.5]), torch.tensor([10.0]), 128).repeat(2, 1)
    with use_backend(backend):
        cost = ncc_cost_volume(images, src, Ks, viewmats, depths, 7, 2)
    assert cost.shape == (2, 128, 32, 48)
    assert float(cost.max()) <= 1.0 + 1e-4 and float(cost.min()) >= -1.0 - 1e-4
    # Interior of the left view (its source sees it): the best candidate is the nearest one
    # to the plane's depth (candidates are 0.015 apart in inverse depth: <= 1.6% off at 2 m).
    inner = cost[0, :, 4:-4, 6:-8]  # the 7x7 patch of the match stays off the padded border
    best = depths[0][inner.argmax(0)]
    nearest = depths[0][(1 / depths[0] - 1 / depth).abs().argmin()]
    assert bool((best == nearest).float().mean() > 0.99)
    assert float(inner.max(0).values.min()) > 0.98  # a perfect match up to resampling: NCC 1


def test_vgg_features_are_unit_vectors_at_stride_4():
    images = torch.stack([_texture(64, 96, seed=s) for s in (1, 2)])
    f = vgg_features(images)
    assert f.shape == (2, 256, 16, 24)
    norms = f.square().sum(1).sqrt()
    torch.testing.assert_close(norms, torch.ones_like(norms), atol=1e-5, rtol=0)
    assert not f.requires_grad


def test_vgg_features_in_bf16_match_fp32():
    """bfloat16 keeps 8 mantissa bits (0.4 % per value). On these textures every pixel's
    feature direction stays within a cosine of 0.998 of fp32's (0.99993 seen). Weak features
    move more after normalisation: on the motorcycle photograph the mean cosine is 0.9996, 0.1 %
    of the pixels fall below 0.99 (all among the weakest 15 % by norm), and the model's depth
    is the same to three digits (README, the VGG prior's precision)."""
    images = torch.stack([_texture(64, 96, seed=s) for s in (1, 2)])
    f32, f16 = vgg_features(images), vgg_features(images, bf16=True)
    assert f16.dtype == torch.float32 and f16.shape == f32.shape
    cos = (f32 * f16).sum(1)
    assert float(cos.min()) > 0.998 and float(cos.mean()) > 0.9995
    assert not torch.equal(f32, f16)  # it did run in bf16


def test_vgg_precision_choice():
    from volsplat_cl.model.depth import DepthConfig, vgg_in_bf16
    from volsplat_cl.model.matching import cpu_multiplies_bf16

    x32, x64 = torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8, dtype=torch.float64)
    pick = lambda precision, x: vgg_in_bf16(DepthConfig(vgg_prior=True, vgg_precision=precision), x)
    assert not pick("fp32", x32) and pick("bf16", x32)
    assert pick("auto", x32) == cpu_multiplies_bf16() and not pick("auto", x64)
    with pytest.raises(ValueError, match="vgg_precision must be"):
        DepthConfig(vgg_prior=True, vgg_precision="fp16")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stride, steps", [(1, 2), (2, 4)])
def test_vgg_cost_volume_peaks_near_the_true_depth(backend, stride, steps):
    """ImageNet features of a textured plane, correlated per candidate: cosines in [-1, 1], and
    in the interior the best candidate is within two steps (0.03 in inverse depth) of the
    plane's depth: stride-4 features of the 128x192 pair resolve a quarter of the NCC's pixels.
    From the image at stride 2 the features are at stride 8 (a disparity of 8 px is one of
    their pixels), swept there and upsampled to stride 4: within four steps, half the
    resolution."""
    left, right, K, depth, baseline = _plane_pair(128, 192, disparity=8, f=160.0)
    images = torch.stack([left, right])[None]
    viewmats = torch.eye(4).repeat(1, 2, 1, 1)
    viewmats[0, 1, 0, 3] = -baseline
    depths = inverse_depth_candidates(torch.tensor([0.5]), torch.tensor([10.0]), 128).repeat(2, 1)
    with use_backend(backend):
        cost = vgg_cost_volume(images, nearest_views(viewmats, 1), K.repeat(1, 2, 1, 1),
                               viewmats, depths, (32, 48), stride)
    assert cost.shape == (2, 128, 32, 48)
    assert float(cost.max()) <= 1.0 + 1e-4 and float(cost.min()) >= -1.0 - 1e-4
    inner = cost[0, :, 4:-4, 6:-8]  # the NCC test's interior, at stride 4
    off = (inner.argmax(0) - (1 / depths[0] - 1 / depth).abs().argmin()).abs()
    assert bool((off <= steps).float().mean() > 0.9)


def test_ncc_stride_by_input_size():
    from volsplat_cl.model.depth import DepthConfig, ncc_stride_for

    auto = DepthConfig(ncc_prior=True, ncc_stride=0)  # ncc_min_side 128
    # the coarsest of 1, 2, 4 leaving the short side >= 128, with both edges of each step
    expected = {(64, 64): 1, (128, 128): 1, (128, 192): 1, (255, 400): 1, (256, 256): 2,
                (384, 256): 2, (511, 600): 2, (512, 512): 4, (1024, 2048): 4}
    assert {size: ncc_stride_for(auto, *size) for size in expected} == expected
    assert ncc_stride_for(DepthConfig(ncc_prior=True, ncc_min_side=32, ncc_stride=0), 64, 64) == 2
    assert ncc_stride_for(DepthConfig(ncc_prior=True, ncc_stride=2), 1024, 1024) == 2
    for bad in (dict(ncc_stride=-1), dict(ncc_stride=0, ncc_min_side=0)):
        with pytest.raises(ValueError, match="ncc_stride must be"):
            DepthConfig(ncc_prior=True, **bad)


def test_vgg_stride_by_input_size():
    from volsplat_cl.model.depth import DepthConfig, vgg_stride_for

    auto = DepthConfig(vgg_prior=True, vgg_stride=0)  # vgg_min_side 128
    expected = {(64, 64): 1, (128, 128): 1, (128, 192): 1, (255, 400): 1, (256, 256): 2,
                (256, 384): 2, (512, 512): 2, (1024, 2048): 2}
    assert {size: vgg_stride_for(auto, *size) for size in expected} == expected
    assert vgg_stride_for(DepthConfig(vgg_prior=True), 1024, 1024) == 1
    for bad in (dict(vgg_stride=-1), dict(vgg_stride=4), dict(vgg_stride=0, vgg_min_side=0)):
        with pytest.raises(ValueError, match="vgg_stride must be"):
            DepthConfig(vgg_prior=True, **bad)


def test_depth_input_size_by_input_size():
    from volsplat_cl.model.depth import DepthConfig, depth_input_size

    side128 = DepthConfig(input_min_side=128)
    # a short side above 128 scaled to 128, the long side in proportion, both multiples of 4
    expected = {(64, 64): (64, 64), (128, 128): (128, 128), (128, 192): (128, 192),
                (132, 200): (128, 192), (160, 160): (128, 128), (256, 256): (128, 128),
                (256, 384): (128, 192), (384, 256): (192, 128), (496, 740): (128, 192),
                (1024, 2048): (128, 256)}
    assert {size: depth_input_size(side128, *size) for size in expected} == expected
    assert depth_input_size(DepthConfig(), 1024, 1024) == (1024, 1024)  # 0: the input as given
    with pytest.raises(ValueError, match="input_min_side must be"):
        DepthConfig(input_min_side=-1)


@pytest.mark.parametrize("height, width", [(48, 64), (40, 56)])
def test_depth_at_its_own_input_size_is_the_pooled_inputs_depth_upsampled(height, width):
    # the oracle spelled out: the same weights on the views area-averaged to a short side of
    # 24 (48x64: a 2x average pool; 40x56: adaptive pooling to 24x32), their own intrinsics
    # (each axis by its ratio), then inverse depth and confidence bilinearly back up; at a size
    # the rule leaves alone the setting changes no bit
    from volsplat_cl.model.volsplat import VolSplat, VolSplatConfig

    torch.manual_seed(0)
    models = {}
    for side in (0, 24):
        cfg = VolSplatConfig.preset("cpu-small", "sh38")
        cfg.depth.input_min_side = side
        models[side] = VolSplat(cfg).eval()
        models[side].load_state_dict(models[0].state_dict())
    Ks = torch.tensor([[60.0, 0, width / 2], [0, 60.0, height / 2], [0, 0, 1]]).repeat(1, 2, 1, 1)
    viewmats = torch.eye(4).repeat(1, 2, 1, 1)
    viewmats[0, 1, 0, 3] = -0.2
    near, far = torch.tensor([0.5]), torch.tensor([10.0])
    images = torch.rand(1, 2, 3, height, width)
    small = (F.avg_pool2d(images[0], 2) if height == 48
             else F.adaptive_avg_pool2d(images[0], (24, 32)))[None]
    Ks_small = Ks.clone()
    Ks_small[..., 0, :] *= 32 / width
    Ks_small[..., 1, :] *= 24 / height
    with torch.no_grad():
        got = models[24].predict_depth(images, Ks, viewmats, near, far)
        ref = models[0].predict_depth(small, Ks_small, viewmats, near, far)
        g, aux = models[24](images, Ks, viewmats, near, far, return_aux=True)
        same_size = [m.predict_depth(small, Ks_small, viewmats, near, far)["depth"]
                     for m in models.values()]
    up = lambda x: F.interpolate(x[0][:, None], size=(height, width),  # noqa: E731
                                 mode="bilinear", align_corners=False)[:, 0][None]
    assert got["depth"].shape == (1, 2, height, width)
    # float32 through the same ops: only the reciprocal's rounding differs (a few ulp)
    torch.testing.assert_close(got["depth"], 1 / up(1 / ref["depth"]), rtol=1e-6, atol=0)
    torch.testing.assert_close(got["confidence"], up(ref["confidence"]), rtol=1e-6, atol=0)
    assert torch.equal(got["coarse_logits"], ref["coarse_logits"])
    assert torch.equal(aux["depth"], got["depth"])  # the full model lifts this depth
    assert g.means.shape[0] > 0
    assert torch.equal(same_size[0], same_size[1])


@pytest.mark.parametrize("prior", ["ncc", "vgg"])
def test_depth_uses_the_stride_picked_by_input_size(prior):
    # stride 0 must run the very computation of the stride it picks (same weights, same bits)
    from volsplat_cl.model.volsplat import VolSplat, VolSplatConfig

    torch.manual_seed(0)
    models = {}
    for stride in (0, 1, 2):
        cfg = VolSplatConfig.preset("cpu-small", "sh38")
        cfg.depth.vgg_prior = prior == "vgg"
        # 32²: 0 picks 2
        setattr(cfg.depth, f"{prior}_min_side", 16)
        setattr(cfg.depth, f"{prior}_stride", stride)
        models[stride] = VolSplat(cfg).eval()
        models[stride].load_state_dict(models[0].state_dict())
    images = torch.rand(1, 2, 3, 32, 32)
    Ks = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]).repeat(1, 2, 1, 1)
    viewmats = torch.eye(4).repeat(1, 2, 1, 1)
    viewmats[0, 1, 0, 3] = -0.2
    near, far = torch.tensor([0.5]), torch.tensor([10.0])
    with torch.no_grad():
        depth = {s: m.predict_depth(images, Ks, viewmats, near, far)["depth"]
                 for s, m in models.items()}
    assert torch.equal(depth[0], depth[2]) and not torch.equal(depth[0], depth[1])


def _write_pfm(path, a):
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1.0\n" % (a.shape[1], a.shape[0]))
        f.write(np.ascontiguousarray(a[::-1], dtype="<f4").tobytes())


def _middlebury_dir(root, disparity=4, doffs=2.0, f=80.0, baseline_mm=100.0):
    """A Middlebury-layout scene of the plane: im0/im1, calib.txt, disp0.pfm (with a strip of
    unknown disparity, as Middlebury marks occlusions with inf)."""
    left, right, _, _, _ = _plane_pair(disparity=disparity, f=f)
    h, w = left.shape[-2:]
    for name, img in (("im0.png", left), ("im1.png", right)):
        a = (img.permute(1, 2, 0).numpy()[..., ::-1] * 255).round().astype(np.uint8)
        cv2.imwrite(str(root / name), a)
    # Middlebury's principal point is in pixel-centre-at-integer coordinates; doffs shifts the
    # right camera's principal point: the images are ``disparity`` apart, depth f·B/(d + doffs).
    (root / "calib.txt").write_text(
        f"cam0=[{f} 0 {w / 2 - 0.5}; 0 {f} {h / 2 - 0.5}; 0 0 1]\n"
        f"cam1=[{f} 0 {w / 2 - 0.5 + doffs}; 0 {f} {h / 2 - 0.5}; 0 0 1]\n"
        f"doffs={doffs}\nbaseline={baseline_mm}\nwidth={w}\nheight={h}\nndisp=64\n")
    disp = np.full((h, w), disparity, np.float32)
    disp[:, :3] = np.inf
    _write_pfm(root / "disp0.pfm", disp)
    return f * baseline_mm / 1000 / (disparity + doffs)


def test_pfm_reader_round_trip_and_errors(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    _write_pfm(tmp_path / "a.pfm", a)
    assert np.array_equal(read_pfm(str(tmp_path / "a.pfm")), a)
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match="not a PFM"):
        read_pfm(str(tmp_path / "bad.pfm"))
    (tmp_path / "short.pfm").write_bytes(b"Pf\n100 100\n-1.0\n" + b"\x00" * 16)
    with pytest.raises(ValueError, match="holds 4 values"):
        read_pfm(str(tmp_path / "short.pfm"))


def test_middlebury_pair_and_patch_matcher_recover_the_plane(tmp_path):
    depth = _middlebury_dir(tmp_path)
    pair = load_middlebury(str(tmp_path))
    known = pair.depth > 0
    assert float(known.float().mean()) == pytest.approx(1 - 3 / 96)
    assert torch.allclose(pair.depth[known], torch.full_like(pair.depth[known], depth), rtol=1e-5)
    small = resize_pair(pair, (32, 48))
    assert small.K_left[0, 0] == pytest.approx(40.0) and small.depth.shape == (32, 48)
    m = depth_metrics(patch_matcher_depth(pair, 0.5, 10.0), pair.depth)
    # 4 image borders' worth of pixels see outside the source view; the rest is the plane
    assert m["delta_1.25"] > 0.9 and m["abs_rel"] < 0.08, m


def test_stereo_eval_command(tmp_path):
    (tmp_path / "scene").mkdir()
    _middlebury_dir(tmp_path / "scene")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "volsplat_cl.cli", "stereo-eval", "--middlebury",
           str(tmp_path / "scene"), "--size", "32x48", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "AbsRel" in r.stdout
    rec = json.loads((out / "stereo_eval.json").read_text())
    assert rec["size"] == [32, 48] and rec["patch_matcher"]["delta_1.25"] > 0.5
    assert rec["model_rendered"]["valid_pixels"] == rec["model"]["valid_pixels"] > 0
    assert cv2.imread(str(out / "depth.png")).shape == (32, 5 * 48, 3)
    bad = subprocess.run(cmd[:-4] + ["--size", "30x48"], capture_output=True, text=True,
                         timeout=600)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--size" in bad.stderr
    missing = subprocess.run(cmd[:4] + ["--middlebury", str(tmp_path / "nope")],
                             capture_output=True, text=True, timeout=600)
    assert missing.returncode == 2 and "calib.txt" in missing.stderr
    assert not os.path.exists(tmp_path / "nope")
