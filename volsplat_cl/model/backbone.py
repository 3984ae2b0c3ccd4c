"""Image features: a small ResNet to stride 4, then cross-view attention in Swin-style local
windows, each view attending to itself and to its nearest views (MVSplat / VolSplat)."""
from __future__ import annotations

import dataclasses
from typing import Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .geometry import nearest_views


@dataclasses.dataclass
class BackboneConfig:
    stem_channels: int = 32          # 7x7 stride-2 stem
    stage_channels: Tuple[int, ...] = (32, 64)  # residual stages; the last runs at stride 4
    blocks_per_stage: int = 2
    feature_channels: int = 64       # output width (attention d_model)
    attention_layers: int = 2
    attention_heads: int = 4
    window_size: int = 8             # in stride-4 feature pixels
    num_neighbours: int = 2          # each view attends to its 2 nearest views
    mlp_ratio: float = 2.0
    norm_groups: int = 8


def group_norm(channels: int, groups: int) -> nn.GroupNorm:
    # GroupNorm, not BatchNorm: batches of a few scenes make batch statistics meaningless.
    g = groups
    while channels % g:
        g //= 2
    return nn.GroupNorm(max(1, g), channels)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, groups: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = group_norm(cout, groups)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = group_norm(cout, groups)
        self.skip = (nn.Identity() if stride == 1 and cin == cout else
                     nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), group_norm(cout, groups)))

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.skip(x))


class ResNetEncoder(nn.Module):
    """7x7 stride-2 stem, residual stages (the second downsamples to stride 4).

    Returns (features at stride 2, features at stride 4)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        g = cfg.norm_groups
        self.stem = nn.Sequential(nn.Conv2d(3, cfg.stem_channels, 7, 2, 3, bias=False),
                                  group_norm(cfg.stem_channels, g), nn.ReLU(inplace=True))
        stages = []
        cin = cfg.stem_channels
        for i, cout in enumerate(cfg.stage_channels):
            stride = 2 if i == len(cfg.stage_channels) - 1 else 1
            blocks = [BasicBlock(cin, cout, stride, g)]
            blocks += [BasicBlock(cout, cout, 1, g) for _ in range(cfg.blocks_per_stage - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = cout
        self.stages = nn.ModuleList(stages)
        self.out = nn.Conv2d(cin, cfg.feature_channels, 1)
        self.half_channels = cfg.stage_channels[-2] if len(cfg.stage_channels) > 1 else cfg.stem_channels

    def forward(self, x):
        x = self.stem(x)
        half = x
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i == len(self.stages) - 2:
                half = x
        return half, self.out(x)


def _window_partition(x: torch.Tensor, w: int) -> torch.Tensor:
    """[N, H, W, C] -> [N, nWin, w*w, C] (H, W multiples of w)."""
    n, h, wd, c = x.shape
    x = x.view(n, h // w, w, wd // w, w, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(n, (h // w) * (wd // w), w * w, c)


def _window_merge(x: torch.Tensor, w: int, h: int, wd: int) -> torch.Tensor:
    n, _, _, c = x.shape
    x = x.view(n, h // w, wd // w, w, w, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(n, h, wd, c)


def _shift_regions(h: int, w: int, win: int, shift: int, device) -> torch.Tensor:
    """Swin's region labels of a cyclically shifted map: tokens that wrapped around may only
    attend to tokens of the same region. -> [nWin, win*win] int labels."""
    labels = torch.zeros(h, w, dtype=torch.int64, device=device)
    cuts = ((0, h - win), (h - win, h - shift), (h - shift, h))
    cuts_w = ((0, w - win), (w - win, w - shift), (w - shift, w))
    r = 0
    for a0, a1 in cuts:
        for b0, b1 in cuts_w:
            labels[a0:a1, b0:b1] = r
            r += 1
    return _window_partition(labels[None, :, :, None], win)[0, :, :, 0]


class WindowAttention(nn.Module):
    """Multi-head attention of query windows to key/value windows at the same positions."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, q_tokens, kv_tokens, mask=None):
        # q_tokens [N, nWin, Tq, C], kv_tokens [N, nWin, Tk, C], mask [nWin, Tq, Tk] bool.
        # Attention runs on 4-D [N*nWin, heads, T, C/heads] with an additive float mask: torch's
        # fused CPU kernel takes 4-D inputs only, and 5-D ones or a bool mask fall back to its
        # unfused path (6 views of 64x64 tokens, 128 keys: 105 ms against 32 ms)
        n, nw, tq, c = q_tokens.shape
        tk = kv_tokens.shape[2]
        hd = c // self.heads
        q = self.q(q_tokens).view(n * nw, tq, self.heads, hd).transpose(1, 2)
        k, v = self.kv(kv_tokens).view(n * nw, tk, 2, self.heads, hd).unbind(2)
        k, v = k.transpose(1, 2), v.transpose(1, 2)
        bias = None
        if mask is not None:
            bias = torch.zeros(mask.shape, dtype=q.dtype, device=q.device)
            bias = bias.masked_fill_(~mask, float("-inf"))[None].expand(n, nw, tq, tk)
            bias = bias.reshape(n * nw, 1, tq, tk)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.proj(out.transpose(1, 2).reshape(n, nw, tq, c))


class CrossViewLayer(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = WindowAttention(dim, heads)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.cross_attn = WindowAttention(dim, heads)
        self.norm_mlp = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x, neighbours, self_mask, cross_mask):
        # x [B, V, nWin, T, C]; neighbours [B, V, k] view indices
        b, v, nw, t, c = x.shape
        flat = x.reshape(b * v, nw, t, c)
        h = self.norm_self(flat)
        flat = flat + self.self_attn(h, h, self_mask)
        x = flat.view(b, v, nw, t, c)
        k = neighbours.shape[-1]
        kv = self.norm_kv(x)
        idx = neighbours.reshape(b, v * k, 1, 1, 1).expand(b, v * k, nw, t, c)
        kv = torch.gather(kv, 1, idx).view(b, v, k, nw, t, c).permute(0, 1, 3, 2, 4, 5)
        kv = kv.reshape(b * v, nw, k * t, c)
        flat = x.reshape(b * v, nw, t, c)
        flat = flat + self.cross_attn(self.norm_q(flat), kv, cross_mask)
        flat = flat + self.mlp(self.norm_mlp(flat))
        return flat.view(b, v, nw, t, c)


class CrossViewTransformer(nn.Module):
    """Swin-style windows, shifted by half a window on odd layers."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(
            CrossViewLayer(cfg.feature_channels, cfg.attention_heads, cfg.mlp_ratio)
            for _ in range(cfg.attention_layers))

    def forward(self, feats: torch.Tensor, viewmats: torch.Tensor) -> torch.Tensor:
        # feats [B, V, C, h, w]
        b, v, c, h, w = feats.shape
        win = self.cfg.window_size
        win = min(win, h, w)
        pad_h, pad_w = (-h) % win, (-w) % win
        x = feats.permute(0, 1, 3, 4, 2).reshape(b * v, h, w, c)
        if pad_h or pad_w:
            x = F.pad(x, (0, 0, 0, pad_w, 0, pad_h))
        hp, wp = h + pad_h, w + pad_w
        k = min(self.cfg.num_neighbours, v - 1)
        neighbours = nearest_views(viewmats, k)
        valid = torch.zeros(hp, wp, dtype=torch.bool, device=x.device)
        valid[:h, :w] = True
        for i, layer in enumerate(self.layers):
            shift = win // 2 if (i % 2 == 1 and win < min(hp, wp)) else 0
            xs = torch.roll(x, (-shift, -shift), (1, 2)) if shift else x
            vs = torch.roll(valid, (-shift, -shift), (0, 1)) if shift else valid
            tokens = _window_partition(xs, win).view(b, v, -1, win * win, c)
            key_ok = _window_partition(vs[None, :, :, None], win)[0, :, :, 0]  # [nWin, T]
            self_mask = key_ok[:, None, :].expand(-1, win * win, -1)
            if shift:
                regions = _shift_regions(hp, wp, win, shift, x.device)
                self_mask = self_mask & (regions[:, :, None] == regions[:, None, :])
            # every window keeps at least its own valid tokens, so no row is fully masked;
            # padded query rows attend to themselves only through their own (masked) values
            self_mask = self_mask | torch.eye(win * win, dtype=torch.bool, device=x.device)
            cross_mask = self_mask.repeat(1, 1, k)
            tokens = layer(tokens, neighbours, self_mask, cross_mask)
            xs = _window_merge(tokens.reshape(b * v, -1, win * win, c), win, hp, wp)
            x = torch.roll(xs, (shift, shift), (1, 2)) if shift else xs
        x = x[:, :h, :w]
        return x.reshape(b, v, h, w, c).permute(0, 1, 4, 2, 3).contiguous()


class Backbone(nn.Module):
    """Per-view ResNet features and their cross-view refinement.

    images [B, V, 3, H, W] in [0, 1] -> (features at stride 2 [B,V,C2,H/2,W/2],
    mono features at stride 4 [B,V,C,H/4,W/4], cross-view features [B,V,C,H/4,W/4])."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = ResNetEncoder(cfg)
        self.transformer = CrossViewTransformer(cfg)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor, viewmats: torch.Tensor):
        b, v = images.shape[:2]
        x = ((images.flatten(0, 1) - self.mean) / self.std).contiguous(
            memory_format=torch.channels_last)
        half, mono = self.encoder(x)
        mono = mono.view(b, v, *mono.shape[1:])
        fused = self.transformer(mono, viewmats)
        return half.view(b, v, *half.shape[1:]), mono, fused
