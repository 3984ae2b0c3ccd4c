"""Depth per view: plane-sweep cost volume against the nearest views (OpenCL op) -> 2D CNN ->
softmax over inverse-depth candidates -> soft-argmax depth and confidence; an optional second
scale with per-pixel candidates around the upsampled first estimate (DepthSplat); upsampled to
full resolution with a learned residual."""
from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..ops.cost_volume import inverse_depth_candidates, soft_argmax_depth
from .backbone import group_norm
from .geometry import intrinsics_for_size, nearest_views
from .layout import cat_channels_last, upsample_channels_last
from .matching import (cpu_multiplies_bf16, ncc_cost_volume, sweep_neighbours,
                       vgg_cost_volume)


@dataclasses.dataclass
class DepthConfig:
    num_depths: int = 32
    num_neighbours: int = 2          # source views of each cost volume
    cnn_channels: int = 64
    cnn_blocks: int = 2
    # A 2D U-Net over the regressor's stride-4 maps (MVSplat refines its cost volume so): this
    # many stride-2 levels below them, each with one residual block, as a zero-initialised
    # residual branch after the blocks. 0: none. Context across the whole image for regions
    # the matching cannot decide (near, foreshortened or untextured surfaces).
    cost_unet_levels: int = 0
    second_scale: bool = False       # refine at stride 2 with per-pixel candidates
    second_num_depths: int = 8
    second_range: float = 2.0        # +- this many first-scale candidate steps (in inverse depth)
    refine_channels: int = 32
    norm_groups: int = 8
    # The NCC of raw grey patches (model/matching.py) as a second, fixed cost beside the learned
    # one: a matching signal that holds on photographs, where the learned features do not.
    ncc_prior: bool = False
    ncc_patch: int = 7               # patch side in pixels of the NCC's image
    # The NCC's image is the input at this stride; 0 picks it per input size: the coarsest of
    # 1, 2 and 4 that leaves the short side at least ncc_min_side pixels (see ncc_stride_for).
    ncc_stride: int = 2
    ncc_min_side: int = 128
    # Where the first scale regresses depth when the NCC prior is on: "features" averages the
    # NCC volume down to the features' stride 4; "ncc" regresses at the NCC's own stride, with
    # the learned cost and features upsampled to it (finer depth, 4x the regressor's work).
    ncc_resolution: str = "features"
    learned_cost: bool = True        # False: the NCC prior is the only matching cost
    # ImageNet VGG16's relu3_3 features (stride 4; the LPIPS backbone's weights, installed with
    # the package, frozen) correlated by the plane sweep: a third, fixed cost beside the
    # learned one and the NCC, from features trained on photographs rather than on the rooms.
    vgg_prior: bool = False
    # The VGG's image is the input at this stride (avg-pooled; its relu3_3 map then at 4x it,
    # the cost volume upsampled to the features' stride 4); 0 picks 1 or 2 per input size as
    # ncc_stride does, keeping the short side at least vgg_min_side pixels (see vgg_stride_for).
    vgg_stride: int = 1
    vgg_min_side: int = 128
    # The VGG network's arithmetic: "fp32", "bf16", or "auto": bf16 for fp32 inputs on a CPU
    # with bf16 dot products (AMX, AVX-512 BF16; 3.5x faster, feature cosines 0.9996 to fp32's
    # on average), fp32 elsewhere.
    vgg_precision: str = "fp32"
    # False: the cost regressor sees the cost volumes alone, not the image features, so it can
    # filter matching costs but not learn the training rooms' appearance as a depth cue.
    regressor_features: bool = True
    # The depth stage's own input: 0, the input as given; s > 0, an input whose short side is
    # longer than s pixels area-averaged to a short side of s (see depth_input_size), its depth
    # upsampled back (inverse depth, bilinear). The cost volume's parallax per candidate and
    # the learned features' receptive field are in pixels, so a stage trained at 128² matches
    # a 256² view best at 128²: closer to the truth there than at 256², and cheaper
    # (docs/experiments.md, "The depth stage at its trained size"; at 192² with 6 views the
    # input size did better).
    input_min_side: int = 0

    def __post_init__(self):
        if self.ncc_stride < 0 or self.ncc_min_side < 1:
            raise ValueError(f"ncc_stride must be 0 (by input size) or positive and ncc_min_side "
                             f"positive, got {self.ncc_stride} and {self.ncc_min_side}")
        if self.vgg_stride not in (0, 1, 2) or self.vgg_min_side < 1:
            raise ValueError(f"vgg_stride must be 0 (by input size), 1 or 2 and vgg_min_side "
                             f"positive, got {self.vgg_stride} and {self.vgg_min_side}")
        if self.input_min_side < 0:
            raise ValueError(f"input_min_side must be 0 (the input as given) or positive, got "
                             f"{self.input_min_side}")
        if self.cost_unet_levels < 0:
            raise ValueError(f"cost_unet_levels must be 0 (none) or positive, got "
                             f"{self.cost_unet_levels}")
        if self.vgg_precision not in ("fp32", "bf16", "auto"):
            raise ValueError("vgg_precision must be 'fp32', 'bf16' or 'auto', got "
                             f"{self.vgg_precision!r}")
        if self.ncc_resolution not in ("features", "ncc"):
            raise ValueError("ncc_resolution must be 'features' or 'ncc', got "
                             f"{self.ncc_resolution!r}")
        if not (self.learned_cost or self.ncc_prior or self.vgg_prior):
            raise ValueError("depth needs a matching cost: learned_cost, ncc_prior or vgg_prior")
        if self.ncc_resolution == "ncc" and not self.ncc_prior:
            raise ValueError("ncc_resolution='ncc' needs ncc_prior=True")
        if self.vgg_prior and (self.ncc_resolution == "ncc" or self.second_scale):
            raise ValueError("vgg_prior is a stride-4 cost: it needs ncc_resolution='features' "
                             "and second_scale=False")
        if self.ncc_resolution == "ncc" and self.second_scale:
            raise ValueError("ncc_resolution='ncc' already regresses at stride ncc_stride; "
                             "second_scale must be False")


def _stride_by_size(stride: int, min_side: int, coarsest: int, height: int, width: int) -> int:
    """``stride``, or for 0 the coarsest power of 2 up to ``coarsest`` that keeps
    min(height, width) / stride >= ``min_side``."""
    if stride:
        return stride
    stride = 1
    while stride < coarsest and min(height, width) // (2 * stride) >= min_side:
        stride *= 2
    return stride


def ncc_stride_for(cfg: DepthConfig, height: int, width: int) -> int:
    """The NCC's stride for an input of height x width: ``cfg.ncc_stride``, or for 0 the
    coarsest of 1, 2 and 4 that keeps min(height, width) / stride >= ``cfg.ncc_min_side``.

    Why by size: 7x7 patches on a 64-pixel-high image (stride 2 at 128²) span a ninth of it and
    blur depth edges; at stride 1 the shipped weights (trained at 2) gained on every validation
    measure at 128² and on the motorcycle pair at 128x192. At 256² and up the sweep's 4x work
    doubles the depth stage for a smaller gain (none on the motorcycle pair at 256x384, 0.2-0.3
    dB on synthetic validation rooms), so the trained stride 2 stays there. 4 is the features'
    stride, the coarsest the regressor reads."""
    return _stride_by_size(cfg.ncc_stride, cfg.ncc_min_side, 4, height, width)


def depth_input_size(cfg: DepthConfig, height: int, width: int) -> Tuple[int, int]:
    """The size the depth stage sees of a height x width input: the input's own where
    ``cfg.input_min_side`` is 0 or at least the short side, else the input scaled so that its
    short side is ``cfg.input_min_side`` (both sides rounded to multiples of 4, the model's own
    rule for its input)."""
    side = cfg.input_min_side
    if not side or min(height, width) <= side:
        return height, width
    scale = side / min(height, width)
    return (max(16, 4 * round(height * scale / 4)), max(16, 4 * round(width * scale / 4)))


def area_average(x: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """x [N,C,H,W] area-averaged to ``size``: a plain average pool where the size divides the
    input's (the same means as adaptive_avg_pool2d, 3x faster on CPU at 6 x 64 x 128²), else
    adaptive pooling."""
    (H, W), (h, w) = x.shape[-2:], size
    if H % h == 0 and W % w == 0:
        return F.avg_pool2d(x, (H // h, W // w))
    return F.adaptive_avg_pool2d(x, size)


def downsample_views(images: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """images [B,V,C,H,W] area-averaged to ``size`` (:func:`area_average`)."""
    b, v, c = images.shape[:3]
    return area_average(images.flatten(0, 1), size).view(b, v, c, *size)


def upsample_depth(d: Dict[str, torch.Tensor], size) -> Dict[str, torch.Tensor]:
    """The depth stage's outputs ``d`` with depth (in inverse depth) and confidence bilinearly
    upsampled to ``size``; the coarse outputs, which the candidate loss reads at their own
    resolution, as they are."""
    b, v = d["depth"].shape[:2]
    up = lambda x: F.interpolate(x.flatten(0, 1)[:, None], size=size, mode="bilinear",  # noqa: E731
                                 align_corners=False)[:, 0].view(b, v, *size)
    return {**d, "depth": 1.0 / up(1.0 / d["depth"]), "confidence": up(d["confidence"])}


def vgg_in_bf16(cfg: DepthConfig, images: torch.Tensor) -> bool:
    """Whether the VGG prior runs in bfloat16 for these images (``cfg.vgg_precision``)."""
    if cfg.vgg_precision == "auto":
        return (images.device.type == "cpu" and images.dtype == torch.float32
                and cpu_multiplies_bf16())
    return cfg.vgg_precision == "bf16"


def vgg_stride_for(cfg: DepthConfig, height: int, width: int) -> int:
    """The VGG prior's image stride for an input of height x width: ``cfg.vgg_stride``, or for
    0 the coarsest of 1 and 2 that keeps min(height, width) / stride >= ``cfg.vgg_min_side``.

    Why by size: VGG16 to relu3_3 costs about 24 GFLOP per 256² image, about 0.5 s for 6 views
    on a 2-core CPU; at stride 2 it is a quarter of that, and its features see the scene at
    the scale the prior was trained on at 128²."""
    return _stride_by_size(cfg.vgg_stride, cfg.vgg_min_side, 2, height, width)


class _ResBlock(nn.Module):
    def __init__(self, c: int, groups: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1), group_norm(c, groups), nn.GELU(),
                                  nn.Conv2d(c, c, 3, 1, 1), group_norm(c, groups))

    def forward(self, x):
        return F.gelu(x + self.body(x))


class CostUNet(nn.Module):
    """x [N,C,h,w] -> a residual [N,C,h,w] through ``levels`` stride-2 levels of C channels
    (each a strided convolution and a residual block: about 0.11 M weights a level at C = 64),
    back up by bilinear upsampling, a 1x1 projection and the skip. Its last projection starts
    at zero, so adding it changes nothing until trained."""

    def __init__(self, c: int, levels: int, groups: int):
        super().__init__()
        self.down = nn.ModuleList(nn.Sequential(nn.Conv2d(c, c, 3, 2, 1), group_norm(c, groups),
                                                nn.GELU(), _ResBlock(c, groups))
                                  for _ in range(levels))
        self.up = nn.ModuleList(nn.Conv2d(c, c, 1) for _ in range(levels))
        nn.init.zeros_(self.up[0].weight)
        nn.init.zeros_(self.up[0].bias)

    def forward(self, x):
        skips = [x]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips.pop()
        for up in reversed(self.up[1:]):
            skip = skips.pop()
            y = skip + up(F.interpolate(y, size=skip.shape[-2:], mode="bilinear",
                                        align_corners=False))
        return self.up[0](F.interpolate(y, size=x.shape[-2:], mode="bilinear",
                                        align_corners=False))


class CostRegressor(nn.Module):
    """[learned cost volume, NCC prior, image features, VGG prior] -> per-candidate logits: the
    costs themselves plus a learned residual."""

    def __init__(self, num_depths: int, feat_channels: int, cfg: DepthConfig,
                 prior: bool = False, learned: bool = True, vgg: bool = False):
        super().__init__()
        c = cfg.cnn_channels
        self.learned = learned
        self.with_features = feat_channels > 0
        costs = int(prior) + int(learned) + int(vgg)
        self.inp = nn.Conv2d(num_depths * costs + feat_channels, c, 3, 1, 1)
        self.blocks = nn.Sequential(*[_ResBlock(c, cfg.norm_groups) for _ in range(cfg.cnn_blocks)])
        self.unet = (CostUNet(c, cfg.cost_unet_levels, cfg.norm_groups)
                     if cfg.cost_unet_levels else None)
        self.out = nn.Conv2d(c, num_depths, 3, 1, 1)
        # NCC is in [-1, 1]; a temperature of 10 makes its softmax about as peaked as a
        # winner-take-all matcher at the start, and training sets the balance.
        self.prior_scale = nn.Parameter(torch.tensor(10.0)) if prior else None
        # the VGG cost is a cosine in [-1, 1] too: the same start
        self.vgg_scale = nn.Parameter(torch.tensor(10.0)) if vgg else None

    def forward(self, cost, feats, prior=None, vgg=None):
        costs = ([cost] if self.learned else []) + ([prior] if self.prior_scale is not None else [])
        # the VGG cost last: a trained regressor's input weights extend by zero columns
        x = torch.cat(costs + ([feats] if self.with_features else [])
                      + ([vgg] if self.vgg_scale is not None else []), 1)
        x = self.blocks(F.gelu(self.inp(x)))
        if self.unet is not None:
            x = x + self.unet(x)
        logits = self.out(x)  # a residual on the matching costs themselves
        if self.learned:
            logits = logits + cost
        if self.prior_scale is not None:
            logits = logits + self.prior_scale * prior
        if self.vgg_scale is not None:
            logits = logits + self.vgg_scale * vgg
        return logits


def add_vgg_prior(weights: Dict[str, torch.Tensor], prefix: str = "depth.") -> Dict[str, torch.Tensor]:
    """A trained model's weights (``state_dict``) for the same model with ``vgg_prior`` on: the
    first-scale regressor's input convolution gains zero weights for the VGG cost's channels
    (the last ones it reads) and the VGG cost's scale starts at 0, so the model computes what
    it computed before until training moves them."""
    inp, scale = f"{prefix}regressor.inp.weight", f"{prefix}regressor.vgg_scale"
    if inp not in weights:
        raise ValueError(f"no {inp} in these weights: not a volsplat-cl depth predictor")
    if scale in weights:
        raise ValueError("these weights have a VGG prior already")
    w = weights[inp]
    d = weights[f"{prefix}regressor.out.weight"].shape[0]  # the candidates, one channel each
    out = dict(weights)
    out[inp] = torch.cat([w, w.new_zeros(w.shape[0], d, *w.shape[2:])], 1)
    out[scale] = w.new_zeros(())
    return out


class DepthPredictor(nn.Module):
    def __init__(self, feat_channels: int, half_channels: int, cfg: DepthConfig):
        super().__init__()
        self.cfg = cfg
        fine = cfg.ncc_resolution == "ncc"
        # at the NCC's resolution the regressor also sees the stride-2 features
        seen = feat_channels + (half_channels if fine else 0) if cfg.regressor_features else 0
        self.regressor = CostRegressor(cfg.num_depths, seen, cfg, prior=cfg.ncc_prior,
                                       learned=cfg.learned_cost, vgg=cfg.vgg_prior)
        if cfg.second_scale:
            self.half_proj = nn.Conv2d(half_channels + feat_channels, feat_channels, 1)
            # with the NCC prior on, the second scale gets it too, at its own stride 2
            self.regressor2 = CostRegressor(cfg.second_num_depths, feat_channels, cfg,
                                            prior=cfg.ncc_prior)
        r = cfg.refine_channels
        self.refine = nn.Sequential(nn.Conv2d(3 + 2 + half_channels, r, 3, 1, 1), nn.GELU(),
                                    nn.Conv2d(r, r, 3, 1, 1), nn.GELU(), nn.Conv2d(r, 1, 3, 1, 1))
        nn.init.zeros_(self.refine[-1].weight)
        nn.init.zeros_(self.refine[-1].bias)

    def forward(self, images, half, mono, fused, Ks, viewmats, near, far) -> Dict[str, torch.Tensor]:
        """images [B,V,3,H,W]; half [B,V,C2,H/2,W/2]; mono/fused [B,V,C,h,w]; Ks full-res pixels.

        Returns depth [B,V,H,W], confidence [B,V,H,W] (max candidate probability), the
        coarse depth [B,V,h,w], its logits [B,V,D,h,w] over the candidates [B,V,D] (for the
        candidate-classification loss)."""
        cfg = self.cfg
        b, v, _, H, W = images.shape
        h, w = fused.shape[-2:]
        k = min(cfg.num_neighbours, v - 1)
        neighbours = nearest_views(viewmats, k)
        Ks_low = intrinsics_for_size(Ks, (h, w), (H, W))
        depths = inverse_depth_candidates(near, far, cfg.num_depths).to(fused.dtype)
        depths = depths.repeat_interleave(v, 0)  # [B*V, D]
        cost = (sweep_neighbours(fused, Ks_low, viewmats, depths, neighbours)
                if cfg.learned_cost else None)
        feats = fused.flatten(0, 1)
        prior = None
        if cfg.ncc_prior:
            prior = ncc_cost_volume(images, neighbours, Ks, viewmats, depths, cfg.ncc_patch,
                                    ncc_stride_for(cfg, H, W))
            if cfg.ncc_resolution == "ncc":
                h, w = prior.shape[-2:]
                up = lambda x: F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
                cost = up(cost) if cost is not None else None
                feats = torch.cat([up(half.flatten(0, 1)), up(feats)], 1)
            elif prior.shape[-2:] != (h, w):
                prior = area_average(prior, (h, w))  # the NCC stride divides the features' 4
        vgg = (vgg_cost_volume(images, neighbours, Ks, viewmats, depths, (h, w),
                               vgg_stride_for(cfg, H, W), vgg_in_bf16(cfg, images))
               if cfg.vgg_prior else None)
        logits = self.regressor(cost, feats, prior, vgg)
        depth = soft_argmax_depth(logits, depths)
        prob = torch.softmax(logits, 1)
        conf = prob.max(1).values
        inv_near = (1.0 / near).repeat_interleave(v)[:, None, None].to(depth.dtype)
        inv_far = (1.0 / far).repeat_interleave(v)[:, None, None].to(depth.dtype)
        coarse, coarse_logits, candidates = depth, logits, depths

        if cfg.second_scale:
            h2, w2 = half.shape[-2:]
            up = F.interpolate((1.0 / depth)[:, None], size=(h2, w2), mode="bilinear",
                               align_corners=False)[:, 0]
            step = (inv_near - inv_far) / max(1, cfg.num_depths - 1)
            offs = torch.linspace(-cfg.second_range, cfg.second_range, cfg.second_num_depths,
                                  dtype=up.dtype)
            inv2 = (up[:, None] + offs[None, :, None, None] * step[:, None])
            inv2 = torch.maximum(torch.minimum(inv2, inv_near[:, None]), inv_far[:, None])
            depths2 = 1.0 / inv2.flip(1)  # far -> near, as the first scale orders them
            feats_up = F.interpolate(fused.flatten(0, 1), size=(h2, w2), mode="bilinear",
                                     align_corners=False)
            f2 = self.half_proj(torch.cat([half.flatten(0, 1), feats_up], 1))
            Ks_half = intrinsics_for_size(Ks, (h2, w2), (H, W))
            cost2 = sweep_neighbours(f2.view(b, v, *f2.shape[1:]), Ks_half, viewmats, depths2,
                               neighbours)
            prior2 = None
            if cfg.ncc_prior:
                prior2 = ncc_cost_volume(images, neighbours, Ks, viewmats, depths2,
                                         cfg.ncc_patch, H // h2)
            logits2 = self.regressor2(cost2, f2, prior2)
            depth = soft_argmax_depth(logits2, depths2)
            conf = torch.softmax(logits2, 1).max(1).values

        # full resolution: bilinear inverse depth plus a learned residual (normalised units)
        inv = 1.0 / depth
        inv_n = (inv - inv_far) / (inv_near - inv_far)
        inv_up = F.interpolate(inv_n[:, None], size=(H, W), mode="bilinear", align_corners=False)
        conf_up = F.interpolate(conf[:, None], size=(H, W), mode="bilinear", align_corners=False)
        half_up = upsample_channels_last(half.flatten(0, 1), (H, W))
        res = self.refine(cat_channels_last([images.flatten(0, 1), inv_up, conf_up, half_up]))
        inv_full = (inv_up + res).clamp(0.0, 1.0)[:, 0]
        depth_full = 1.0 / (inv_far + inv_full * (inv_near - inv_far))
        return {"depth": depth_full.view(b, v, H, W),
                "confidence": conf_up[:, 0].view(b, v, H, W),
                "coarse_depth": coarse.view(b, v, h, w),
                "coarse_logits": coarse_logits.view(b, v, *coarse_logits.shape[1:]),
                "candidates": candidates.view(b, v, -1)}
