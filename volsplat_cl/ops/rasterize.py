"""Differentiable tiled Gaussian rasterization (docs/design.md, kernel family 4; gsplat 1.5
semantics), in three stages as gsplat splits it, each with its torch reference:

1. projection, differentiable (:func:`project_opencl` / :func:`project_reference`;
   cl/rasterize_project.cl): EWA with gsplat's Jacobian clamp and eps2d, SH colours of degree
   0-3 for the camera direction, the culls and the tiles each Gaussian touches;
2. tile intersection and sorting, no gradient (:func:`intersect_tiles_opencl` /
   :func:`intersect_tiles_reference`; cl/rasterize_tiles.cl): (camera, tile, depth) keys sorted
   on the device into per-tile lists (:class:`TileLists`);
3. compositing, differentiable (:func:`composite_opencl` / :func:`composite_dense_reference`,
   :func:`composite_tiled_torch`; cl/rasterize_composite.cl), each tile front to back:

    alpha = min(0.999, o * exp(-sigma)),   skipped when alpha < 1/255,
    stop before a Gaussian that would bring T * (1 - alpha) <= 1e-4,
    colour = sum c * alpha * T + T_final * background.

Stages 1 and 3 are autograd nodes that keep what their backward needs with save_for_backward
(nothing else on ctx but the call's configuration). The compositing backward walks each pixel
back to front and writes one partial gradient per (tile, Gaussian) pair; a fixed-order
per-Gaussian sum replaces float atomics, so results are deterministic.

A Gaussian reaches a pixel iff its alpha there is >= 1/255, which does not depend on tiles; every
cull (depth, opacity, frustum, the alpha ellipse's box, the ellipse-vs-tile test, per-pixel box,
early termination) is conservative, so the image is the same without it. ``meta`` says what each
one skipped.

Whole-pipeline torch references:
* :func:`rasterization_reference` - projection + a dense compositing loop over the Gaussians in
  depth order, vectorised over pixels only: the readable oracle for small scenes;
* :func:`rasterization_torch` - the same function with tile lists and cumprod compositing,
  vectorised (the CPU fallback of ``backend="torch"`` and the benchmark baseline).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.utils.checkpoint

from ..gaussian_math import pixel_centers, quat_scale_to_covar, sh_basis
from ..runtime import get_runtime, resolve_backend
from .checks import FLOAT_DTYPES, check_positive, check_tensor
from .primitives import bits_needed, exclusive_scan, radix_sort_pairs

# one program per stage (cl/rasterize.h describes them)
_PROJECT, _TILES, _COMPOSITE = "rasterize_project", "rasterize_tiles", "rasterize_composite"
RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4
# culling slack, the same numbers as cl/rasterize.h (CULL_REL_SLACK, CULL_ABS_SLACK)
_CULL_REL_SLACK = 1e-3
_CULL_ABS_SLACK = 1e-2
STATUS_NAMES = ("visible", "depth", "degenerate", "opacity", "offscreen")
MAX_TILE_SIZE = 32
_TRIU = (0, 1, 2, 4, 5, 8)  # xx, xy, xz, yy, yz, zz of a row-major 3x3


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    """Everything about a call that is not a tensor."""

    width: int
    height: int
    near_plane: float = 0.01
    far_plane: float = 1e10
    eps2d: float = 0.3
    tile_size: int = 16
    render_mode: str = "RGB"
    sh_degree: Optional[int] = None
    ellipse_test: bool = True  # exact ellipse-vs-tile test (False: the ellipse's bounding box)
    work_items: Optional[int] = None  # per tile work-group; None: chosen from the device
    row_spans: bool = True  # one-work-item path: walk only each row's span of the ellipse

    @property
    def tiles_x(self) -> int:
        return -(-self.width // self.tile_size)

    @property
    def tiles_y(self) -> int:
        return -(-self.height // self.tile_size)

    @property
    def with_color(self) -> bool:
        return self.render_mode in ("RGB", "RGB+D", "RGB+ED")

    @property
    def with_depth(self) -> bool:
        return self.render_mode != "RGB"


# --------------------------------------------------------------------------------------------
# input checks


def _check_finite(name: str, t: torch.Tensor) -> None:
    """ValueError if ``t`` holds NaN/inf; one sum decides in the common case (a finite sum means
    finite entries; only an inf/NaN sum, which may be an overflow, scans every entry)."""
    if t.numel() and not bool(torch.isfinite(t.detach().sum())):
        bad = int((~torch.isfinite(t)).sum())
        if bad:
            raise ValueError(f"{name} must be finite, got {bad} NaN/inf value(s)")


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, covars,
                  sh_degree, backgrounds, render_mode, near_plane, far_plane, eps2d, tile_size):
    sizes: Dict[str, int] = {}
    check_tensor("means", means, ("N", 3), FLOAT_DTYPES, sizes)
    dtype = means.dtype
    if covars is None:
        if quats is None or scales is None:
            raise ValueError("pass either covars or both quats and scales, got "
                             f"quats={'None' if quats is None else 'tensor'}, "
                             f"scales={'None' if scales is None else 'tensor'}, covars=None")
        check_tensor("quats", quats, ("N", 4), (dtype,), sizes)
        check_tensor("scales", scales, ("N", 3), (dtype,), sizes)
    else:
        if quats is not None or scales is not None:
            raise ValueError("pass either covars or quats+scales, not both")
        if covars.dim() == 3:
            check_tensor("covars", covars, ("N", 3, 3), (dtype,), sizes)
        else:
            check_tensor("covars", covars, ("N", 6), (dtype,), sizes)
    check_tensor("opacities", opacities, ("N",), (dtype,), sizes)
    if sh_degree is None:
        check_tensor("colors", colors, ("N", None), (dtype,), sizes)
        color_dim = colors.shape[1]
    else:
        if not isinstance(sh_degree, int) or not 0 <= sh_degree <= 3:
            raise ValueError(f"sh_degree must be an int in [0, 3] or None, got {sh_degree!r}")
        check_tensor("colors", colors, ("N", None, 3), (dtype,), sizes)
        need = (sh_degree + 1) ** 2
        if colors.shape[1] < need:
            raise ValueError(f"colors (SH coefficients) must have shape [N, K>={need}, 3] for "
                             f"sh_degree={sh_degree}, got {list(colors.shape)}")
        color_dim = 3
    check_tensor("viewmats", viewmats, ("C", 4, 4), (dtype,), sizes)
    check_tensor("Ks", Ks, ("C", 3, 3), (dtype,), sizes)
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    near = check_positive("near_plane", near_plane)
    far = check_positive("far_plane", far_plane)
    if not far > near:
        raise ValueError(f"far_plane must exceed near_plane, got near={near}, far={far}")
    if not (isinstance(eps2d, (int, float)) and math.isfinite(eps2d) and eps2d >= 0):
        raise ValueError(f"eps2d must be a finite number >= 0, got {eps2d!r}")
    if (not isinstance(tile_size, (int, np.integer)) or isinstance(tile_size, bool)
            or not 1 <= tile_size <= MAX_TILE_SIZE):
        raise ValueError(f"tile_size must be an int in [1, {MAX_TILE_SIZE}], got {tile_size!r}")
    if backgrounds is not None:
        dim = color_dim if render_mode in ("RGB", "RGB+D", "RGB+ED") else None
        check_tensor("backgrounds", backgrounds, ("C", dim), (dtype,), sizes)
    for name, t in (("means", means), ("quats", quats), ("scales", scales), ("covars", covars),
                    ("opacities", opacities), ("colors", colors), ("viewmats", viewmats),
                    ("Ks", Ks), ("backgrounds", backgrounds)):
        if t is not None:
            _check_finite(name, t)
    fx, fy = Ks[:, 0, 0], Ks[:, 1, 1]
    if Ks.numel() and not bool(((fx > 0) & (fy > 0)).all()):
        raise ValueError("Ks must have positive focal lengths fx = K[0,0] and fy = K[1,1]")
    return color_dim, near, far


def covars_upper_triangle(covars: torch.Tensor) -> torch.Tensor:
    """[N,3,3] -> the upper triangle [N,6] (gsplat reads only that part); [N,6] unchanged."""
    if covars.dim() == 3:
        return covars.reshape(-1, 9)[:, list(_TRIU)]
    return covars


# --------------------------------------------------------------------------------------------
# torch reference: projection


@dataclasses.dataclass
class Projection:
    """Per (camera, Gaussian) results of the projection; feats = composited channels."""

    means2d: torch.Tensor  # [C,N,2]
    conics: torch.Tensor   # [C,N,3]
    depths: torch.Tensor   # [C,N]
    feats: torch.Tensor    # [C,N,CH]
    extents: torch.Tensor  # [C,N,2] half-widths of the alpha >= 1/255 box (0 when culled)
    valid: torch.Tensor    # [C,N] bool: in depth range, covariance positive definite, o >= 1/255


@dataclasses.dataclass
class TileLists:
    """The (camera, tile, Gaussian) pairs in (camera, tile, depth) order: pair s covers
    Gaussian id ``sorted_gid[s]`` (camera * N + Gaussian); tile t of camera c owns pairs
    [tile_start[c * tiles + t], tile_end[...]); ``order[s]`` is pair s's slot in emission
    order, where (camera, Gaussian) id owns slots [offsets[id], offsets[id] + counts[id])."""

    tile_start: torch.Tensor  # [C * tiles_y * tiles_x] int32
    tile_end: torch.Tensor
    sorted_gid: torch.Tensor  # [n_pairs] int32 (at least one entry)
    order: torch.Tensor       # [n_pairs] int32
    offsets: torch.Tensor     # [C * N] int32
    counts: torch.Tensor      # [C * N] int32
    n_pairs: int


def project_reference(means, quats, scales, covars6, opacities, colors, viewmats, Ks,
                      cfg: RasterConfig) -> Projection:
    """gsplat's projection in torch ops (differentiable; culled entries carry no gradient)."""
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    pc = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]
    if covars6 is None:
        S = quat_scale_to_covar(quats, scales)
    else:
        S = covars6[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)
    Sc = torch.einsum("cij,njk,clk->cnil", R, S, R)
    x, y, z = pc.unbind(-1)
    in_range = (z > cfg.near_plane) & (z < cfg.far_plane)
    zs = torch.where(in_range, z, torch.ones_like(z))
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    W, H = cfg.width, cfg.height
    tan_fovx, tan_fovy = 0.5 * W / fx, 0.5 * H / fy
    lim_x_pos, lim_x_neg = (W - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx
    lim_y_pos, lim_y_neg = (H - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy
    tx = zs * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x / zs))
    ty = zs * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y / zs))
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs ** 2,
                     zero, fy / zs, -fy * ty / zs ** 2], -1).reshape(*zs.shape, 2, 3)
    cov2d = J @ Sc @ J.transpose(-1, -2)
    a = cov2d[..., 0, 0] + cfg.eps2d
    b = cov2d[..., 0, 1]
    c = cov2d[..., 1, 1] + cfg.eps2d
    det = a * c - b * b
    valid = in_range & (det > 0) & torch.isfinite(det)
    dets = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / dets, -b / dets, a / dets], -1)
    valid = valid & torch.isfinite(conics).all(-1) & (opacities >= ALPHA_MIN)[None, :]
    conics = torch.where(valid[..., None], conics, torch.zeros_like(conics))
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    means2d = torch.where(valid[..., None], means2d, torch.zeros_like(means2d))
    thresh = (2 * torch.log(255 * opacities.clamp_min(ALPHA_MIN))).clamp_min(0)
    thresh = thresh * (1 + _CULL_REL_SLACK) + _CULL_ABS_SLACK
    ex = torch.sqrt(thresh * torch.where(valid, a, torch.zeros_like(a)).detach()) + _CULL_ABS_SLACK
    ey = torch.sqrt(thresh * torch.where(valid, c, torch.zeros_like(c)).detach()) + _CULL_ABS_SLACK
    extents = torch.where(valid[..., None], torch.stack([ex, ey], -1), torch.zeros_like(means2d))

    chans = []
    if cfg.with_color:
        if cfg.sh_degree is None:
            chans.append(colors[None].expand(R.shape[0], -1, -1))
        else:
            campos = -torch.einsum("cji,cj->ci", R, t)
            d = means[None] - campos[:, None, :]
            d = d / d.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(d.dtype).tiny)
            nb = (cfg.sh_degree + 1) ** 2
            raw = torch.einsum("cnk,nkj->cnj", sh_basis(cfg.sh_degree, d), colors[:, :nb])
            chans.append(torch.clamp_min(raw + 0.5, 0.0))
    if cfg.with_depth:
        chans.append(z[..., None])
    feats = torch.cat(chans, -1)
    return Projection(means2d, conics, z, feats, extents.detach(), valid)


def _full_backgrounds(backgrounds, cfg: RasterConfig, n_cams: int, channels: int, dtype):
    """[C, CH] backgrounds of the composited channels (depth channel: 0), or None."""
    if backgrounds is None or not cfg.with_color:
        return None
    if cfg.with_depth:
        return torch.cat([backgrounds, backgrounds.new_zeros(n_cams, 1)], -1)
    return backgrounds


def _finish(render: torch.Tensor, alphas: torch.Tensor, cfg: RasterConfig):
    """Expected depth = accumulated depth / alpha (gsplat's "ED"), as the last channel."""
    if cfg.render_mode in ("ED", "RGB+ED"):
        depth = render[..., -1:] / alphas.clamp_min(1e-10)
        render = torch.cat([render[..., :-1], depth], -1)
    return render


# --------------------------------------------------------------------------------------------
# torch reference: compositing


def _depth_order(proj: Projection, cam: int) -> torch.Tensor:
    """Visible Gaussians of one camera, front to back; ties keep index order (as the kernel's
    stable sort of float32 depth keys)."""
    idx = torch.nonzero(proj.valid[cam], as_tuple=False).squeeze(1)
    depth = proj.depths[cam, idx].detach().to(torch.float32)
    return idx[torch.sort(depth, stable=True).indices]


def composite_dense_reference(proj: Projection, opacities, bg, cfg: RasterConfig):
    """Readable compositing: every visible Gaussian in depth order against every pixel."""
    n_cams = proj.means2d.shape[0]
    xs, ys = pixel_centers(cfg.height, cfg.width, proj.means2d.dtype).unbind(-1)
    renders, alphas = [], []
    for cam in range(n_cams):
        T = torch.ones_like(xs)
        acc = torch.zeros(*xs.shape, proj.feats.shape[-1], dtype=xs.dtype)
        done = torch.zeros_like(xs, dtype=torch.bool)
        for g in _depth_order(proj, cam).tolist():
            dx = proj.means2d[cam, g, 0] - xs
            dy = proj.means2d[cam, g, 1] - ys
            ca, cb, cc = proj.conics[cam, g].unbind(-1)
            sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
            alpha = torch.clamp(opacities[g] * torch.exp(-sigma), max=ALPHA_MAX)
            hit = ~done & (sigma >= 0) & (alpha >= ALPHA_MIN)
            next_T = T * (1 - alpha)
            stop = hit & (next_T <= T_MIN)        # this Gaussian is not composited
            use = hit & ~stop
            done = done | stop
            w = torch.where(use, alpha * T, torch.zeros_like(T))
            acc = acc + w[..., None] * proj.feats[cam, g]
            T = torch.where(use, next_T, T)
        if bg is not None:
            acc = acc + T[..., None] * bg[cam]
        renders.append(acc)
        alphas.append(1 - T)
    return torch.stack(renders), torch.stack(alphas)[..., None]


def _sorted_pairs_reference(proj: Projection, cfg: RasterConfig):
    """Stage 2 in torch: every (camera, tile, Gaussian) pair of the alpha boxes (the bounding
    box pairs, as ``ellipse_test=False``), emitted per (camera, Gaussian) id in tile raster
    order and sorted by (camera, tile, float32 depth), ties in emission order (the kernels'
    stable radix sort). Returns (camera * tiles + tile, id = camera * N + Gaussian, emission
    slot of each sorted pair, counts per id)."""
    n_cams, n = proj.depths.shape
    ts = cfg.tile_size
    m = proj.means2d.detach().reshape(-1, 2)
    e = proj.extents.reshape(-1, 2)
    lo = torch.floor((m - e - 0.5) / ts).clamp(min=0)
    hi = torch.floor((m + e - 0.5) / ts)
    hi = torch.minimum(hi, torch.tensor([cfg.tiles_x - 1, cfg.tiles_y - 1], dtype=hi.dtype))
    lo, hi = lo.to(torch.int64), hi.to(torch.int64)
    nx, ny = (hi[:, 0] - lo[:, 0] + 1).clamp_min(0), (hi[:, 1] - lo[:, 1] + 1).clamp_min(0)
    counts = torch.where(proj.valid.reshape(-1), nx * ny, torch.zeros_like(nx))
    gid = torch.repeat_interleave(torch.arange(n * n_cams), counts)
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(int(counts.sum())) - first[gid]
    nxr = nx[gid].clamp_min(1)
    tile = (lo[gid, 1] + local // nxr) * cfg.tiles_x + lo[gid, 0] + local % nxr
    cam_tile = gid // max(n, 1) * (cfg.tiles_x * cfg.tiles_y) + tile
    depth = proj.depths.detach().reshape(-1).to(torch.float32)[gid]
    by_depth = torch.sort(depth, stable=True).indices
    order = by_depth[torch.sort(cam_tile[by_depth], stable=True).indices]
    return cam_tile[order], gid[order], order, counts


def intersect_tiles_reference(proj: Projection, cfg: RasterConfig) -> "TileLists":
    """:class:`TileLists` of the bounding-box pairs, as the kernels build them with
    ``ellipse_test=False`` (the oracle of stage 2)."""
    cam_tile, gid, order, counts = _sorted_pairs_reference(proj, cfg)
    n_tiles = proj.depths.shape[0] * cfg.tiles_x * cfg.tiles_y
    tile_ids = torch.arange(n_tiles)
    start = torch.searchsorted(cam_tile, tile_ids)
    end = torch.searchsorted(cam_tile, tile_ids, right=True)
    empty = start == end  # the kernels leave empty tiles at [0, 0)
    start, end = start.masked_fill(empty, 0), end.masked_fill(empty, 0)
    i32 = lambda t: t.to(torch.int32)  # noqa: E731
    first = torch.cumsum(counts, 0) - counts
    return TileLists(i32(start), i32(end), i32(gid if gid.numel() else torch.zeros(1)),
                     i32(order if order.numel() else torch.zeros(1)), i32(first), i32(counts),
                     int(gid.numel()))


def _composite_tiles(means2d, conics, opac, feats, tile_px, tile_py, valid):
    """Cumprod compositing of [nt, L] padded, depth-ordered Gaussians over [nt, P] pixels."""
    dx = means2d[:, None, :, 0] - tile_px[:, :, None]
    dy = means2d[:, None, :, 1] - tile_py[:, :, None]
    ca, cb, cc = (conics[:, None, :, k] for k in range(3))
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    alpha = torch.clamp(opac[:, None, :] * torch.exp(-sigma), max=ALPHA_MAX)
    hit = valid[:, None, :] & (sigma >= 0) & (alpha >= ALPHA_MIN)
    a = torch.where(hit, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1 - a, -1)
    keep = hit & (t_incl > T_MIN)       # T only falls: the first stop ends the pixel
    t_before = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], -1)
    w = torch.where(keep, a * t_before, torch.zeros_like(a))
    out = torch.einsum("tpl,tlc->tpc", w, feats)
    t_final = torch.cumprod(torch.where(keep, 1 - a, torch.ones_like(a)), -1)[..., -1]
    return out, t_final


def composite_tiled_torch(proj: Projection, opacities, bg, cfg: RasterConfig,
                          max_elems: int = 1 << 22):
    """Vectorised compositing over tile lists (chunks of tiles, checkpointed under autograd)."""
    n_cams, _, ch = proj.feats.shape
    ts, W, H = cfg.tile_size, cfg.width, cfg.height
    dtype = proj.means2d.dtype
    oy, ox = torch.meshgrid(torch.arange(ts), torch.arange(ts), indexing="ij")
    oy, ox = oy.reshape(-1), ox.reshape(-1)
    n = proj.depths.shape[1]
    cam_tile, gid, _, _ = _sorted_pairs_reference(proj, cfg)
    renders, alphas = [], []
    for cam in range(n_cams):
        img = torch.zeros(H * W, ch, dtype=dtype)
        T_img = torch.ones(H * W, dtype=dtype)
        mine = gid // max(n, 1) == cam
        tiles, gauss = cam_tile[mine] % (cfg.tiles_x * cfg.tiles_y), gid[mine] % max(n, 1)
        if tiles.numel():
            uniq, counts = torch.unique_consecutive(tiles, return_counts=True)
            starts = torch.cumsum(counts, 0) - counts
            by_len = torch.argsort(counts, descending=True)
            pos = 0
            while pos < by_len.numel():
                lmax = int(counts[by_len[pos]])
                nt = max(1, min(by_len.numel() - pos, max_elems // (ts * ts * lmax)))
                sel = by_len[pos:pos + nt]
                pos += nt
                j = torch.arange(lmax)
                slot = starts[sel, None] + j[None, :]
                pad = j[None, :] < counts[sel, None]
                g = gauss[torch.where(pad, slot, starts[sel, None])]
                tid = uniq[sel]
                px = (tid % cfg.tiles_x)[:, None] * ts + ox[None, :]
                py = (tid // cfg.tiles_x)[:, None] * ts + oy[None, :]
                args = (proj.means2d[cam][g], proj.conics[cam][g], opacities[g],
                        proj.feats[cam][g], px.to(dtype) + 0.5, py.to(dtype) + 0.5, pad)
                if torch.is_grad_enabled() and any(a.requires_grad for a in args[:4]):
                    out, t_final = torch.utils.checkpoint.checkpoint(
                        _composite_tiles, *args, use_reentrant=False)
                else:
                    out, t_final = _composite_tiles(*args)
                inside = (px < W) & (py < H)
                pix = (py * W + px)[inside]
                img = img.index_put((pix,), out[inside])
                T_img = T_img.index_put((pix,), t_final[inside])
        img = img.reshape(H, W, ch)
        T_img = T_img.reshape(H, W)
        if bg is not None:
            img = img + T_img[..., None] * bg[cam]
        renders.append(img)
        alphas.append(1 - T_img)
    return torch.stack(renders), torch.stack(alphas)[..., None]


def _reference_pipeline(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                        covars, sh_degree, backgrounds, render_mode, near_plane, far_plane,
                        eps2d, tile_size, dense: bool):
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, covars,
                  sh_degree, backgrounds, render_mode, near_plane, far_plane, eps2d, tile_size)
    cfg = RasterConfig(int(width), int(height), float(near_plane), float(far_plane),
                       float(eps2d), int(tile_size), render_mode, sh_degree)
    covars6 = None if covars is None else covars_upper_triangle(covars)
    proj = project_reference(means, quats, scales, covars6, opacities, colors, viewmats, Ks, cfg)
    bg = _full_backgrounds(backgrounds, cfg, viewmats.shape[0], proj.feats.shape[-1], means.dtype)
    if dense:
        render, alphas = composite_dense_reference(proj, opacities, bg, cfg)
    else:
        render, alphas = composite_tiled_torch(proj, opacities, bg, cfg)
    meta = dict(means2d=proj.means2d, depths=proj.depths, conics=proj.conics, valid=proj.valid,
                tile_size=cfg.tile_size, tile_width=cfg.tiles_x, tile_height=cfg.tiles_y,
                width=cfg.width, height=cfg.height, n_cameras=int(viewmats.shape[0]),
                backend="torch")
    return _finish(render, alphas, cfg), alphas, meta


def rasterization_reference(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                            *, covars=None, sh_degree=None, backgrounds=None, render_mode="RGB",
                            near_plane=0.01, far_plane=1e10, eps2d=0.3, tile_size=16):
    """Readable oracle: torch projection + dense per-Gaussian compositing (small scenes)."""
    return _reference_pipeline(means, quats, scales, opacities, colors, viewmats, Ks, width,
                               height, covars, sh_degree, backgrounds, render_mode, near_plane,
                               far_plane, eps2d, tile_size, dense=True)


def rasterization_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                        *, covars=None, sh_degree=None, backgrounds=None, render_mode="RGB",
                        near_plane=0.01, far_plane=1e10, eps2d=0.3, tile_size=16):
    """Vectorised torch version of the same function (CPU fallback, benchmark baseline)."""
    return _reference_pipeline(means, quats, scales, opacities, colors, viewmats, Ks, width,
                               height, covars, sh_degree, backgrounds, render_mode, near_plane,
                               far_plane, eps2d, tile_size, dense=False)


# --------------------------------------------------------------------------------------------
# OpenCL


def _launch_shape(rt, cfg: RasterConfig, channels: int, dtype) -> Tuple[int, int]:
    """(work-items per tile group, Gaussians staged per round).

    CPU drivers run a work-group on one thread: one work-item walks the whole tile (and only
    each Gaussian's box inside it). GPUs get up to one work-item per pixel, as many as the
    device, the local memory and the tile's pixel count (a power of two dividing it) allow.
    """
    pixels = cfg.tile_size ** 2
    if cfg.work_items is not None:
        if pixels % cfg.work_items or cfg.work_items & (cfg.work_items - 1):
            raise ValueError(f"work_items must be a power of two dividing tile_size^2={pixels}, "
                             f"got {cfg.work_items}")
        return cfg.work_items, (cfg.work_items if cfg.work_items > 1 else 64)
    if rt.limits.is_cpu:
        return 1, 64
    elt = 8 if dtype == torch.float64 else 4
    local = 1
    while (pixels % (local * 2) == 0 and local * 2 <= min(256, rt.limits.max_work_group_size)):
        local *= 2
    while local > 1:
        batch = local
        need = batch * (9 + channels) * elt + local * ((6 + channels) * elt + 4) + 256
        if need <= rt.limits.local_mem_size:
            break
        local //= 2
    return local, max(local, 1) if local > 1 else 64


@dataclasses.dataclass(frozen=True)
class _Programs:
    """The -D specialisations of the differentiable stages' programs and the tile group size
    (stage 2's program takes only real_t and TILE: see intersect_tiles_opencl)."""

    project: Dict[str, object]
    composite: Dict[str, object]
    local: int


def _programs(rt, cfg: RasterConfig, channels: int, dtype) -> _Programs:
    local, batch = _launch_shape(rt, cfg, channels, dtype)

    def composite(local, batch):
        d = rt.defines(dtype, CHANNELS=channels, DEPTH_CHANNEL=int(cfg.with_depth),
                       TILE=cfg.tile_size, LOCAL=local, BATCH=batch,
                       WIDE_VECTORS=int(rt.vector_width(dtype) >= 8))
        if local == 1 and rt.limits.fp64 and cfg.row_spans:
            d["ROW_SPANS"] = 1  # per-row ellipse spans, solved in double (see cl/rasterize.h)
        return d

    defines = composite(local, batch)
    if local > 1:  # the kernels may allow fewer work-items than the device
        allowed = min(rt.local_size(rt.kernel(_COMPOSITE, name, defines), local, local)
                      for name in ("rasterize_forward", "rasterize_backward"))
        if allowed < local:
            local = allowed
            defines = composite(local, local if local > 1 else 64)
    project = rt.defines(dtype, CHANNELS=channels, DEPTH_CHANNEL=int(cfg.with_depth),
                         TILE=cfg.tile_size)
    return _Programs(project, defines, local)


# ---- stage 1: projection (differentiable) ----------------------------------------------------


class _ProjectOpenCL(torch.autograd.Function):
    """means, quats / scales or covars6, opacities, colours, cameras -> per (camera, Gaussian)
    means2d, conics, depths, feats (differentiable) and the culling results the next stages
    read: extents, tile rectangles, tile counts (with and without the ellipse test), status."""

    @staticmethod
    def forward(ctx, means, quats, scales, covars6, opacities, colors, viewmats, Ks,
                cfg: RasterConfig, programs: _Programs, channels: int):
        rt = get_runtime()
        dtype = means.dtype
        n, n_cams = means.shape[0], viewmats.shape[0]
        total = n * n_cams
        means2d = rt.empty((n_cams, n, 2), dtype)
        conics = rt.empty((n_cams, n, 3), dtype)
        depths = rt.empty((n_cams, n), dtype)
        feats = rt.empty((n_cams, n, max(channels, 1)), dtype)
        extents = rt.empty((n_cams, n, 2), dtype)
        rect = rt.empty((total, 4), torch.int32)
        counts = rt.empty((total,), torch.int32)
        bbox_counts = rt.empty((total,), torch.int32)
        status = rt.empty((n_cams, n), torch.uint8)
        up = lambda t: None if t is None else rt.upload(t)  # noqa: E731
        rt.launch(rt.kernel(_PROJECT, "project_forward", programs.project), (total,), None,
                  up(means), up(quats), up(scales), up(covars6), covars6 is not None,
                  up(opacities), up(colors), _sh_degree(cfg), _sh_k(cfg, colors), up(viewmats),
                  up(Ks), n, n_cams, cfg.width, cfg.height, cfg.near_plane, cfg.far_plane,
                  cfg.eps2d, cfg.tiles_x, cfg.tiles_y, cfg.ellipse_test, means2d, conics,
                  depths, feats, extents, rect, counts, bbox_counts, status)
        outs = [a.torch() for a in (means2d, conics, depths, feats, extents, rect, counts,
                                    bbox_counts, status)]
        ctx.mark_non_differentiable(*outs[2:3], *outs[4:])
        ctx.save_for_backward(means, quats, scales, covars6, colors, viewmats, Ks, outs[-1])
        ctx.cfg, ctx.programs, ctx.channels = cfg, programs, channels
        return tuple(outs)

    @staticmethod
    def backward(ctx, v_means2d, v_conics, _v_depths, v_feats, *_):
        means, quats, scales, covars6, colors, viewmats, Ks, status = ctx.saved_tensors
        cfg, ch = ctx.cfg, ctx.channels
        rt = get_runtime()
        dtype = means.dtype
        n, n_cams = means.shape[0], viewmats.shape[0]
        # the rows the kernel reads: (v_mean2d, v_conic, v_opacity unread, v_channels)
        grads = torch.cat([v_means2d, v_conics, v_means2d.new_zeros(n_cams, n, 1),
                           v_feats[..., :ch]], -1).reshape(n * n_cams, 6 + ch)
        v_means = rt.empty((n, 3), dtype)
        v_quats = rt.empty((n, 4), dtype) if covars6 is None else None
        v_scales = rt.empty((n, 3), dtype) if covars6 is None else None
        v_cov = rt.empty((n, 6), dtype) if covars6 is not None else None
        v_colors = rt.empty(tuple(colors.shape), dtype)
        up = lambda t: None if t is None else rt.upload(t)  # noqa: E731
        rt.launch(rt.kernel(_PROJECT, "project_backward", ctx.programs.project), (n,), None,
                  up(means), up(quats), up(scales), up(covars6), covars6 is not None,
                  up(colors), _sh_degree(cfg), _sh_k(cfg, colors), up(viewmats), up(Ks), n,
                  n_cams, cfg.width, cfg.height, cfg.near_plane, cfg.far_plane, cfg.eps2d,
                  up(status), up(grads), v_means, v_quats, v_scales, v_cov, v_colors)
        host = lambda a: None if a is None else a.torch()  # noqa: E731
        # colours do not reach a depth-only render: no gradient (as the torch reference)
        return (v_means.torch(), host(v_quats), host(v_scales), host(v_cov), None,
                v_colors.torch() if cfg.with_color else None, None, None, None, None, None)


@dataclasses.dataclass
class TileCoverage:
    """What stage 1 found about the tiles (per camera * N + Gaussian id): the rectangle of
    touched tiles (x0, y0, x1, y1), how many tiles it touches with and without the
    ellipse-vs-tile test, and why it is culled (``STATUS_NAMES``)."""

    rect: torch.Tensor         # [C*N, 4] int32
    counts: torch.Tensor       # [C*N] int32
    bbox_counts: torch.Tensor  # [C*N] int32
    status: torch.Tensor       # [C, N] uint8


def _channels(cfg: RasterConfig, colors: torch.Tensor) -> int:
    color_dim = 3 if cfg.sh_degree is not None else colors.shape[1]
    return (color_dim if cfg.with_color else 0) + int(cfg.with_depth)


def project_opencl(means, quats, scales, covars6, opacities, colors, viewmats, Ks,
                   cfg: RasterConfig) -> Tuple[Projection, TileCoverage]:
    """Stage 1 on the device (differentiable in means, quats / scales or covars6, colors)."""
    programs = _programs(get_runtime(), cfg, _channels(cfg, colors), means.dtype)
    return _project(means, quats, scales, covars6, opacities, colors, viewmats, Ks, cfg,
                    programs)


def _project(means, quats, scales, covars6, opacities, colors, viewmats, Ks, cfg, programs):
    contiguous = lambda t: None if t is None else t.contiguous()  # noqa: E731
    (means2d, conics, depths, feats, extents, rect, counts, bbox_counts,
     status) = _ProjectOpenCL.apply(*map(contiguous, (means, quats, scales, covars6, opacities,
                                                      colors, viewmats, Ks)),
                                    cfg, programs, _channels(cfg, colors))
    return (Projection(means2d, conics, depths, feats[..., :_channels(cfg, colors)], extents,
                       status == 0),
            TileCoverage(rect, counts, bbox_counts, status))


def _sh_degree(cfg: RasterConfig) -> int:
    return -1 if cfg.sh_degree is None else cfg.sh_degree


def _sh_k(cfg: RasterConfig, colors: torch.Tensor) -> int:
    return colors.shape[1] if cfg.sh_degree is not None else 0


# ---- stage 2: tile intersection and sorting (no gradient) ------------------------------------


@torch.no_grad()
def intersect_tiles_opencl(proj: Projection, coverage: TileCoverage, opacities,
                           cfg: RasterConfig) -> TileLists:
    """Stage 2 on the device: emit one (camera, tile, depth) key per touched tile, radix-sort
    them, and find each tile's range. The tile rectangles and counts come from stage 1."""
    rt = get_runtime()
    programs = rt.defines(proj.depths.dtype, TILE=cfg.tile_size)
    means2d, conics, depths = proj.means2d.detach(), proj.conics.detach(), proj.depths
    rect, counts = coverage.rect, coverage.counts
    n_cams, n = depths.shape
    total = n * n_cams
    # the uint32 scan must not wrap: refuse scenes with 2^31 or more tile-Gaussian pairs
    pair_total = int(counts.to(torch.int64).sum()) if total else 0
    if pair_total >= 2 ** 31:
        raise ValueError(f"the Gaussians touch {pair_total} (tile, Gaussian) pairs, more than "
                         "2^31 - 1; use fewer or smaller Gaussians, or a larger tile_size")
    counts_d = rt.upload(counts)
    offsets = rt.empty((max(total, 1),), torch.int32)
    n_pairs = exclusive_scan(rt, counts_d, total, out=offsets) if total else 0
    n_tiles = n_cams * cfg.tiles_x * cfg.tiles_y
    tile_start = rt.zeros((n_tiles,), torch.int32)
    tile_end = rt.zeros((n_tiles,), torch.int32)
    sorted_gid = rt.empty((max(n_pairs, 1),), torch.int32)
    if n_pairs:
        kern = lambda name: rt.kernel(_TILES, name, programs)  # noqa: E731
        keys = rt.scratch((n_pairs,), torch.int64)
        pair_gid = rt.scratch((n_pairs,), torch.int32)
        rt.launch(kern("emit_pairs"), (total,), None, rt.upload(means2d), rt.upload(conics),
                  rt.upload(depths), rt.upload(opacities.detach()), rt.upload(rect), offsets,
                  counts_d,
                  n, n_cams, cfg.width, cfg.height, cfg.tiles_x, cfg.tiles_y, cfg.ellipse_test,
                  keys, pair_gid)
        sorted_keys, order = radix_sort_pairs(rt, keys, n_pairs, 32 + bits_needed(n_tiles - 1))
        rt.launch(kern("pairs_finalize"), (n_pairs,), None, sorted_keys, order, pair_gid,
                  n_pairs, sorted_gid, tile_start, tile_end)
        order = order.torch()
    else:
        order = torch.zeros(1, dtype=torch.int32)
    return TileLists(tile_start.torch(), tile_end.torch(), sorted_gid.torch(), order,
                     offsets.torch()[:total], counts, int(n_pairs))


# ---- stage 3: compositing (differentiable) ---------------------------------------------------


class _CompositeOpenCL(torch.autograd.Function):
    """means2d, conics, opacities, feats, backgrounds -> render [C,H,W,ch] and alphas
    [C,H,W,1], composited front to back over stage 2's tile lists; plus the number of alpha
    evaluations and early stops per pixel (no gradient)."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, backgrounds, extents, tile_start,
                tile_end, sorted_gid, order, offsets, counts, cfg: RasterConfig,
                programs: _Programs, channels: int):
        rt = get_runtime()
        dtype = means2d.dtype
        n_cams, n = means2d.shape[:2]
        H, W = cfg.height, cfg.width
        out = rt.empty((n_cams, H, W, max(channels, 1)), dtype)
        out_T = rt.empty((n_cams, H, W), dtype)
        last = rt.empty((n_cams, H, W), torch.int32)
        evals = rt.empty((n_cams, H, W), torch.int32)
        stopped = rt.empty((n_cams, H, W), torch.uint8)
        rt.launch(rt.kernel(_COMPOSITE, "rasterize_forward", programs.composite),
                  (cfg.tiles_x * programs.local, cfg.tiles_y, n_cams), (programs.local, 1, 1),
                  rt.upload(tile_start), rt.upload(tile_end), rt.upload(sorted_gid),
                  rt.upload(means2d), rt.upload(conics), rt.upload(opacities),
                  rt.upload(feats), rt.upload(extents),
                  None if backgrounds is None else rt.upload(backgrounds),
                  backgrounds is not None, n, W, H, cfg.tiles_x, cfg.tiles_y, out, out_T, last,
                  evals, stopped)
        render = out.torch()[..., :channels].clone()
        T_final, last, evals, stopped = out_T.torch(), last.torch(), evals.torch(), stopped.torch()
        ctx.mark_non_differentiable(evals, stopped)
        ctx.save_for_backward(means2d, conics, opacities, feats, backgrounds, extents, tile_start,
                              tile_end, sorted_gid, order, offsets, counts, T_final, last)
        ctx.cfg, ctx.programs, ctx.channels = cfg, programs, channels
        return render, (1 - T_final)[..., None], evals, stopped

    @staticmethod
    def backward(ctx, grad_render, grad_alphas, *_):
        (means2d, conics, opacities, feats, backgrounds, extents, tile_start, tile_end,
         sorted_gid, order, offsets, counts, T_final, last) = ctx.saved_tensors
        cfg, ch, programs = ctx.cfg, ctx.channels, ctx.programs
        rt = get_runtime()
        dtype = means2d.dtype
        n_cams, n = means2d.shape[:2]
        total, stride = n * n_cams, 6 + ch
        n_pairs = int(counts.to(torch.int64).sum()) if total else 0
        kern = lambda name: rt.kernel(_COMPOSITE, name, programs.composite)  # noqa: E731
        g_render = grad_render.new_zeros(n_cams, cfg.height, cfg.width, max(ch, 1))
        g_render[..., :ch] = grad_render
        pair_grads = rt.zeros((max(n_pairs, 1), stride), dtype)
        if n_pairs:
            # alpha = 1 - T_final: the kernel takes d loss / d alpha per pixel
            rt.launch(kern("rasterize_backward"),
                      (cfg.tiles_x * programs.local, cfg.tiles_y, n_cams), (programs.local, 1, 1),
                      rt.upload(tile_start), rt.upload(tile_end), rt.upload(sorted_gid),
                      rt.upload(order), rt.upload(means2d), rt.upload(conics),
                      rt.upload(opacities), rt.upload(feats), rt.upload(extents),
                      None if backgrounds is None else rt.upload(backgrounds),
                      backgrounds is not None, n, cfg.width, cfg.height, cfg.tiles_x,
                      cfg.tiles_y, rt.upload(T_final), rt.upload(last), rt.upload(g_render),
                      rt.upload(grad_alphas[..., 0].contiguous()), pair_grads)
        grads = rt.empty((max(total, 1), stride), dtype)
        rt.launch(kern("reduce_pair_grads"), (total,), None, pair_grads, rt.upload(offsets),
                  rt.upload(counts), total, grads)
        grads = grads.torch()[:total].reshape(n_cams, n, stride)
        v_feats = grads.new_zeros(n_cams, n, feats.shape[-1])
        v_feats[..., :ch] = grads[..., 6:]
        v_bg = None
        if backgrounds is not None:
            v_bg = (T_final[..., None] * grad_render).sum((1, 2))
        return (grads[..., 0:2].contiguous(), grads[..., 2:5].contiguous(), grads[..., 5].sum(0),
                v_feats, v_bg) + (None,) * 10


def composite_opencl(proj: Projection, opacities, backgrounds, tiles: TileLists,
                     cfg: RasterConfig):
    """Stage 3 on the device (differentiable in proj.means2d, conics, feats, opacities and the
    [C, CH] backgrounds of the composited channels): (render, alphas, evals, stopped)."""
    channels = proj.feats.shape[-1]
    programs = _programs(get_runtime(), cfg, channels, proj.means2d.dtype)
    return _composite(proj, opacities, backgrounds, tiles, cfg, programs, channels)


def _composite(proj, opacities, backgrounds, tiles, cfg, programs, channels):
    contiguous = lambda t: None if t is None else t.contiguous()  # noqa: E731
    return _CompositeOpenCL.apply(
        *map(contiguous, (proj.means2d, proj.conics, opacities, proj.feats, backgrounds,
                          proj.extents)),
        tiles.tile_start, tiles.tile_end, tiles.sorted_gid, tiles.order, tiles.offsets,
        tiles.counts, cfg, programs, channels)


def rasterization(means, quats=None, scales=None, opacities=None, colors=None, viewmats=None,
                  Ks=None, width=None, height=None, *, covars=None, sh_degree=None,
                  backgrounds=None, render_mode="RGB", near_plane=0.01, far_plane=1e10,
                  eps2d=0.3, tile_size=16, backend=None, ellipse_test=True, work_items=None):
    """Render N Gaussians into C cameras (gsplat 1.5 ``rasterization`` semantics).

    means [N,3]; quats [N,4] (w, x, y, z, normalised here) and scales [N,3], or covars [N,3,3]
    (upper triangle read) / [N,6] (xx, xy, xz, yy, yz, zz); opacities [N]; colors [N,D]
    post-activation, or SH coefficients [N,K,3] with ``sh_degree`` (colour = SH + 0.5 clamped at
    0); viewmats [C,4,4] world-to-camera (OpenCV axes); Ks [C,3,3]; backgrounds [C,D].
    render_mode "RGB" | "D" (accumulated depth) | "ED" (expected depth) | "RGB+D" | "RGB+ED".

    Returns (render [C,H,W,ch], alphas [C,H,W,1], meta). Gradients reach means, quats/scales or
    covars, opacities, colors/SH and backgrounds (viewmats and Ks are constants). ``meta`` holds
    the projection (means2d, depths, conics, radii) and what the culls skipped: ``culled`` per
    reason and ``n_culled``, ``n_pairs`` (tile-Gaussian pairs) vs ``n_pairs_bbox`` (without the
    ellipse-vs-tile test), ``empty_tiles``, ``pixels_stopped_early`` and
    ``gaussian_pixel_evals`` (alpha evaluations done). ``ellipse_test=False`` keeps the
    bounding-box pairs (same image; for measuring what the test saves). ``work_items`` forces
    the work-items per tile group (a power of two dividing tile_size^2; default from the
    device), e.g. to run the GPU-shaped kernels on a CPU driver.
    """
    tensors = [t for t in (means, quats, scales, opacities, colors, viewmats, Ks, covars,
                           backgrounds) if isinstance(t, torch.Tensor)]
    dtype = means.dtype if isinstance(means, torch.Tensor) else None
    which = resolve_backend(backend, dtype=dtype, tensors=tensors)
    if which == "torch":
        return rasterization_torch(means, quats, scales, opacities, colors, viewmats, Ks, width,
                                   height, covars=covars, sh_degree=sh_degree,
                                   backgrounds=backgrounds, render_mode=render_mode,
                                   near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
                                   tile_size=tile_size)
    color_dim, _, _ = _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width,
                                    height, covars, sh_degree, backgrounds, render_mode,
                                    near_plane, far_plane, eps2d, tile_size)
    cfg = RasterConfig(int(width), int(height), float(near_plane), float(far_plane),
                       float(eps2d), int(tile_size), render_mode, sh_degree, bool(ellipse_test),
                       work_items)
    covars6 = None if covars is None else covars_upper_triangle(covars)
    n, n_cams = means.shape[0], viewmats.shape[0]
    if n * n_cams >= 2 ** 32 or n_cams * cfg.tiles_x * cfg.tiles_y >= 2 ** 31:
        raise ValueError(f"{n_cams} cameras x {n} Gaussians (or their tiles) exceed 2^32")
    channels = (color_dim if cfg.with_color else 0) + int(cfg.with_depth)
    programs = _programs(get_runtime(), cfg, channels, means.dtype)
    proj, coverage = _project(means, quats, scales, covars6, opacities, colors, viewmats, Ks,
                              cfg, programs)
    tiles = intersect_tiles_opencl(proj, coverage, opacities, cfg)
    bg = _full_backgrounds(backgrounds, cfg, n_cams, channels, means.dtype)
    render, alphas, evals, stopped = _composite(proj, opacities, bg, tiles, cfg, programs,
                                                channels)
    status, bbox_counts = coverage.status, coverage.bbox_counts
    stats = dict(
        culled=dict(zip(STATUS_NAMES[1:], torch.bincount(
            status.reshape(-1).to(torch.int64), minlength=len(STATUS_NAMES))[1:].tolist())),
        n_pairs=tiles.n_pairs,
        n_pairs_bbox=int(bbox_counts.to(torch.int64).sum()),
        pixels_stopped_early=int(stopped.to(torch.int64).sum()),
        gaussian_pixel_evals=int(evals.to(torch.int64).sum()),
        empty_tiles=int(((tiles.tile_end - tiles.tile_start) == 0).sum()),
    )
    stats["n_culled"] = sum(stats["culled"].values())
    visible = status == 0
    radii = torch.ceil(proj.extents).to(torch.int32) * visible[..., None]
    proj_meta = dict(means2d=proj.means2d.detach().clone(), conics=proj.conics.detach().clone(),
                     depths=proj.depths.clone(), radii=radii, valid=visible,
                     status=status.clone())
    meta = dict(proj_meta, **stats, tile_size=cfg.tile_size, tile_width=cfg.tiles_x,
                tile_height=cfg.tiles_y, width=cfg.width, height=cfg.height,
                n_cameras=int(viewmats.shape[0]), backend="opencl")
    return _finish(render, alphas, cfg), alphas, meta
