"""Lifting: per-pixel features -> every pixel unprojected at its depth -> voxel_scatter_mean
into the sparse grid (the OpenCL op)."""
from __future__ import annotations

import dataclasses

import torch
from torch import nn

from ..ops.voxel import VoxelGrid, voxel_scatter_mean
from .geometry import pixel_footprints, unproject_depth
from .layout import cat_channels_last, upsample_channels_last


@dataclasses.dataclass
class LiftConfig:
    channels: int = 32         # learned per-pixel feature width (RGB and confidence are appended)
    hidden: int = 32
    voxel_size: float = 0.1    # world units
    # 0: voxel_size at every input size. Else the short side (pixels) at which voxel_size
    # holds: an input whose short side is s gets voxel_size * voxel_size_side / s, so that a
    # voxel spans as many pixel footprints (depth / focal) as in training when the same view
    # comes at another resolution (the shipped sh38 trained 0.02 at 128²: 0.01 at 256²).
    voxel_size_side: int = 0
    # 0: off. Else the edge is at most this many median pixel footprints (depth / focal over
    # every pixel of the batch's views, the depth detached): a scene seen from close up, whose
    # points the edge above would fuse several to a voxel, gets finer voxels; others keep it.
    voxel_footprints: float = 0.0

    def __post_init__(self):
        if not self.voxel_size > 0 or self.voxel_size_side < 0:
            raise ValueError(f"lift voxel_size must be positive and voxel_size_side 0 (fixed) or "
                             f"positive, got {self.voxel_size} and {self.voxel_size_side}")
        if not self.voxel_footprints >= 0:
            raise ValueError(f"lift voxel_footprints must be 0 (off) or positive, got "
                             f"{self.voxel_footprints}")

    def voxel_size_for(self, height: int, width: int) -> float:
        """The voxel edge (world units) for an input of height x width."""
        if not self.voxel_size_side:
            return self.voxel_size
        return self.voxel_size * self.voxel_size_side / min(height, width)

    def voxel_size_at(self, depth: torch.Tensor, Ks: torch.Tensor) -> float:
        """The voxel edge for views of ``depth`` [B,V,H,W] with intrinsics ``Ks`` [B,V,3,3]:
        :meth:`voxel_size_for` their size, capped at ``voxel_footprints`` median footprints."""
        edge = self.voxel_size_for(*depth.shape[-2:])
        if self.voxel_footprints:
            footprint = float(pixel_footprints(depth.detach(), Ks).median())
            edge = min(edge, self.voxel_footprints * footprint)
        return edge


class PixelFeatureRegressor(nn.Module):
    """conv([RGB, normalised inverse depth, confidence, upsampled features]) -> features."""

    def __init__(self, feat_channels: int, cfg: LiftConfig):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3 + 1 + 1 + feat_channels, cfg.hidden, 3, 1, 1),
                                 nn.GELU(), nn.Conv2d(cfg.hidden, cfg.channels, 3, 1, 1))

    def forward(self, rgb, inv_depth_n, conf, feats):
        return self.net(cat_channels_last([rgb, inv_depth_n, conf, feats]))


class Lifter(nn.Module):
    def __init__(self, feat_channels: int, cfg: LiftConfig):
        super().__init__()
        self.cfg = cfg
        self.regressor = PixelFeatureRegressor(feat_channels, cfg)

    @property
    def out_channels(self) -> int:
        return self.cfg.channels + 4

    def pixel_features(self, images, depth, confidence, fused, near, far):
        """[B*V, C+4, H, W] channels-last: learned features, then RGB and confidence (kept
        verbatim so the voxel mean carries the mean input colour the heads use)."""
        b, v, _, H, W = images.shape
        rgb = images.flatten(0, 1)
        inv_near = (1.0 / near).repeat_interleave(v)[:, None, None, None].to(depth.dtype)
        inv_far = (1.0 / far).repeat_interleave(v)[:, None, None, None].to(depth.dtype)
        inv_n = ((1.0 / depth.flatten(0, 1)[:, None]) - inv_far) / (inv_near - inv_far)
        conf = confidence.flatten(0, 1)[:, None]
        feats = upsample_channels_last(fused.flatten(0, 1), (H, W))
        learned = self.regressor(rgb, inv_n, conf, feats)
        return cat_channels_last([learned, rgb, conf])

    def forward(self, images, depth, confidence, fused, Ks, viewmats, near, far) -> VoxelGrid:
        """The voxel grid of every pixel's features; its ``mean_points`` (the voxels' centroids)
        carry the gradient back to the depth."""
        b, v, _, H, W = images.shape
        pix = self.pixel_features(images, depth, confidence, fused, near, far)
        c = pix.shape[1]
        points = unproject_depth(depth, Ks, viewmats).reshape(-1, 3)
        feats = pix.view(b, v, c, H, W).permute(0, 1, 3, 4, 2).reshape(-1, c)
        batch = torch.arange(b).repeat_interleave(v * H * W)
        return voxel_scatter_mean(points, feats, self.cfg.voxel_size_at(depth, Ks), batch_index=batch)
