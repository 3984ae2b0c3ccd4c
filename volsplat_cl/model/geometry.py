"""Camera geometry shared by the model stages (OpenCV axes, world-to-camera viewmats, pixel
centres at (j + 0.5, i + 0.5) as docs/design.md fixes them)."""
from __future__ import annotations

from typing import Tuple

import torch

from ..gaussian_math import pixel_centers


def unproject_depth(depth: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor) -> torch.Tensor:
    """World points of every pixel: depth [..., H, W], Ks [..., 3, 3] (pixels of this depth map),
    viewmats [..., 4, 4] world-to-camera -> [..., H, W, 3]."""
    h, w = depth.shape[-2:]
    uv = pixel_centers(h, w, depth.dtype)
    ones = torch.ones_like(uv[..., :1])
    pix = torch.cat([uv, ones], -1)  # [H, W, 3]
    rays = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(Ks), pix)
    cam = rays * depth[..., None]
    cam_to_world = torch.linalg.inv(viewmats)
    rot, trans = cam_to_world[..., :3, :3], cam_to_world[..., :3, 3]
    return torch.einsum("...ij,...hwj->...hwi", rot, cam) + trans[..., None, None, :]


def pixel_footprints(depth: torch.Tensor, Ks: torch.Tensor) -> torch.Tensor:
    """The world size of each pixel at its depth, depth / fx: depth [..., H, W], Ks [..., 3, 3]
    (pixels of this depth map) -> [..., H, W]."""
    return depth / Ks[..., 0, 0].to(depth.dtype)[..., None, None]


def camera_centers(viewmats: torch.Tensor) -> torch.Tensor:
    """Camera centres in world space: [..., 4, 4] -> [..., 3]."""
    rot, trans = viewmats[..., :3, :3], viewmats[..., :3, 3]
    return -torch.einsum("...ji,...j->...i", rot, trans)


def camera_span(viewmats: torch.Tensor) -> torch.Tensor:
    """The largest distance between two camera centres: viewmats [..., V, 4, 4] -> [...]. Views
    that span little leave the cost volume little parallax to match."""
    c = camera_centers(viewmats)
    return torch.cdist(c, c).flatten(-2).max(-1).values


def nearest_views(viewmats: torch.Tensor, k: int) -> torch.Tensor:
    """For each view, the indices of its ``k`` nearest other views by camera-centre distance:
    viewmats [B, V, 4, 4] -> [B, V, k] (ties broken by index, so the choice is deterministic)."""
    b, v = viewmats.shape[:2]
    if not 1 <= k <= v - 1:
        raise ValueError(f"k must be in [1, V-1] = [1, {v - 1}], got {k}")
    centres = camera_centers(viewmats)
    dist = torch.cdist(centres, centres)
    eye = torch.eye(v, dtype=torch.bool, device=dist.device).expand(b, v, v)
    dist = dist.masked_fill(eye, float("inf"))
    # stable sort so equal distances keep index order
    order = torch.sort(dist, dim=-1, stable=True).indices
    return order[..., :k]


def relative_pose(viewmats: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """ref_to_src [B, V, S, 4, 4] mapping each view's camera frame to its sources' frames."""
    b, v, s = index.shape
    src = torch.gather(viewmats, 1, index.reshape(b, v * s, 1, 1).expand(b, v * s, 4, 4))
    src = src.reshape(b, v, s, 4, 4)
    return src @ torch.linalg.inv(viewmats)[:, :, None]


def scale_intrinsics(Ks: torch.Tensor, factor: float) -> torch.Tensor:
    """Intrinsics of an image resized by ``factor`` (pixel-centre convention preserved:
    x' = factor * x for continuous coordinates, so fx, fy, cx, cy all scale)."""
    out = Ks.clone()
    out[..., :2, :] = out[..., :2, :] * factor
    return out


def intrinsics_for_size(Ks: torch.Tensor, size: Tuple[int, int], image_size: Tuple[int, int]
                        ) -> torch.Tensor:
    """Intrinsics of an (H, W) = ``image_size`` image's map of (h, w) = ``size`` pixels, each
    axis by its own ratio (w / W for fx and cx, h / H for fy and cy), as
    :func:`scale_intrinsics` does with one factor."""
    out = Ks.clone()
    out[..., 0, :] *= size[1] / image_size[1]
    out[..., 1, :] *= size[0] / image_size[0]
    return out
