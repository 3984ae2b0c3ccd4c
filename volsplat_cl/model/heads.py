"""Gaussian heads: one Gaussian per occupied voxel (``seed18``, ``sh38``) or per pixel
(``pixel_aligned``, the MVSplat-style baseline)."""
from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from ..gaussian_math import rgb_to_sh0

HEAD_KINDS = ("seed18", "sh38", "pixel_aligned")
_OUT_DIMS = {"seed18": 18, "sh38": 38, "pixel_aligned": 38}


@dataclasses.dataclass
class HeadConfig:
    kind: str = "seed18"
    hidden: int = 64
    offset_range: float = 3.0    # r = offset_range * voxel_size (the paper's r = 3 v_s)
    min_scale: float = 1e-3      # in voxel sizes (or pixel footprints): keeps Σ well conditioned
    sh_degree: int = 2

    def __post_init__(self):
        if self.kind not in HEAD_KINDS:
            raise ValueError(f"head kind must be one of {HEAD_KINDS}, got {self.kind!r}")


class VoxelGaussianHead(nn.Module):
    """Per-voxel MLP -> one Gaussian per voxel.

    ``seed18``: offset 3, opacity 1, covariance 6 (Cholesky factor L, positive diagonal,
    Σ = L Lᵀ), colour 8 (degree-1 and degree-2 SH of a view-dependent term shared by R, G, B;
    the DC colour is the voxel's mean input RGB). ``sh38``: opacity 1, offset 3, scale 3,
    quaternion 4, degree-2 SH RGB 27 (the DC as a residual on the mean input RGB).
    """

    def __init__(self, in_channels: int, cfg: HeadConfig):
        super().__init__()
        if cfg.kind not in ("seed18", "sh38"):
            raise ValueError(f"VoxelGaussianHead takes seed18 or sh38, got {cfg.kind!r}")
        self.cfg = cfg
        self.mlp = nn.Sequential(nn.Linear(in_channels, cfg.hidden), nn.GELU(),
                                 nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(),
                                 nn.Linear(cfg.hidden, _OUT_DIMS[cfg.kind]))
        # Start from centred, half-voxel-sized, semi-transparent Gaussians with no
        # view-dependent colour: training then moves away from a sensible splat.
        last = self.mlp[-1]
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)

    def forward(self, feats: torch.Tensor, centers: torch.Tensor, voxel_rgb: torch.Tensor,
                voxel_size: float):
        """feats [M,C], centers [M,3] voxel centres, voxel_rgb [M,3] mean input colour."""
        cfg = self.cfg
        out = self.mlp(feats)
        r = cfg.offset_range * voxel_size
        if cfg.kind == "seed18":
            offset, opacity, chol, colour = out.split([3, 1, 6, 8], dim=-1)
        else:
            opacity, offset, scale, quat, sh = out.split([1, 3, 3, 4, 27], dim=-1)
        means = centers + r * (torch.sigmoid(offset) - 0.5)
        opacities = torch.sigmoid(opacity.squeeze(-1))
        sh0 = rgb_to_sh0(voxel_rgb.clamp(0, 1))
        m = feats.shape[0]
        if cfg.kind == "seed18":
            # L = v_s * (diag(softplus(d) + min) + strictly-lower part): SPD by construction.
            diag = (F.softplus(chol[:, :3] + 0.5413) + cfg.min_scale) * voxel_size  # softplus(.5413)=1
            lower = chol[:, 3:] * voxel_size
            L = torch.diag_embed(diag * 0.5)
            rows, cols = torch.tensor([1, 2, 2]), torch.tensor([0, 0, 1])
            L = L.index_put((torch.arange(m)[:, None], rows[None], cols[None]), lower * 0.5)
            covars = L @ L.transpose(-1, -2)
            view_dep = colour[:, :, None].expand(m, 8, 3)
            sh = torch.cat([sh0[:, None, :], view_dep], 1)
            return dict(means=means, opacities=opacities, covars=covars, sh=sh)
        scales = (F.softplus(scale + 0.5413) + cfg.min_scale) * voxel_size * 0.5
        quats = quat + torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=quat.dtype)
        quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        sh = sh.view(m, 9, 3)
        sh = torch.cat([sh[:, :1] + sh0[:, None], sh[:, 1:]], 1)
        return dict(means=means, opacities=opacities, scales=scales, quats=quats, sh=sh)


class PixelGaussianHead(nn.Module):
    """One Gaussian per pixel from per-pixel features (MVSplat-style baseline): the mean is the
    pixel unprojected at its predicted depth plus a small learned shift along the ray, scales in
    units of the pixel's footprint (depth / focal)."""

    def __init__(self, in_channels: int, cfg: HeadConfig):
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(nn.Conv2d(in_channels, cfg.hidden, 3, 1, 1), nn.GELU(),
                                 nn.Conv2d(cfg.hidden, cfg.hidden, 3, 1, 1), nn.GELU(),
                                 nn.Conv2d(cfg.hidden, 1 + 1 + 3 + 4 + 27, 1))
        nn.init.normal_(self.net[-1].weight, std=1e-3)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feats, rgb, depth, points, rays_dir, footprint):
        """feats [N,C,H,W], rgb [N,3,H,W], depth [N,H,W], points [N,H,W,3] world points at the
        depth, rays_dir [N,H,W,3] unit world ray directions, footprint [N,H,W] depth/focal."""
        cfg = self.cfg
        out = self.net(feats).permute(0, 2, 3, 1).reshape(-1, 36)
        opacity, shift, scale, quat, sh = out.split([1, 1, 3, 4, 27], dim=-1)
        fp = footprint.reshape(-1, 1)
        means = points.reshape(-1, 3) + torch.tanh(shift) * 2.0 * fp * rays_dir.reshape(-1, 3)
        scales = (F.softplus(scale + 0.5413) + cfg.min_scale) * fp
        quats = quat + torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=quat.dtype)
        quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        sh0 = rgb_to_sh0(rgb.permute(0, 2, 3, 1).reshape(-1, 3).clamp(0, 1))
        sh = sh.view(-1, 9, 3)
        sh = torch.cat([sh[:, :1] + sh0[:, None], sh[:, 1:]], 1)
        return dict(means=means, opacities=torch.sigmoid(opacity.squeeze(-1)), scales=scales,
                    quats=quats, sh=sh)
