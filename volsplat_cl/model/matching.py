"""A matching cost that needs no learning: normalised grey patches correlated by the plane-sweep
op, i.e. zero-mean normalised cross-correlation (NCC) per depth candidate.

Features learned on synthetic rooms do not transfer to photographs; NCC of raw patches does
(it is invariant to gain and offset of the image intensities between views). The depth network
takes it as a prior beside its learned cost, and `volsplat-cl stereo-eval` reports it alone,
winner-take-all, as the no-learning baseline."""
from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn.functional as F

from ..ops.cost_volume import plane_sweep_cost_volume
from .geometry import intrinsics_for_size, relative_pose, scale_intrinsics

_LUMA = (0.299, 0.587, 0.114)


def grey(images: torch.Tensor) -> torch.Tensor:
    """[N, 3, H, W] RGB -> [N, 1, H, W] luma."""
    w = images.new_tensor(_LUMA).view(1, 3, 1, 1)
    return (images * w).sum(1, keepdim=True)


def normalized_patches(images: torch.Tensor, patch: int, stride: int) -> torch.Tensor:
    """Per-pixel descriptors of [N, 3, H, W] images at 1/``stride`` resolution:
    the ``patch``² grey values around each pixel, minus their mean, divided by their norm
    (flat patches, whose norm is below the noise of 8-bit images, become 0 and match nothing).
    Returns [N, patch², H/stride, W/stride]; the dot product of two is their NCC in [-1, 1]."""
    if patch < 1 or patch % 2 == 0:
        raise ValueError(f"patch must be a positive odd size, got {patch}")
    g = grey(images)
    if stride > 1:
        g = F.avg_pool2d(g, stride)
    n, _, h, w = g.shape
    cols = F.unfold(F.pad(g, [patch // 2] * 4, mode="replicate"), patch)  # [N, p², h*w]
    cols = cols - cols.mean(1, keepdim=True)
    # (a sum of squares: torch's norm over a strided dim was 7x slower at 6 x 49 x 128²)
    norm = torch.square(cols).sum(1, keepdim=True).sqrt()
    flat = norm < 1e-3 * patch  # an 8-bit quantisation step per pixel, over p² pixels
    cols = torch.where(flat, torch.zeros_like(cols), cols / norm.clamp_min(1e-12))
    return cols.view(n, patch * patch, h, w)


def sweep_neighbours(feats: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor,
                     depths: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """The plane-sweep cost volume [B*V, D, h, w] of each view's features against its
    neighbours': feats [B, V, C, h, w], Ks [B, V, 3, 3] in pixels of the feature maps, viewmats
    [B, V, 4, 4], depths [B*V, D] (or per pixel), neighbours [B, V, S] view indices."""
    b, v, c, h, w = feats.shape
    s = neighbours.shape[-1]
    idx = neighbours.reshape(b, v * s, 1, 1, 1).expand(b, v * s, c, h, w)
    src = torch.gather(feats, 1, idx).view(b * v, s, c, h, w)
    k_src = torch.gather(Ks, 1, neighbours.reshape(b, v * s, 1, 1).expand(b, v * s, 3, 3))
    ref_to_src = relative_pose(viewmats, neighbours).reshape(b * v, s, 4, 4)
    return plane_sweep_cost_volume(feats.reshape(b * v, c, h, w), src, Ks.reshape(b * v, 3, 3),
                                   k_src.view(b * v, s, 3, 3), ref_to_src, depths)


def ncc_cost_volume(images: torch.Tensor, neighbours: torch.Tensor, Ks: torch.Tensor,
                    viewmats: torch.Tensor, depths: torch.Tensor, patch: int,
                    stride: int) -> torch.Tensor:
    """NCC cost volume [B*V, D, H/stride, W/stride] of each view against its neighbours.

    images [B, V, 3, H, W]; neighbours [B, V, S] source views; Ks [B, V, 3, 3] full-resolution
    pixels; viewmats [B, V, 4, 4]; depths [B*V, D] (or per pixel at this resolution).
    The mean NCC over sources of each candidate (0 where a source does not see it). No gradient:
    it is a function of the input images alone."""
    b, v = images.shape[:2]
    with torch.no_grad():
        desc = normalized_patches(images.flatten(0, 1), patch, stride)
        k = scale_intrinsics(Ks, 1.0 / stride) if stride > 1 else Ks
        return _cosine_sweep(desc.view(b, v, *desc.shape[1:]), k, viewmats, depths, neighbours)


def _cosine_sweep(desc: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor,
                  depths: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """:func:`sweep_neighbours` of unit descriptors [B, V, C, h, w] as their cosines: the op
    scales the dot product by 1/sqrt(C), undone here (for normalised patches, the NCC)."""
    return sweep_neighbours(desc, Ks, viewmats, depths, neighbours) * math.sqrt(desc.shape[2])


# relu3_3, LPIPS's third VGG16 tap: the last at stride 4, the cost volume's
_VGG_STRIDE4_TAPS = 3


def cpu_multiplies_bf16() -> bool:
    """Whether this CPU has bfloat16 dot-product instructions (AMX or AVX-512 BF16), with which
    oneDNN's bf16 convolutions run 2-4x faster than fp32 (3.5x for VGG16 to relu3_3 on a Xeon
    with AMX); elsewhere bf16 is emulated and slower than fp32."""
    return any(getattr(torch.cpu, name, lambda: False)()
               for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))


def vgg_features(images: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """[N, 3, H, W] RGB in [0, 1] -> [N, 256, H/4, W/4]: ImageNet VGG16's relu3_3 features (the
    LPIPS backbone and its weights, see :mod:`volsplat_cl.lpips_weights`), each pixel's vector
    divided by its norm as LPIPS divides them (all-zero vectors stay 0). ``bf16``: the network
    runs in bfloat16 (weights and activations; oneDNN accumulates in fp32) and the features
    are normalised in the images' dtype. No gradient: fixed features."""
    from ..metrics import lpips_network, unit_channels

    dtype = torch.bfloat16 if bf16 else images.dtype
    net = lpips_network("vgg", images.device, dtype)
    with torch.no_grad():
        x = (images * 2 - 1).to(dtype).contiguous(memory_format=torch.channels_last)
        f = net.tap_features(x, taps=_VGG_STRIDE4_TAPS)[-1]
        return unit_channels(f.to(images.dtype)).contiguous()


def vgg_cost_volume(images: torch.Tensor, neighbours: torch.Tensor, Ks: torch.Tensor,
                    viewmats: torch.Tensor, depths: torch.Tensor, size: Tuple[int, int],
                    stride: int = 1, bf16: bool = False) -> torch.Tensor:
    """The cosine of :func:`vgg_features` (in bfloat16 with ``bf16``) per candidate,
    [B*V, D, *size], each view against its neighbours (mean over sources, 0 where a source does
    not see it). images [B, V, 3, H, W]; Ks [B, V, 3, 3] in full-resolution pixels; size the
    features' (h, w), H/4 x W/4. With ``stride`` > 1 the features are of the image
    average-pooled by it, swept at their own resolution and the cost volume upsampled
    (bilinear) to ``size``."""
    b, v, _, H, W = images.shape
    with torch.no_grad():
        x = images.flatten(0, 1)
        f = vgg_features(F.avg_pool2d(x, stride) if stride > 1 else x, bf16)
        fh, fw = f.shape[-2:]
        k = intrinsics_for_size(Ks, (fh, fw), (H, W))
        cost = _cosine_sweep(f.view(b, v, *f.shape[1:]), k, viewmats, depths, neighbours)
        if (fh, fw) != tuple(size):
            cost = F.interpolate(cost, size=tuple(size), mode="bilinear", align_corners=False)
        return cost
