"""Gaussian heads: one Gaussian per occupied voxel (``seed18``, ``sh38``) or per pixel
(``pixel_aligned``, the MVSplat-style baseline).

A head is one class and one ``HEADS`` entry (``@register_head``): it says whether it is
voxel-aligned (fed the U-Net's voxel features) or pixel-aligned (fed per-pixel features), maps its
features to the fields of :class:`~volsplat_cl.model.gaussians.Gaussians`, and owns its empty case
(the fields of zero Gaussians, for a scene whose voxel grid is empty)."""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, Dict, Optional, Tuple, Type

import torch
import torch.nn.functional as F
from torch import nn

from ..gaussian_math import rgb_to_sh0

HEADS: Dict[str, Type["GaussianHead"]] = {}
MEAN_ANCHORS = ("center", "centroid")


def register_head(name: str) -> Callable[[Type["GaussianHead"]], Type["GaussianHead"]]:
    def add(cls):
        if name in HEADS:
            raise ValueError(f"a Gaussian head named {name!r} is registered already")
        cls.kind = name
        HEADS[name] = cls
        return cls
    return add


@dataclasses.dataclass
class HeadConfig:
    kind: str = "seed18"
    hidden: int = 64
    offset_range: float = 3.0    # r = offset_range * voxel_size (the paper's r = 3 v_s)
    min_scale: float = 1e-3      # in voxel sizes (or pixel footprints): keeps Σ well conditioned
    sh_degree: int = 2
    # Where a voxel's Gaussian sits before its learned offset: "center" (the paper's voxel
    # centre) or "centroid" (the mean of the voxel's points, differentiable through the depth:
    # no quantisation to the grid, and the renders' gradient reaches the depth as it does for
    # the pixel-aligned head).
    mean_anchor: str = "center"
    # The head also reads how densely the context views cover what it renders: log(V / 2) of
    # the V context views, and for voxel heads log of the voxel's point count. Without it a
    # head sizes its Gaussians for the mix of view counts it trained on: trained on 2 to 6
    # views, the 128² pair rendered 2 views best with its Gaussians 1.3x larger and 6 views
    # as they were (docs/experiments.md, "The Gaussians' size by the number of context views").
    density_inputs: bool = False
    # Multipliers of the Gaussians' scales by the number of context views V: entry i for
    # V = i + 2, the last for more views; () for none. A head trained on a mix of view counts
    # sizes its Gaussians for the mix; tools/calibrate_view_scales.py fits these to the
    # training loss on training examples of each count.
    view_scales: Tuple[float, ...] = ()
    # Opacity powers by the number of context views, indexed as view_scales: each opacity o
    # becomes 1 - (1 - o)^p, the opacity of p copies composited (p > 1 more opaque); () for
    # none. Fitted with the view scales, jointly (tools/calibrate_view_scales.py).
    view_opacities: Tuple[float, ...] = ()
    # Weights of the learned DC colour residual by the number of context views, indexed as
    # view_scales: the DC becomes the input colour's plus w x the residual (0: the input colour
    # alone; 1: as trained); () for 1. Trained with photometric augmentation of the context views
    # only, the residual learns to undo a colour jitter that clean inputs do not have. Heads
    # without a residual (seed18) ignore it. Fitted with the others.
    view_colour_residuals: Tuple[float, ...] = ()

    def __post_init__(self):
        if self.kind not in HEADS:
            raise ValueError(f"head kind must be one of {tuple(HEADS)}, got {self.kind!r}")
        for name, zero_ok in (("view_scales", False), ("view_opacities", False),
                              ("view_colour_residuals", True)):
            values = tuple(float(f) for f in getattr(self, name))
            if not all(math.isfinite(f) and (f >= 0 if zero_ok else f > 0) for f in values):
                wanted = "numbers >= 0" if zero_ok else "positive numbers"
                raise ValueError(f"head {name} must be {wanted}, got {values}")
            setattr(self, name, values)
        if self.mean_anchor not in MEAN_ANCHORS:
            raise ValueError(f"head mean_anchor must be one of {MEAN_ANCHORS}, got "
                             f"{self.mean_anchor!r}")


class GaussianHead(nn.Module):
    kind: str = ""
    voxel_aligned: bool = True

    def __init__(self, cfg: HeadConfig):
        super().__init__()
        self.cfg = cfg

    def empty(self, dtype: torch.dtype) -> Dict[str, torch.Tensor]:
        """The fields of zero Gaussians of this head (scales + quaternions)."""
        k = (self.cfg.sh_degree + 1) ** 2
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        return dict(means=z(0, 3), opacities=z(0), sh=z(0, k, 3), scales=z(0, 3), quats=z(0, 4))


def density_input_count(enabled: bool, voxel_aligned: bool) -> int:
    """Input channels a head reads beyond the features with ``HeadConfig.density_inputs``
    ``enabled``: log(V / 2), and for voxel heads log(points in the voxel)."""
    return (1 + int(voxel_aligned)) if enabled else 0


def density_inputs(views: int, rows: int, dtype: torch.dtype,
                   counts: Optional[torch.Tensor] = None) -> torch.Tensor:
    """[rows, 1 or 2]: log(views / 2), then log(counts) where given (both 0 for 2 views and
    single-point voxels)."""
    cols = [torch.full((rows, 1), math.log(views / 2.0), dtype=dtype)]
    if counts is not None:
        cols.append(counts.to(dtype).clamp_min(1).log()[:, None])
    return torch.cat(cols, 1)


def _for_views(values: Tuple[float, ...], views: int) -> float:
    """The entry of a per-view-count tuple (V = 2, 3, ..., the last for more) for ``views``
    context views; 1 for an empty tuple."""
    if not values:
        return 1.0
    return values[min(max(views, 2) - 2, len(values) - 1)]


def adjust_gaussians(fields: Dict[str, torch.Tensor], scale: float = 1.0,
                     opacity_power: float = 1.0,
                     colour_residual: float = 1.0) -> Dict[str, torch.Tensor]:
    """A head's output with every Gaussian ``scale`` times as large (scales, or covariances by
    its square), every opacity o as 1 - (1 - o)^opacity_power, and its DC colour as the input
    colour's plus ``colour_residual`` x the learned residual. ``fields["sh_input"]`` ([M,3], the
    input colour's DC, where the head has a residual) is consumed: the result holds Gaussian
    fields only."""
    out = dict(fields)
    base = out.pop("sh_input", None)
    if colour_residual != 1.0 and base is not None:
        sh = out["sh"]
        dc = base + colour_residual * (sh[:, 0] - base)
        out["sh"] = torch.cat([dc[:, None], sh[:, 1:]], 1)
    if scale != 1.0:
        if "scales" in out:
            out["scales"] = out["scales"] * scale
        if "covars" in out:
            out["covars"] = out["covars"] * scale ** 2
    if opacity_power != 1.0:
        # log1p keeps small opacities exact; the clamp keeps the gradient finite at o = 1
        o = out["opacities"].clamp(max=1.0 - 1e-6)
        out["opacities"] = -torch.expm1(opacity_power * torch.log1p(-o))
    return out


def adjust_for_views(cfg: HeadConfig, fields: Dict[str, torch.Tensor],
                     views: int) -> Dict[str, torch.Tensor]:
    """``fields`` with the view scale, opacity power and colour residual weight of ``cfg`` for
    ``views`` context views."""
    return adjust_gaussians(fields, _for_views(cfg.view_scales, views),
                            _for_views(cfg.view_opacities, views),
                            _for_views(cfg.view_colour_residuals, views))


def add_density_inputs(weights: Dict[str, torch.Tensor], kind: str,
                       prefix: str = "head.") -> Dict[str, torch.Tensor]:
    """A trained model's weights for the same model with ``head.density_inputs`` on: the head's
    first layer gains zero weights for the new input channels (its last ones), so the model
    computes what it computed before until training moves them."""
    cls = HEADS[kind]
    name = f"{prefix}{'net' if not cls.voxel_aligned else 'mlp'}.0.weight"
    if name not in weights:
        raise ValueError(f"no {name} in these weights: not a volsplat-cl {kind} head")
    w = weights[name]
    extra = density_input_count(True, cls.voxel_aligned)
    out = dict(weights)
    out[name] = torch.cat([w, w.new_zeros(w.shape[0], extra, *w.shape[2:])], 1)
    return out


def _unit_quats(raw: torch.Tensor) -> torch.Tensor:
    q = raw + torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=raw.dtype)
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)


class _VoxelHead(GaussianHead):
    """Per-voxel MLP -> ``out_dims`` numbers per voxel."""

    out_dims = 0

    def __init__(self, in_channels: int, cfg: HeadConfig):
        super().__init__(cfg)
        extra = density_input_count(cfg.density_inputs, True)
        self.mlp = nn.Sequential(nn.Linear(in_channels + extra, cfg.hidden), nn.GELU(),
                                 nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(),
                                 nn.Linear(cfg.hidden, self.out_dims))
        # Start from centred, half-voxel-sized, semi-transparent Gaussians with no
        # view-dependent colour: training then moves away from a sensible splat.
        last = self.mlp[-1]
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)

    def _means(self, offset, anchors, voxel_size):
        return anchors + self.cfg.offset_range * voxel_size * (torch.sigmoid(offset) - 0.5)


@register_head("seed18")
class Seed18Head(_VoxelHead):
    """offset 3, opacity 1, covariance 6 (Cholesky factor L, positive diagonal, Σ = L Lᵀ),
    colour 8 (degree-1 and degree-2 SH of a view-dependent term shared by R, G, B; the DC colour
    is the voxel's mean input RGB)."""

    out_dims = 18

    def forward(self, feats: torch.Tensor, anchors: torch.Tensor, voxel_rgb: torch.Tensor,
                voxel_size: float):
        """feats [M,C], anchors [M,3] (voxel centres or centroids, ``HeadConfig.mean_anchor``),
        voxel_rgb [M,3] mean input colour."""
        offset, opacity, chol, colour = self.mlp(feats).split([3, 1, 6, 8], dim=-1)
        m = feats.shape[0]
        # L = v_s * (diag(softplus(d) + min) + strictly-lower part): SPD by construction.
        diag = (F.softplus(chol[:, :3] + 0.5413) + self.cfg.min_scale) * voxel_size  # softplus(.5413)=1
        lower = chol[:, 3:] * voxel_size
        L = torch.diag_embed(diag * 0.5)
        rows, cols = torch.tensor([1, 2, 2]), torch.tensor([0, 0, 1])
        L = L.index_put((torch.arange(m)[:, None], rows[None], cols[None]), lower * 0.5)
        sh0 = rgb_to_sh0(voxel_rgb.clamp(0, 1))
        sh = torch.cat([sh0[:, None, :], colour[:, :, None].expand(m, 8, 3)], 1)
        return dict(means=self._means(offset, anchors, voxel_size),
                    opacities=torch.sigmoid(opacity.squeeze(-1)),
                    covars=L @ L.transpose(-1, -2), sh=sh)

    def empty(self, dtype: torch.dtype) -> Dict[str, torch.Tensor]:
        k = (self.cfg.sh_degree + 1) ** 2
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        return dict(means=z(0, 3), opacities=z(0), sh=z(0, k, 3), covars=z(0, 3, 3))


@register_head("sh38")
class SH38Head(_VoxelHead):
    """The public VolSplat code's head: opacity 1, offset 3, scale 3, quaternion 4, degree-2 SH
    RGB 27 (the DC as a residual on the voxel's mean input RGB)."""

    out_dims = 38

    def forward(self, feats: torch.Tensor, anchors: torch.Tensor, voxel_rgb: torch.Tensor,
                voxel_size: float):
        opacity, offset, scale, quat, sh = self.mlp(feats).split([1, 3, 3, 4, 27], dim=-1)
        scales = (F.softplus(scale + 0.5413) + self.cfg.min_scale) * voxel_size * 0.5
        sh = sh.view(feats.shape[0], 9, 3)
        sh0 = rgb_to_sh0(voxel_rgb.clamp(0, 1))
        sh = torch.cat([sh[:, :1] + sh0[:, None], sh[:, 1:]], 1)
        return dict(means=self._means(offset, anchors, voxel_size),
                    opacities=torch.sigmoid(opacity.squeeze(-1)), scales=scales,
                    quats=_unit_quats(quat), sh=sh, sh_input=sh0)


@register_head("pixel_aligned")
class PixelAlignedHead(GaussianHead):
    """One Gaussian per pixel from per-pixel features (MVSplat-style baseline): the mean is the
    pixel unprojected at its predicted depth plus a small learned shift along the ray, scales in
    units of the pixel's footprint (depth / focal)."""

    voxel_aligned = False

    def __init__(self, in_channels: int, cfg: HeadConfig):
        super().__init__(cfg)
        extra = density_input_count(cfg.density_inputs, False)
        self.net = nn.Sequential(nn.Conv2d(in_channels + extra, cfg.hidden, 3, 1, 1), nn.GELU(),
                                 nn.Conv2d(cfg.hidden, cfg.hidden, 3, 1, 1), nn.GELU(),
                                 nn.Conv2d(cfg.hidden, 1 + 1 + 3 + 4 + 27, 1))
        nn.init.normal_(self.net[-1].weight, std=1e-3)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feats, rgb, depth, points, rays_dir, footprint):
        """feats [N,C,H,W], rgb [N,3,H,W], depth [N,H,W], points [N,H,W,3] world points at the
        depth, rays_dir [N,H,W,3] unit world ray directions, footprint [N,H,W] depth/focal."""
        out = self.net(feats).permute(0, 2, 3, 1).reshape(-1, 36)
        opacity, shift, scale, quat, sh = out.split([1, 1, 3, 4, 27], dim=-1)
        fp = footprint.reshape(-1, 1)
        means = points.reshape(-1, 3) + torch.tanh(shift) * 2.0 * fp * rays_dir.reshape(-1, 3)
        scales = (F.softplus(scale + 0.5413) + self.cfg.min_scale) * fp
        sh0 = rgb_to_sh0(rgb.permute(0, 2, 3, 1).reshape(-1, 3).clamp(0, 1))
        sh = sh.view(-1, 9, 3)
        sh = torch.cat([sh[:, :1] + sh0[:, None], sh[:, 1:]], 1)
        return dict(means=means, opacities=torch.sigmoid(opacity.squeeze(-1)), scales=scales,
                    quats=_unit_quats(quat), sh=sh, sh_input=sh0)
