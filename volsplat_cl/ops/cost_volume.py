"""Plane-sweep cost volume (docs/design.md, kernel family 1) and its depth helpers.

``plane_sweep_cost_volume`` runs cl/cost_volume.cl: one fused kernel that projects, samples and
correlates without materialising the warped S*D*C*h*w volume, and a backward to both feature
tensors with no float atomics (a gather for ``ref_feats``; for ``src_feats`` the bilinear
scatter is binned by source tile, sorted stably and accumulated tile by tile, so results are
deterministic). ``plane_sweep_cost_volume_reference`` is the same function written the way
MVSplat writes it (grid_sample of each source over the [D] candidate planes, then a channel
dot product): the CPU fallback and the tests' oracle.

Conventions (docs/design.md): the centre of pixel (row i, column j) is (j + 0.5, i + 0.5); bilinear
sampling is grid_sample(align_corners=False, padding_mode="zeros"); a sample with camera depth
z <= 1e-6 in the source view contributes 0; the cost is averaged over the S sources and scaled by
1 / sqrt(C).

Skipping: a *sample* (b, s, d, pixel) whose point is behind source s or whose four taps all miss
its image costs no channel work in either direction; a *candidate* (b, d, pixel) whose samples
are all skipped lands in no source view. ``return_stats=True`` returns a
:class:`CostVolumeStats` with both counts next to the cost. Consecutive candidates of a pixel
mostly share bilinear taps, so the kernels also do the C-wide work once per distinct tap
(a dot product in the forward, one multiply-add of summed weights in the backward).

Known limit: the src-gradient tile pass gives each source tile to one work-item, so a scene
that maps most samples into a few tiles (a strongly zoomed-out source) runs that pass on few
threads.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ..gaussian_math import pixel_centers
from ..runtime import get_runtime, resolve_backend
from .checks import FLOAT_DTYPES, check_tensor
from .primitives import bits_needed, exclusive_scan, radix_sort_pairs

_PROGRAM = "cost_volume"
Z_MIN = 1e-6
# Source tiles of the binned grad_src: TILE x TILE top-left taps per tile; each tile's slice is
# (TILE + 1)^2 x C, i.e. (1 + 1/TILE)^2 times the gradient it holds.
TILE = 8
# A K with |det K| below this fraction of max|K|^3 cannot be inverted reliably in float32.
_SINGULAR_RTOL = 1e-9


@dataclasses.dataclass(frozen=True)
class CostVolumeStats:
    """What the cost volume skipped.

    samples: B*S*D*h*w (reference pixel, candidate, source) triples; skipped_samples: those behind
    the source camera or wholly outside its image (no channel work). candidates: B*D*h*w;
    skipped_candidates: those that land in no source view (their cost is 0).
    """

    samples: int
    skipped_samples: int
    candidates: int
    skipped_candidates: int

    @property
    def skipped_sample_fraction(self) -> float:
        return self.skipped_samples / self.samples if self.samples else 0.0

    @property
    def skipped_candidate_fraction(self) -> float:
        return self.skipped_candidates / self.candidates if self.candidates else 0.0


# --------------------------------------------------------------------------------------------
# Depth helpers


def inverse_depth_candidates(near, far, num_depths: int) -> torch.Tensor:
    """[B, num_depths] depths uniform in inverse depth, ordered as MVSplat orders them: index 0
    is ``far`` (smallest inverse depth), the last index is ``near``. near, far: [B] (or floats)
    with 0 < near < far, finite."""
    near_t = torch.as_tensor(near)
    far_t = torch.as_tensor(far)
    dtype = near_t.dtype if near_t.is_floating_point() else torch.float32
    near_t, far_t = near_t.to(dtype).reshape(-1), far_t.to(dtype).reshape(-1)
    if near_t.shape != far_t.shape:
        raise ValueError(f"near and far must have the same shape [B], got {list(near_t.shape)} "
                         f"and {list(far_t.shape)}")
    if not (isinstance(num_depths, int) and num_depths >= 1):
        raise ValueError(f"num_depths must be a positive int, got {num_depths!r}")
    if not bool(torch.isfinite(near_t).all() and torch.isfinite(far_t).all()):
        raise ValueError("near and far must be finite")
    if not bool((near_t > 0).all() and (far_t > near_t).all()):
        raise ValueError(f"need 0 < near < far, got near={near_t.tolist()} far={far_t.tolist()}")
    steps = torch.linspace(0, 1, num_depths, dtype=torch.float64)
    inv_far, inv_near = 1.0 / far_t.double(), 1.0 / near_t.double()
    inv = inv_far[:, None] + steps[None, :] * (inv_near - inv_far)[:, None]
    return (1.0 / inv).to(dtype)


def soft_argmax_depth(cost: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """Depth [B, h, w] from a cost volume [B, D, h, w]: softmax over D, the probability-weighted
    mean of the candidates' inverse depths, inverted. depths: [B, D] or [B, D, h, w]."""
    check_tensor("cost", cost, ("B", "D", None, None), FLOAT_DTYPES)
    if depths.dim() == 2:
        check_tensor("depths", depths, (cost.shape[0], cost.shape[1]), FLOAT_DTYPES)
        inv = (1.0 / depths)[:, :, None, None]
    else:
        check_tensor("depths", depths, tuple(cost.shape), FLOAT_DTYPES)
        inv = 1.0 / depths
    prob = torch.softmax(cost, dim=1)
    return 1.0 / (prob * inv.to(cost.dtype)).sum(1)


# --------------------------------------------------------------------------------------------
# Checks and geometry shared by both backends


def _check_inputs(ref_feats, src_feats, K_ref, K_src, ref_to_src, depths):
    sizes = {}
    check_tensor("ref_feats", ref_feats, ("B", "C", "h", "w"), FLOAT_DTYPES, sizes)
    check_tensor("src_feats", src_feats, ("B", "S", "C", "h", "w"), FLOAT_DTYPES, sizes)
    if src_feats.dtype != ref_feats.dtype:
        raise ValueError(f"src_feats must have the dtype of ref_feats ({ref_feats.dtype}), got "
                         f"{src_feats.dtype}")
    check_tensor("K_ref", K_ref, ("B", 3, 3), FLOAT_DTYPES, sizes, finite=True)
    check_tensor("K_src", K_src, ("B", "S", 3, 3), FLOAT_DTYPES, sizes, finite=True)
    check_tensor("ref_to_src", ref_to_src, ("B", "S", 4, 4), FLOAT_DTYPES, sizes, finite=True)
    if depths.dim() == 2:
        check_tensor("depths", depths, ("B", "D"), FLOAT_DTYPES, sizes, finite=True)
    else:
        check_tensor("depths", depths, ("B", "D", "h", "w"), FLOAT_DTYPES, sizes, finite=True)
    if sizes["S"] < 1 or sizes["C"] < 1 or sizes["D"] < 1:
        raise ValueError(f"need S, C, D >= 1, got S={sizes['S']} C={sizes['C']} D={sizes['D']}")
    if depths.numel() and not bool((depths > 0).all()):
        raise ValueError(f"depths must be > 0, got min {float(depths.min()):.3g}")
    for name, K in (("K_ref", K_ref), ("K_src", K_src)):
        Kd = K.detach().double().reshape(-1, 3, 3)
        scale = Kd.abs().amax(dim=(1, 2)).clamp_min(1e-300) ** 3
        det = torch.linalg.det(Kd).abs()
        if not bool((det > _SINGULAR_RTOL * scale).all()):
            raise ValueError(f"{name} must be invertible 3x3 intrinsics, got |det| "
                             f"{float(det.min()):.3g} (relative {float((det / scale).min()):.3g})")
    return sizes


def _homogeneous_pixel_centres(h: int, w: int, dtype) -> torch.Tensor:
    """[3, h*w] homogeneous pixel centres (j + 0.5, i + 0.5, 1), row-major."""
    uv = pixel_centers(h, w, dtype).reshape(-1, 2).T
    return torch.cat([uv, torch.ones(1, h * w, dtype=dtype)])


def _camera_params(K_ref, K_src, ref_to_src) -> torch.Tensor:
    """[B, S, 16] per-source constants of cl/cost_volume.cl's sample_taps, computed in float64:
    P = K_src R K_ref^-1, q = K_src t, the third row of R K_ref^-1 and t_z."""
    Kr = K_ref.detach().double()
    Ks = K_src.detach().double()
    R = ref_to_src.detach().double()[..., :3, :3]
    t = ref_to_src.detach().double()[..., :3, 3]
    A = R @ torch.linalg.inv(Kr)[:, None]
    P = Ks @ A
    q = (Ks @ t[..., None])[..., 0]
    return torch.cat([P.reshape(*P.shape[:2], 9), q, A[..., 2, :], t[..., 2:3]], dim=-1)


# --------------------------------------------------------------------------------------------
# torch reference (MVSplat style)


def plane_sweep_cost_volume_reference(ref_feats, src_feats, K_ref, K_src, ref_to_src, depths,
                                      return_stats: bool = False):
    """The cost volume as MVSplat computes it: per source, warp the source features onto every
    candidate plane with one grid_sample (a [B, C, D, h, w] volume), multiply by the reference
    features, sum over C, then average the sources. Differentiable by autograd."""
    sizes = _check_inputs(ref_feats, src_feats, K_ref, K_src, ref_to_src, depths)
    B, C, h, w, S, D = (sizes[k] for k in ("B", "C", "h", "w", "S", "D"))
    dtype = ref_feats.dtype
    # Gradients flow to the features only, as in the OpenCL backend.
    K_ref, K_src, ref_to_src, depths = (t.detach() for t in (K_ref, K_src, ref_to_src, depths))
    rays = torch.linalg.inv(K_ref.to(dtype)) @ _homogeneous_pixel_centres(h, w, dtype)  # [B, 3, hw]
    depth = (depths[:, :, None] if depths.dim() == 2 else depths.reshape(B, D, h * w)).to(dtype)
    depth = depth.expand(B, D, h * w)
    per_source = []
    valid_all = []
    for s in range(S):
        R = ref_to_src[:, s, :3, :3].to(dtype)
        t = ref_to_src[:, s, :3, 3].to(dtype)
        cam = (R @ rays)[:, :, None, :] * depth[:, None] + t[:, :, None, None]  # [B, 3, D, hw]
        pix = K_src[:, s].to(dtype) @ cam.reshape(B, 3, D * h * w)
        z = cam[:, 2].reshape(B, D * h * w)
        xy = pix[:, :2] / pix[:, 2:3]
        grid = torch.stack([2.0 * xy[:, 0] / w - 1.0, 2.0 * xy[:, 1] / h - 1.0], -1)
        valid = (z > Z_MIN) & torch.isfinite(grid).all(-1)
        # Points behind the camera go far outside the image (zeros); the clamp keeps huge
        # coordinates out of grid_sample's integer conversion without changing any value.
        grid = torch.where(valid[..., None], grid.clamp(-2.0, 2.0), torch.full_like(grid, -2.0))
        warped = F.grid_sample(src_feats[:, s], grid.reshape(B, D * h, w, 2), mode="bilinear",
                               padding_mode="zeros", align_corners=False)
        warped = warped.reshape(B, C, D, h, w)
        per_source.append((ref_feats[:, :, None] * warped).sum(1) / math.sqrt(C))
        if return_stats:
            ix = (xy[:, 0] - 0.5).reshape(B, D, h * w)
            iy = (xy[:, 1] - 0.5).reshape(B, D, h * w)
            inside = (ix > -1) & (ix < w) & (iy > -1) & (iy < h)
            valid_all.append(valid.reshape(B, D, h * w) & inside)
    cost = torch.stack(per_source, 0).mean(0)
    if not return_stats:
        return cost
    valid = torch.stack(valid_all, 1)  # [B, S, D, hw]
    stats = CostVolumeStats(samples=valid.numel(), skipped_samples=int((~valid).sum()),
                            candidates=B * D * h * w,
                            skipped_candidates=int((~valid.any(1)).sum()))
    return cost, stats


# --------------------------------------------------------------------------------------------
# OpenCL


def _sample_bits(h: int, w: int, depths: int) -> Tuple[int, int]:
    """Bits of the x and d fields of a binned sample (y | x | d packed in 32 bits)."""
    x_bits, d_bits = bits_needed(w - 1), bits_needed(depths - 1)
    if bits_needed(h - 1) + x_bits + d_bits > 32:
        raise ValueError(f"h={h}, w={w}, D={depths}: (y, x, d) must pack into 32 bits")
    return x_bits, d_bits


def _defines(rt, dtype, channels: int, sources: int):
    """Program specialisation: one build per (dtype, padded C, S); sizes are kernel arguments."""
    vec = rt.vector_width(dtype)  # channels per vector (16 floats with AVX-512)
    nvec = -(-channels // vec)
    # 16 candidates per geometry chunk where the compiler has 512-bit vectors, else one
    # 256-bit vector's worth (a wider vector aborts some CPU drivers' LLVM; see runtime)
    wide = (rt.limits.vector_width_double >= 8 if dtype == torch.float64
            else rt.limits.vector_width_float >= 16)
    chunk = 16 if wide else (4 if dtype == torch.float64 else 8)
    return rt.defines(dtype, VEC=vec, NVEC=nvec, NUM_SOURCES=sources, TILE=TILE,
                CHUNK=chunk), nvec * vec


def _launch(rt, kernel, shape, *args):
    """1D-3D launch; the groups run along dimension 0 (the kernels bound-check every id). On CPU
    drivers a few groups per core suffice."""
    local = (rt.local_size(kernel, cpu=16, gpu=128),) + (1,) * (len(shape) - 1)
    rt.launch(kernel, tuple(shape), local, *args)


def _pack(rt, feats: torch.Tensor, images: int, c: int, hw: int, rows: int, cp: int, defines):
    """NCHW features -> a pooled device buffer [images, rows, cp] (see cost_volume_pack)."""
    packed = rt.scratch((images, rows, cp), feats.dtype)
    k = rt.kernel(_PROGRAM, "cost_volume_pack", defines)
    vec = int(defines["VEC"])
    _launch(rt, k, (-(-rows // vec), cp // vec, images), rt.upload(feats), images, c,
               hw, rows, packed)
    return packed


def _unpack(rt, kernel, rows, images: int, c: int, hw: int, out, offset: int, vec: int):
    """Gradient rows [images, hw, cp] -> NCHW ``out`` from element ``offset`` on."""
    cp = rows.shape[-1]
    _launch(rt, kernel, (-(-hw // vec), cp // vec, images), rows, images,
            c, hw, offset, out)


def _forward_opencl(ref_feats, src_feats, cams, depths, dims, defines, cp):
    """Returns (cost, valid [B,S,hw] int32, empty [B,hw] int32, packed ref, packed src)."""
    rt = get_runtime()
    B, S, C, D, h, w = dims
    dtype = ref_feats.dtype
    hw = h * w
    ref_cl = _pack(rt, ref_feats.detach().contiguous(), B, C, hw, hw, cp, defines)
    src_cl = _pack(rt, src_feats.detach().contiguous(), B * S, C, hw, hw + 1, cp, defines)
    cost = rt.empty((B, D, h, w), dtype)
    valid = rt.empty((B, S, hw), torch.int32)
    empty = rt.empty((B, hw), torch.int32)
    k = rt.kernel(_PROGRAM, "cost_volume_forward", defines)
    _launch(rt, k, (w, h, B), ref_cl, src_cl, rt.upload(cams), rt.upload(depths),
               depths.dim() == 4, B, D, h,
               w, 1.0 / (S * math.sqrt(C)), cost, valid, empty)
    return cost.torch(), valid.torch(), empty.torch(), ref_cl, src_cl


def _backward_opencl(grad_cost, ref_cl, src_cl, cams, depths, valid, dims, defines,
                     need_ref: bool, need_src: bool):
    rt = get_runtime()
    B, S, C, D, h, w = dims
    dtype = ref_cl.dtype
    hw = h * w
    cp = ref_cl.shape[-1]
    tiles_x, tiles_y = w // TILE + 1, h // TILE + 1
    tiles = tiles_x * tiles_y
    scale = 1.0 / (S * math.sqrt(C))
    pixel_step = depths.dim() == 4
    grad_cost = grad_cost.contiguous().to(dtype)
    g_buf, cams_buf, depths_buf = (rt.upload(grad_cost), rt.upload(cams),
                                   rt.upload(depths))
    valid_buf = rt.upload(valid)
    k_ref = rt.kernel(_PROGRAM, "cost_volume_backward_ref", defines)
    k_starts = rt.kernel(_PROGRAM, "cost_volume_segment_starts", defines)
    k_tiles = rt.kernel(_PROGRAM, "cost_volume_backward_src_tiles", defines)
    k_gather = rt.kernel(_PROGRAM, "cost_volume_backward_src_gather", defines)
    k_unpack = rt.kernel(_PROGRAM, "cost_volume_unpack", defines)
    vec = int(defines["VEC"])
    rows = rt.scratch((S * hw, cp), dtype)  # channels-last gradient rows of one batch element
    err = rt.zeros((1,), torch.int32)
    grad_ref = rt.empty((B, C, h, w), dtype) if need_ref else None
    grad_src = rt.empty((B, S, C, h, w), dtype) if need_src else None
    partial = rt.scratch((S * tiles * (TILE + 1) ** 2, cp), dtype)
    key_bits = bits_needed(S * tiles)
    x_bits, d_bits = _sample_bits(h, w, D)
    # One batch element at a time bounds the binning buffers to S*D*h*w samples.
    for b in range(B):
        offsets = rt.scratch((S * hw,), torch.int32)
        n = exclusive_scan(rt, rt.upload(valid[b].reshape(-1)), S * hw, out=offsets)
        keys = rt.scratch((max(n, 1),), torch.int64)
        samples = rt.scratch((max(n, 1),), torch.int32)
        _launch(rt, k_ref, (w, h), src_cl, cams_buf, depths_buf, pixel_step, b, D,
                   h, w, scale, g_buf, valid_buf, offsets,
                   tiles_x, tiles, x_bits, d_bits, need_ref, rows, keys,
                   samples, err)
        if need_ref:
            _unpack(rt, k_unpack, rows, 1, C, hw, grad_ref, b * C * hw, vec)
        if not need_src:
            continue
        sorted_keys, sorted_samples = radix_sort_pairs(rt, keys, n, key_bits, values=samples)
        starts = rt.scratch((S * tiles + 1,), torch.int32)
        _launch(rt, k_starts, (S * tiles + 1,), sorted_keys, n, S * tiles, starts)
        _launch(rt, k_tiles, (tiles_x, tiles_y, S), ref_cl, cams_buf, depths_buf, pixel_step, b,
                   D, h, w, scale, g_buf, sorted_samples, starts,
                   tiles_x, tiles, x_bits, d_bits, partial, err)
        _launch(rt, k_gather, (w, h, S), partial, h, w, tiles_x,
                   tiles_y, rows)
        _unpack(rt, k_unpack, rows, S, C, hw, grad_src, b * S * C * hw, vec)
    if int(err.torch()[0]):
        raise RuntimeError("cost_volume backward: the recomputed samples disagree with the "
                           "forward's (a device that does not honour FP_CONTRACT OFF?)")
    return (grad_ref.torch() if need_ref else None), (grad_src.torch() if need_src else None)


class _PlaneSweepCostVolumeOpenCL(torch.autograd.Function):
    @staticmethod
    def forward(ctx, ref_feats, src_feats, cams, depths, dims):
        defines, cp = _defines(get_runtime(), ref_feats.dtype, dims[2], dims[1])
        cost, valid, empty, ref_cl, src_cl = _forward_opencl(ref_feats, src_feats, cams, depths,
                                                             dims, defines, cp)
        ctx.save_for_backward(cams, depths, valid)
        # The packed features stay on the device for the backward (pooled buffers).
        ctx.packed = (ref_cl, src_cl)
        ctx.dims, ctx.defines = dims, defines
        ctx.mark_non_differentiable(valid, empty)
        return cost, valid, empty

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_cost, *_):
        cams, depths, valid = ctx.saved_tensors
        need_ref, need_src = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        d_ref = d_src = None
        if need_ref or need_src:
            d_ref, d_src = _backward_opencl(grad_cost, *ctx.packed, cams, depths, valid,
                                            ctx.dims, ctx.defines, need_ref, need_src)
        return d_ref, d_src, None, None, None


def plane_sweep_cost_volume(ref_feats: torch.Tensor, src_feats: torch.Tensor,
                            K_ref: torch.Tensor, K_src: torch.Tensor, ref_to_src: torch.Tensor,
                            depths: torch.Tensor, backend: Optional[str] = None,
                            return_stats: bool = False
                            ) -> Union[torch.Tensor, Tuple[torch.Tensor, CostVolumeStats]]:
    """Plane-sweep correlation cost volume [B, D, h, w] (docs/design.md, family 1).

    ref_feats [B,C,h,w], src_feats [B,S,C,h,w] (float32 or float64, same dtype; both carry
    gradients), K_ref [B,3,3], K_src [B,S,3,3] pixel intrinsics of the feature maps, ref_to_src
    [B,S,4,4] reference-camera to source-camera transforms (OpenCV axes), depths [B,D] shared
    per batch or [B,D,h,w] per pixel (> 0; see :func:`inverse_depth_candidates`). Gradients
    flow to ref_feats and src_feats (cameras and depths are constants). With ``return_stats``
    also returns :class:`CostVolumeStats` (how many samples/candidates were skipped).
    """
    tensors = [t for t in (ref_feats, src_feats, K_ref, K_src, ref_to_src, depths)
               if isinstance(t, torch.Tensor)]
    dtype = ref_feats.dtype if isinstance(ref_feats, torch.Tensor) else None
    which = resolve_backend(backend, dtype=dtype, tensors=tensors)
    if which == "torch":
        return plane_sweep_cost_volume_reference(ref_feats, src_feats, K_ref, K_src, ref_to_src,
                                                 depths, return_stats=return_stats)
    sizes = _check_inputs(ref_feats, src_feats, K_ref, K_src, ref_to_src, depths)
    B, C, h, w, S, D = (sizes[k] for k in ("B", "C", "h", "w", "S", "D"))
    if S * h * w * D >= 2 ** 32:
        raise ValueError(f"cost volume too large for 32-bit sample counts: S={S} D={D} h={h} "
                         f"w={w}")
    _sample_bits(h, w, D)
    if B * h * w == 0:
        cost = ref_feats.new_zeros(B, D, h, w) + 0 * (ref_feats.sum() + src_feats.sum())
        stats = CostVolumeStats(0, 0, 0, 0)
        return (cost, stats) if return_stats else cost
    cams = _camera_params(K_ref, K_src, ref_to_src).to(dtype).contiguous()
    depths_real = depths.detach().to(dtype).contiguous()
    cost, valid, empty = _PlaneSweepCostVolumeOpenCL.apply(ref_feats, src_feats, cams,
                                                           depths_real, (B, S, C, D, h, w))
    if not return_stats:
        return cost
    samples = B * S * D * h * w
    stats = CostVolumeStats(samples=samples, skipped_samples=samples - int(valid.sum()),
                            candidates=B * D * h * w, skipped_candidates=int(empty.sum()))
    return cost, stats
