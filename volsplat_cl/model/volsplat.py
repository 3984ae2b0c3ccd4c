"""The VolSplat model: images -> features -> depth -> lifted voxels -> U-Net -> Gaussians."""
from __future__ import annotations

import contextlib
import dataclasses
import warnings
from typing import Callable, ContextManager, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config import restore
from ..ops.checks import check_tensor
from ..ops.rasterize import rasterization
from .backbone import Backbone, BackboneConfig
from .depth import (DepthConfig, DepthPredictor, depth_input_size, downsample_views,
                    upsample_depth)
from .gaussians import Gaussians
from .geometry import camera_centers, intrinsics_for_size, pixel_footprints, unproject_depth
from .heads import HEADS, HeadConfig, adjust_for_views, density_inputs
from .layout import cat_channels_last
from .lifting import LiftConfig, Lifter
from .unet import SparseUNet, SparseUNetConfig

PRESETS = ("cpu-small", "paper")


@dataclasses.dataclass
class VolSplatConfig:
    backbone: BackboneConfig = dataclasses.field(default_factory=BackboneConfig)
    depth: DepthConfig = dataclasses.field(default_factory=DepthConfig)
    lift: LiftConfig = dataclasses.field(default_factory=LiftConfig)
    unet_channels: Tuple[int, ...] = (32, 48, 64, 96)
    unet_norm: str = "group"
    head: HeadConfig = dataclasses.field(default_factory=HeadConfig)

    @classmethod
    def preset(cls, name: str = "cpu-small", head: str = "seed18") -> "VolSplatConfig":
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
        if head not in HEADS:
            raise ValueError(f"head must be one of {tuple(HEADS)}, got {head!r}")
        if name == "cpu-small":
            # 64 candidates and the NCC prior: depth that holds on photographs; Gaussians
            # anchored at their voxel's centroid (docs/experiments.md, "What moved the
            # numbers"); 0.05 voxels, ~2 pixels of a 128² view at 2.5 m, for the first full
            # stage (the shipped checkpoint finishes at 0.02: `train --voxel-size`).
            return cls(depth=DepthConfig(num_depths=64, ncc_prior=True),
                       lift=LiftConfig(voxel_size=0.05),
                       head=HeadConfig(kind=head, mean_anchor="centroid"))
        # the public VolSplat code's widths
        return cls(backbone=BackboneConfig(stem_channels=64, stage_channels=(64, 96, 128),
                                           feature_channels=128, attention_layers=6,
                                           attention_heads=4, window_size=8),
                   depth=DepthConfig(num_depths=128, cnn_channels=128, cnn_blocks=4,
                                     second_scale=True, second_num_depths=32,
                                     refine_channels=64),
                   lift=LiftConfig(channels=64, hidden=64, voxel_size=0.1),
                   unet_channels=(64, 128, 256, 512), unet_norm="batch",
                   head=HeadConfig(kind=head, hidden=128))


def load_model_config(d: dict, where: str = "model_config") -> VolSplatConfig:
    """A stored ``model_config`` (plain data) as a VolSplatConfig: see :mod:`volsplat_cl.config`
    (missing keys take their defaults, legacy keys are dropped, others refused)."""
    return restore(VolSplatConfig, d, where)


def _check_inputs(images, Ks, viewmats, near, far):
    sizes = {}
    check_tensor("images", images, ("B", "V", 3, "H", "W"), (torch.float32, torch.float64), sizes)
    check_tensor("Ks", Ks, ("B", "V", 3, 3), (torch.float32, torch.float64), sizes, finite=True)
    check_tensor("viewmats", viewmats, ("B", "V", 4, 4), (torch.float32, torch.float64), sizes,
                 finite=True)
    check_tensor("near", near, ("B",), (torch.float32, torch.float64), sizes, finite=True)
    check_tensor("far", far, ("B",), (torch.float32, torch.float64), sizes, finite=True)
    b, v, _, h, w = images.shape
    if v < 2:
        raise ValueError(f"images must hold at least 2 context views (V >= 2), got V={v}")
    if h % 4 or w % 4 or h < 16 or w < 16:
        raise ValueError(f"images must be at least 16x16 with H, W multiples of 4, got {h}x{w}")
    if not bool(((near > 0) & (far > near)).all()):
        raise ValueError(f"need 0 < near < far, got near={near.tolist()} far={far.tolist()}")
    det = torch.linalg.det(Ks.double())
    if not bool((det.abs() > 1e-12).all()):
        raise ValueError("Ks must be invertible intrinsics, got a singular K")
    rot_det = torch.linalg.det(viewmats[..., :3, :3].double())
    if not bool(((rot_det - 1).abs() < 1e-3).all()):
        raise ValueError("viewmats must be rigid world-to-camera transforms (rotation det 1), "
                         f"got rotation determinants {rot_det.flatten().tolist()[:4]}...")


class VolSplat(nn.Module):
    """Feed-forward voxel-aligned Gaussian splatting (or the pixel-aligned baseline)."""

    def __init__(self, config: Optional[VolSplatConfig] = None):
        super().__init__()
        self.config = cfg = config or VolSplatConfig()
        self.backbone = Backbone(cfg.backbone)
        half_ch = self.backbone.encoder.half_channels
        self.depth = DepthPredictor(cfg.backbone.feature_channels, half_ch, cfg.depth)
        self.lifter = Lifter(cfg.backbone.feature_channels, cfg.lift)
        c = self.lifter.out_channels
        self.head = HEADS[cfg.head.kind](c, cfg.head)
        self.unet = None
        if self.head.voxel_aligned:
            self.unet = SparseUNet(SparseUNetConfig(in_channels=c, channels=cfg.unet_channels,
                                                    levels=len(cfg.unet_channels),
                                                    norm=cfg.unet_norm))

    @classmethod
    def from_preset(cls, name: str = "cpu-small", head: str = "seed18") -> "VolSplat":
        return cls(VolSplatConfig.preset(name, head))

    def forward(self, images, Ks, viewmats, near, far, return_aux: bool = False,
                stage_timer: Optional[Callable[[str], ContextManager]] = None):
        """images [B,V,3,H,W] in [0,1], Ks [B,V,3,3] pixels, viewmats [B,V,4,4] world-to-camera,
        near/far [B] -> Gaussians (and, with ``return_aux``, a dict of intermediate results: the
        depth stage's outputs, "voxels" for voxel heads, and "head_fields", the head's own fields
        before the per-view-count adjustments of its config).

        ``stage_timer(name)``, if given, is entered around each stage (backbone, depth, lifting,
        U-Net, head): the inference commands report time per stage with it."""
        _check_inputs(images, Ks, viewmats, near, far)
        return self._forward(images, Ks, viewmats, near, far, return_aux, stage_timer or _no_timer)

    def predict_depth(self, images, Ks, viewmats, near, far) -> Dict[str, torch.Tensor]:
        """Backbone and depth stages only: depth [B,V,H,W], confidence, coarse depth (the
        depth-first training stage and depth evaluation need no Gaussians)."""
        _check_inputs(images, Ks, viewmats, near, far)
        return self._depth(images, None, Ks, viewmats, near, far)

    def _depth(self, images, features, Ks, viewmats, near, far) -> Dict[str, torch.Tensor]:
        """The depth stage on ``images`` and their backbone ``features`` (half, mono, fused;
        None: computed here where needed) or, where ``depth.input_min_side`` downsamples them,
        on the pooled images and their own features, its depth upsampled to the input's size."""
        H, W = images.shape[-2:]
        size = depth_input_size(self.config.depth, H, W)
        if size == (H, W):
            if features is None:
                features = self.backbone(images, viewmats)
            return self.depth(images, *features, Ks, viewmats, near, far)
        small = downsample_views(images, size)
        Ks_small = intrinsics_for_size(Ks, size, (H, W))
        d = self.depth(small, *self.backbone(small, viewmats), Ks_small, viewmats, near, far)
        return upsample_depth(d, (H, W))

    def _forward(self, images, Ks, viewmats, near, far, return_aux, stage):
        b, v, _, H, W = images.shape
        with stage("backbone"):
            half, mono, fused = self.backbone(images, viewmats)
        with stage("depth"):
            d = self._depth(images, (half, mono, fused), Ks, viewmats, near, far)
        aux: Dict[str, object] = dict(d)
        if not self.head.voxel_aligned:
            with stage("lifting"):
                pix = self.lifter.pixel_features(images, d["depth"], d["confidence"], fused,
                                                 near, far)
                depth = d["depth"].flatten(0, 1)
                points = unproject_depth(d["depth"], Ks, viewmats).flatten(0, 1)
                cam_centre = camera_centers(viewmats).flatten(0, 1)
                dirs = F.normalize(points - cam_centre[:, None, None], dim=-1)
                footprints = pixel_footprints(d["depth"], Ks).flatten(0, 1)
            with stage("head"):
                if self.head.cfg.density_inputs:
                    n = pix.shape[0]
                    dens = density_inputs(v, n, pix.dtype).view(n, 1, 1, 1).expand(n, 1, H, W)
                    pix = cat_channels_last([pix, dens])
                out = self.head(pix, images.flatten(0, 1), depth, points, dirs, footprints)
                aux["head_fields"] = out
                out = adjust_for_views(self.head.cfg, out, v)
                batch = torch.arange(b).repeat_interleave(v * H * W)
                g = Gaussians(batch_index=batch, batch_size=b, **out)
        else:
            with stage("lifting"):
                grid = self.lifter(images, d["depth"], d["confidence"], fused, Ks, viewmats,
                                   near, far)
            aux["voxels"] = grid
            if grid.num_voxels == 0:
                warnings.warn("VolSplat: the voxel grid is empty; no Gaussians", RuntimeWarning)
                aux["head_fields"] = self.head.empty(images.dtype)
                g = Gaussians(batch_index=torch.zeros(0, dtype=torch.int64), batch_size=b,
                              **aux["head_fields"])
            else:
                with stage("U-Net"):
                    refined = self.unet.refine(grid.feats, grid.coords)
                with stage("head"):
                    c = self.lifter.cfg.channels
                    voxel_rgb = grid.feats[:, c:c + 3]
                    anchors = (grid.mean_points if self.head.cfg.mean_anchor == "centroid"
                               else grid.centers())
                    if self.head.cfg.density_inputs:
                        refined = torch.cat([refined, density_inputs(
                            v, refined.shape[0], refined.dtype, grid.counts)], 1)
                    out = self.head(refined, anchors.to(refined.dtype), voxel_rgb,
                                    grid.voxel_size)
                    aux["head_fields"] = out
                    out = adjust_for_views(self.head.cfg, out, v)
                    g = Gaussians(batch_index=grid.coords[:, 0].long(), batch_size=b, **out)
        return (g, aux) if return_aux else g

    def render(self, gaussians: Gaussians, viewmats, Ks, height: int, width: int,
               backgrounds=None, render_mode: str = "RGB"):
        """Render each scene's Gaussians into its cameras: viewmats [B,C,4,4], Ks [B,C,3,3]
        -> (images [B,C,H,W,K], alphas [B,C,H,W,1]), K the channels of ``render_mode``."""
        return render(gaussians, viewmats, Ks, height, width, backgrounds, render_mode)


def _no_timer(name: str) -> ContextManager:
    return contextlib.nullcontext()


def render(gaussians: Gaussians, viewmats, Ks, height: int, width: int, backgrounds=None,
           render_mode: str = "RGB"):
    """Rasterize each scene b of ``gaussians`` into viewmats[b] / Ks[b] ([B,C,...]) in the
    rasterizer's ``render_mode``: "RGB" gives 3 channels, "D" / "ED" the depth, "RGB+D" /
    "RGB+ED" both (backgrounds [B,C,3] colour the RGB channels only)."""
    b, c = viewmats.shape[:2]
    channels = (3 if render_mode.startswith("RGB") else 0) + (1 if "D" in render_mode else 0)
    images, alphas = [], []
    for s in range(b):
        g = gaussians.scene(s) if gaussians.batch_size > 1 else gaussians
        bg = None if backgrounds is None else backgrounds[s]
        if g.num == 0:
            warnings.warn("render: no Gaussians in this scene; the image is the background",
                          RuntimeWarning)
            img = torch.zeros(c, height, width, channels, dtype=viewmats.dtype)
            if bg is not None and render_mode.startswith("RGB"):  # depth's background: 0
                img = img + F.pad(bg, (0, channels - 3))[:, None, None, :]
            images.append(img)
            alphas.append(torch.zeros(c, height, width, 1, dtype=viewmats.dtype))
            continue
        img, alpha, _ = rasterization(g.means, g.quats, g.scales, g.opacities, g.sh,
                                      viewmats[s], Ks[s], width, height, covars=g.covars,
                                      sh_degree=g.sh_degree, backgrounds=bg,
                                      render_mode=render_mode)
        images.append(img)
        alphas.append(alpha)
    return torch.stack(images), torch.stack(alphas)
