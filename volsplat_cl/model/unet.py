"""Sparse 3D U-Net over voxel features (the MinkowskiEngine U-Net of the public VolSplat code).

``SparseUNet`` refines voxel features V on their (b, i, j, k) coordinates and returns a residual R
on the same rows, so that V' = V + R. Levels: a 3x3x3 stem, then per level a stride-2
downsampling convolution and 3x3x3 blocks (the deepest level is the bottleneck), then per level a
stride-2 transposed convolution back onto the finer level's sites, concatenated with that
level's skip features and fused by a 3x3x3 block; a 1x1x1 head maps to the input width. Every
convolution is :func:`volsplat_cl.ops.sparse_conv3d`; layers at one resolution share their
coordinates object, so they share one cached kernel map (the transposed maps are the adjoints of
the downsampling maps).
"""
from __future__ import annotations

import dataclasses
import math
from typing import List, Optional, Tuple

import torch
from torch import nn

from ..ops.sparse_conv import sparse_conv3d


@dataclasses.dataclass
class SparseUNetConfig:
    """Widths and layers of :class:`SparseUNet` (small CPU defaults; ``paper()`` for full size)."""

    in_channels: int = 32
    channels: Tuple[int, ...] = (16, 32, 64, 128)
    levels: int = 4
    kernel_size: int = 3
    down_kernel_size: int = 2      # stride-2 down/up sampling kernels
    blocks_per_level: int = 1      # 3x3x3 conv-norm-act blocks after each downsampling
    norm: str = "batch"            # "batch" | "group" | "none"
    groups: int = 8                # for norm="group"
    activation: str = "relu"       # "relu" | "leaky_relu" | "gelu" | "silu"

    def __post_init__(self):
        self.channels = tuple(int(c) for c in self.channels)
        if len(self.channels) != self.levels:
            raise ValueError(f"channels must list one width per level (levels={self.levels}), "
                             f"got {list(self.channels)}")
        if self.levels < 1 or any(c < 1 for c in self.channels) or self.in_channels < 1:
            raise ValueError(f"levels, channels and in_channels must be positive, got "
                             f"levels={self.levels}, channels={list(self.channels)}, "
                             f"in_channels={self.in_channels}")
        if self.norm not in ("batch", "group", "none"):
            raise ValueError(f"norm must be 'batch', 'group' or 'none', got {self.norm!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got "
                             f"{self.activation!r}")

    @classmethod
    def paper(cls, in_channels: int, **overrides) -> "SparseUNetConfig":
        """The public VolSplat widths: 3x3x3 kernels, 64/128/256/512 channels."""
        return cls(in_channels=in_channels, channels=(64, 128, 256, 512), levels=4, **overrides)


_ACTIVATIONS = {"relu": nn.ReLU, "leaky_relu": lambda: nn.LeakyReLU(0.1), "gelu": nn.GELU,
                "silu": nn.SiLU}


class SparseConv(nn.Module):
    """A sparse 3D convolution; weight [k^3, Cin, Cout] initialised like torch.nn.Conv3d."""

    transposed = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3,
                 stride: int = 1, bias: bool = True):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def _torch_weight_shape(self) -> List[int]:
        k = self.kernel_size
        return [self.out_channels, self.in_channels, k, k, k]

    def reset_parameters(self) -> None:
        # torch's Conv3d / ConvTranspose3d init on their own weight layout, then permuted to
        # [k^3, Cin, Cout]: the same distribution (fan_in = weight.size(1) * k^3) as torch.
        w = torch.empty(self._torch_weight_shape())
        nn.init.kaiming_uniform_(w, a=math.sqrt(5))
        fan_in = w.shape[1] * self.kernel_size ** 3
        with torch.no_grad():
            self.weight.copy_(self._to_sparse_layout(w))
            if self.bias is not None:
                bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
                nn.init.uniform_(self.bias, -bound, bound)

    def _to_sparse_layout(self, w: torch.Tensor) -> torch.Tensor:
        # Conv3d weight [Cout, Cin, kx, ky, kz] -> [k^3, Cin, Cout], k row-major over (x, y, z)
        return w.permute(2, 3, 4, 1, 0).reshape(-1, self.in_channels, self.out_channels)

    def forward(self, feats: torch.Tensor, coords: torch.Tensor,
                out_coords: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        return sparse_conv3d(feats, coords, self.weight, self.bias, self.kernel_size, self.stride,
                             self.transposed, out_coords)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, bias={self.bias is not None}")


class SparseConvTranspose(SparseConv):
    """Transposed sparse convolution onto given finer ``out_coords``; initialised like
    torch.nn.ConvTranspose3d (weight [Cin, Cout, k, k, k], fan_in from Cout)."""

    transposed = True

    def _torch_weight_shape(self) -> List[int]:
        k = self.kernel_size
        return [self.in_channels, self.out_channels, k, k, k]

    def _to_sparse_layout(self, w: torch.Tensor) -> torch.Tensor:
        return w.permute(2, 3, 4, 0, 1).reshape(-1, self.in_channels, self.out_channels)


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the active rows (the rows of feats [M, C] are the batch)."""

    def forward(self, feats: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return super().forward(feats)


class SparseGroupNorm(nn.Module):
    """GroupNorm over the active rows of each batch element (coords[:, 0])."""

    def __init__(self, channels: int, groups: int, eps: float = 1e-5):
        super().__init__()
        if channels % groups:
            raise ValueError(f"channels ({channels}) must be a multiple of groups ({groups})")
        self.groups, self.eps = groups, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, feats: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        m, c = feats.shape
        if m == 0:
            return feats * self.weight + self.bias
        scene = coords[:, 0]
        if bool((scene == scene[0]).all()):
            # one scene (inference): column reductions and one fused multiply-add per row; the
            # scatter form below took 0.4 s of the U-Net's 1.7 s at 6 views of 256² (296k
            # voxels). Per-channel mean and centred variance first (torch's var_mean over a
            # [M, G, C/G] view's dims 0 and 2 was 2.5x slower at 292k x 32), then each group's
            # from its channels' (equal counts): the mean of their means, and the mean of their
            # variances plus the variance of their means.
            per = c // self.groups
            mean_c = feats.mean(0)
            centred = feats - mean_c
            # squared in place where autograd does not keep it (inference: one [M, C] pass
            # and buffer fewer, 22 -> 14 ms at 374k x 32)
            grad = torch.is_grad_enabled() and feats.requires_grad
            var_c = (centred.square() if grad else centred.square_()).mean(0).view(self.groups, per)
            mean_gc = mean_c.view(self.groups, per)
            mean = mean_gc.mean(1)
            var = var_c.mean(1) + torch.square(mean_gc - mean[:, None]).mean(1)
            scale = torch.rsqrt(var + self.eps).repeat_interleave(per) * self.weight
            return torch.addcmul(self.bias - mean.repeat_interleave(per) * scale, feats, scale)
        _, batch = torch.unique(scene, return_inverse=True)
        nb = int(batch.max()) + 1
        x = feats.reshape(m, self.groups, c // self.groups)
        rows = torch.zeros(nb, dtype=feats.dtype).index_add_(0, batch, feats.new_ones(m))
        count = (rows * (c // self.groups))[:, None]
        mean = torch.zeros(nb, self.groups, dtype=feats.dtype).index_add(0, batch, x.sum(2)) / count
        centred = x - mean[batch][:, :, None]
        var = torch.zeros(nb, self.groups, dtype=feats.dtype).index_add(
            0, batch, (centred * centred).sum(2)) / count
        y = centred * torch.rsqrt(var[batch][:, :, None] + self.eps)
        return y.reshape(m, c) * self.weight + self.bias


class ConvNormAct(nn.Module):
    """sparse conv -> norm over active rows -> activation."""

    def __init__(self, conv: SparseConv, cfg: SparseUNetConfig):
        super().__init__()
        self.conv = conv
        c = conv.out_channels
        if cfg.norm == "batch":
            self.norm = SparseBatchNorm(c)
        elif cfg.norm == "group":
            self.norm = SparseGroupNorm(c, math.gcd(cfg.groups, c))
        else:
            self.norm = None
        self.act = _ACTIVATIONS[cfg.activation]()

    def forward(self, feats, coords, out_coords=None):
        x, c = self.conv(feats, coords, out_coords)
        if self.norm is not None:
            x = self.norm(x, c)
        return self.act(x), c


class SparseUNet(nn.Module):
    """Sparse U-Net residual: ``R = unet(V, coords)`` on the input rows; refine with V + R.

    ``SparseUNet(SparseUNetConfig(...))`` or ``SparseUNet(in_channels=..., channels=[...],
    levels=4, ...)`` (keywords override the config's fields).
    """

    def __init__(self, config: Optional[SparseUNetConfig] = None, **overrides):
        super().__init__()
        if config is None:
            if "channels" in overrides and "levels" not in overrides:
                overrides["levels"] = len(overrides["channels"])
            config = SparseUNetConfig(**overrides)
        elif overrides:
            config = dataclasses.replace(config, **overrides)
        self.config = cfg = config
        ch, k, kd = cfg.channels, cfg.kernel_size, cfg.down_kernel_size

        def block(cin, cout):
            return ConvNormAct(SparseConv(cin, cout, k), cfg)

        self.stem = block(cfg.in_channels, ch[0])
        self.down = nn.ModuleList()
        self.encoders = nn.ModuleList()
        for lvl in range(1, cfg.levels):
            self.down.append(ConvNormAct(SparseConv(ch[lvl - 1], ch[lvl], kd, 2), cfg))
            self.encoders.append(nn.ModuleList(block(ch[lvl], ch[lvl])
                                               for _ in range(cfg.blocks_per_level)))
        self.up = nn.ModuleList()
        self.decoders = nn.ModuleList()
        for lvl in range(1, cfg.levels):
            self.up.append(ConvNormAct(SparseConvTranspose(ch[lvl], ch[lvl - 1], kd, 2), cfg))
            self.decoders.append(block(2 * ch[lvl - 1], ch[lvl - 1]))
        self.head = SparseConv(ch[0], cfg.in_channels, 1)

    def forward(self, feats: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """feats [M, in_channels], coords [M, 4] int32 (b, i, j, k) -> residual R, same shape."""
        if feats.dim() != 2 or feats.shape[1] != self.config.in_channels:
            raise ValueError(f"feats must have shape [M, {self.config.in_channels}], got "
                             f"{list(feats.shape)}")
        x, c = self.stem(feats, coords)
        skips: List[Tuple[torch.Tensor, torch.Tensor]] = [(x, c)]
        for down, blocks in zip(self.down, self.encoders):
            x, c = down(x, c)
            for blk in blocks:
                x, c = blk(x, c)
            skips.append((x, c))
        for lvl in range(self.config.levels - 1, 0, -1):
            skip_x, skip_c = skips[lvl - 1]
            x, c = self.up[lvl - 1](x, c, skip_c)
            x, c = self.decoders[lvl - 1](torch.cat([x, skip_x], 1), c)
        residual, _ = self.head(x, c)
        return residual

    def refine(self, feats: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """V' = V + R."""
        return feats + self.forward(feats, coords)


__all__ = ["ConvNormAct", "SparseBatchNorm", "SparseConv", "SparseConvTranspose",
           "SparseGroupNorm", "SparseUNet", "SparseUNetConfig"]
