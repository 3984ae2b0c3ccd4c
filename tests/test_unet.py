"""The sparse U-Net: shapes, residual semantics, Conv3d-like init, OpenCL backend vs the torch
backend on the same weights (forward and every gradient)."""
import math
import os

import pytest
import torch
from torch import nn

from volsplat_cl.model.unet import (SparseConv, SparseConvTranspose, SparseGroupNorm, SparseUNet,
                                    SparseUNetConfig)
from volsplat_cl.runtime import opencl_available, use_backend

requires_opencl = pytest.mark.skipif(
    os.environ.get("VOLSPLAT_BACKEND", "").lower() == "torch" or not opencl_available(),
    reason="no OpenCL device (or VOLSPLAT_BACKEND=torch)")


def _scene(n=700, extent=12, batches=2, channels=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    # two batch elements, sites on a sphere shell and a plane (surface-like, as lifted depth)
    d = torch.randn(n, 3, generator=g)
    shell = (extent / 2 + extent / 3 * d / d.norm(dim=1, keepdim=True)).round().long()
    plane = torch.randint(0, extent, (n, 3), generator=g)
    plane[:, 2] = 1
    ijk = torch.cat([shell, plane])
    b = torch.randint(0, batches, (ijk.shape[0], 1), generator=g)
    coords = torch.unique(torch.cat([b, ijk - extent // 3], 1), dim=0).to(torch.int32)
    feats = torch.randn(coords.shape[0], channels, generator=g)
    return feats, coords


def test_unet_residual_shape_and_refine():
    feats, coords = _scene()
    net = SparseUNet(in_channels=8, channels=[8, 16, 16, 16])
    assert net.config.levels == 4
    r = net(feats, coords)
    assert r.shape == feats.shape and torch.isfinite(r).all()
    torch.testing.assert_close(net.refine(feats, coords), feats + r)


def test_config_checks_and_paper_widths():
    with pytest.raises(ValueError, match="channels"):
        SparseUNetConfig(channels=(8, 16), levels=3)
    cfg = SparseUNetConfig.paper(in_channels=32)
    assert cfg.channels == (64, 128, 256, 512) and cfg.kernel_size == 3
    with pytest.raises(ValueError, match="feats"):
        SparseUNet(in_channels=8, channels=[8, 8])(*_scene(channels=4))


def test_init_like_torch_conv3d():
    torch.manual_seed(3)
    conv = nn.Conv3d(5, 7, 3)
    torch.manual_seed(3)
    sparse = SparseConv(5, 7, 3)
    w = conv.weight.detach().permute(2, 3, 4, 1, 0).reshape(27, 5, 7)
    torch.testing.assert_close(sparse.weight.detach(), w)
    torch.testing.assert_close(sparse.bias.detach(), conv.bias.detach())
    torch.manual_seed(4)
    convt = nn.ConvTranspose3d(5, 7, 2, stride=2)
    torch.manual_seed(4)
    sparset = SparseConvTranspose(5, 7, 2, 2)
    torch.testing.assert_close(sparset.weight.detach(),
                               convt.weight.detach().permute(2, 3, 4, 0, 1).reshape(8, 5, 7))
    torch.testing.assert_close(sparset.bias.detach(), convt.bias.detach())
    assert abs(sparse.weight.abs().max().item()) <= 1 / math.sqrt(5 * 27)


def test_group_norm_is_per_batch_element():
    feats, coords = _scene(channels=8)
    norm = SparseGroupNorm(8, 2)
    y = norm(feats, coords)
    for b in coords[:, 0].unique():
        rows = y[coords[:, 0] == b].reshape(-1, 2, 4)
        torch.testing.assert_close(rows.mean((0, 2)), torch.zeros(2), atol=1e-5, rtol=0)
        torch.testing.assert_close(rows.var((0, 2), unbiased=False), torch.ones(2), atol=1e-3,
                                   rtol=0)


def test_group_norm_of_one_scene_matches_the_batched_form():
    """One scene takes plain reductions, a batch the scatter form: the same numbers (fp32,
    reductions in different orders: 1e-5 of unit-variance outputs), gradients included."""
    feats, coords = _scene(channels=8)
    norm = SparseGroupNorm(8, 2)
    with torch.no_grad():
        norm.weight.copy_(torch.linspace(0.5, 2.0, 8))
        norm.bias.copy_(torch.linspace(-1.0, 1.0, 8))
    first = coords[:, 0] == coords[0, 0]
    other = coords.clone()
    other[:, 0] = (~first).int()  # two scenes, the first one as 0
    x = feats[first].clone().requires_grad_()
    x_batched = feats.clone().requires_grad_()
    one = norm(x, coords[first])
    batched = norm(x_batched, other)
    torch.testing.assert_close(one, batched[first], atol=1e-5, rtol=1e-5)
    probe = torch.randn(one.shape, generator=torch.Generator().manual_seed(2))
    (one * probe).sum().backward()
    (batched[first] * probe).sum().backward()
    torch.testing.assert_close(x.grad, x_batched.grad[first], atol=1e-5, rtol=1e-5)


@requires_opencl
@pytest.mark.parametrize("norm", ["batch", "group"])
def test_unet_opencl_matches_torch_backend(norm):
    feats, coords = _scene()
    torch.manual_seed(0)
    net = SparseUNet(in_channels=8, channels=[8, 16, 16, 16], norm=norm, groups=4)
    results = []
    for backend in ("opencl", "torch"):
        net.zero_grad()
        v = feats.clone().requires_grad_()
        with use_backend(backend):
            r = net(v, coords)
            probe = torch.randn(r.shape, generator=torch.Generator().manual_seed(1))
            (r * probe).sum().backward()
        results.append((r.detach(), v.grad.clone(),
                        {n: p.grad.clone() for n, p in net.named_parameters()}))
    (r_cl, g_cl, p_cl), (r_t, g_t, p_t) = results
    # fp32 through ~12 layers with normalisation: differences of summation order (~1e-6
    # relative per layer) are amplified by the norms' 1/std; 1e-3 is still far below any bug
    torch.testing.assert_close(r_cl, r_t, atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(g_cl, g_t, atol=1e-3, rtol=1e-3)
    for name in p_t:
        torch.testing.assert_close(p_cl[name], p_t[name], atol=2e-3, rtol=2e-3, msg=name)


def test_group_norm_of_one_scene_holds_with_a_large_offset():
    """Channel means far from zero against a small spread (centred two-pass statistics, not
    E[x²] - E[x]², whose fp32 error here, about 0.06, is 6x the variance): features 1000 + 0.1 z
    normalise to zero mean and unit variance per group. fp32 resolves 1000 to 6.1e-5, 6e-4 of
    the spread, and eps (1e-5) is 1e-3 of the variance, hence 1e-2 on it."""
    feats, coords = _scene(channels=8)
    feats = 1000.0 + 0.1 * (feats - feats.mean(0)) / feats.std(0)
    one_scene = torch.cat([torch.zeros_like(coords[:, :1]), coords[:, 1:]], 1)
    y = SparseGroupNorm(8, 2)(feats, one_scene)
    rows = y.reshape(-1, 2, 4)
    torch.testing.assert_close(rows.mean((0, 2)), torch.zeros(2), atol=1e-3, rtol=0)
    torch.testing.assert_close(rows.var((0, 2), unbiased=False), torch.ones(2), atol=1e-2, rtol=0)


def test_group_norm_in_inference_equals_the_autograd_form():
    """Without autograd the one-scene norm squares its centred features in place: the same
    numbers as with autograd recording (bit for bit: the same operations, one buffer fewer),
    and its input is left as it was."""
    feats, coords = _scene(channels=8)
    one_scene = torch.cat([torch.zeros_like(coords[:, :1]), coords[:, 1:]], 1)
    norm = SparseGroupNorm(8, 2)
    before = feats.clone()
    with torch.no_grad():
        inferred = norm(feats, one_scene)
    recorded = norm(feats.clone().requires_grad_(), one_scene)
    assert torch.equal(feats, before)
    assert torch.equal(inferred, recorded.detach())
