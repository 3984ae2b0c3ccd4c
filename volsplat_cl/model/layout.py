"""Channels-last helpers for the full-resolution convolutions (the depth refinement and the
pixel-feature regressor run channels-last, mkldnn's fast layout on CPU)."""
from __future__ import annotations

from typing import Sequence, Tuple

import torch
import torch.nn.functional as F


def upsample_channels_last(x: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """Bilinear (align_corners=False) upsampling of [N, C, h, w] to ``size``, channels-last:
    torch's NHWC kernel took a quarter of the NCHW one's time at 6 x 64 x 64² -> 256²."""
    return F.interpolate(x.contiguous(memory_format=torch.channels_last), size=size,
                         mode="bilinear", align_corners=False)


def cat_channels_last(parts: Sequence[torch.Tensor]) -> torch.Tensor:
    """``torch.cat(parts, 1)`` laid out channels-last, built as an NHWC concatenation: the NCHW
    cat followed by ``.contiguous(memory_format=torch.channels_last)`` took 2.2x as long at
    6 x 69 x 256²."""
    return torch.cat([p.permute(0, 2, 3, 1) for p in parts], -1).permute(0, 3, 1, 2)
