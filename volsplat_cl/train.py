"""Training and evaluation loops (`volsplat-cl train`), single process or torch.distributed.

Data order is a pure function of (seed, global example number): example ``e`` of the run draws
its scene and views from a generator seeded with (seed, e). A resumed run therefore sees exactly
the batches the uninterrupted run would have seen, with no iterator state to save, and every
rank of a distributed run draws disjoint examples (rank r takes slots r*b .. r*b+b-1 of each
global batch).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import time
import warnings
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from .arguments import ArgumentParser
from .config import apply_overrides
from .checkpoint import (CheckpointError, first_line, numpy_rng_state, read_checkpoint,
                         set_numpy_rng_state)
from .data import DatasetConfig, NotEnoughFrames, ViewSampler, ViewSamplerConfig, read_index
from .data.dataset import ChunkCache, make_example
from .inference import checkpoint_config
from .io import atomic_output, write_json
from .model.geometry import camera_span, unproject_depth
from .model.volsplat import VolSplat, VolSplatConfig
from .runtime import BACKENDS, backend_scope


@dataclasses.dataclass
class TrainConfig:
    data: str = ""                       # dataset directory (chunks + index.json)
    out: str = "runs/volsplat"           # checkpoints and logs
    preset: str = "cpu-small"
    head: str = "seed18"
    image_size: Sequence[int] = (64, 64)
    context_views: int = 2
    context_views_max: int = 0           # > context_views: each example draws V in [context_views, this]
    target_views: int = 2
    min_gap: int = 4
    max_gap: int = 12
    gap_warm_up_steps: int = 0
    near: float = 0.5
    far: float = 10.0
    # > 1: each training example's near and far, each scaled by its own log-uniform factor in
    # [1/J, J], so the depth cannot be learned as a place within one fixed candidate range
    near_far_jitter: float = 1.0
    voxel_size: Optional[float] = None   # None: the preset's
    model_overrides: str = ""            # "depth.ncc_prior=false,lift.channels=48": model config fields
    batch_size: int = 1                  # per process
    steps: int = 1000
    lr: float = 2e-4
    weight_decay: float = 0.01
    grad_clip: float = 0.5
    lpips_weight: float = 0.05
    lpips_net: str = "alex"
    depth_weight: float = 0.0            # depth_loss against ground truth, if present
    # cross-entropy of the coarse candidates against the ground truth's two nearest, beside
    # each L1 depth term: the soft-argmax alone lets the softmax saturate on one candidate, its
    # gradient vanish, and the refinement learn depth from appearance instead (it did, at lr 1e-3)
    depth_ce_weight: float = 0.1
    # > 0: the depth loss only on examples whose context cameras span less than this (metres),
    # where the render loss says little about depth (targets near the cameras render alike at
    # any depth); elsewhere the renders alone shape it
    depth_max_span: float = 0.0
    # multi-view depth consistency, no ground truth: each context view's depth against every
    # other's where its points land in that view within a factor CONSISTENCY_BAND (larger gaps
    # are occlusions). Points of different views that agree to within a voxel share it.
    depth_consistency_weight: float = 0.0
    flip: bool = True
    photometric_aug: bool = False        # per context view: exposure, white balance, gamma, noise, blur
    stage: str = "full"                  # "full": Gaussians and renders; "depth": depth stages alone
    init_from: str = ""                  # start from this checkpoint's weights (matching names)
    overfit: bool = False                # repeat example 0 at every step (debugging, tests)
    eval_every: int = 0                  # 0: never
    eval_examples: int = 4
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    workers: int = 0
    progress: bool = True


# --------------------------------------------------------------------------------------------
# data


class StepExamples(Dataset):
    """Example ``e`` = scene and views drawn with a generator seeded by (seed, e)."""

    def __init__(self, cfg: TrainConfig, stage: str = "train", cache_chunks: int = 4):
        self.cfg = cfg
        self.index = sorted(read_index(cfg.data).items())
        if not self.index:
            raise ValueError(f"{cfg.data}: index.json lists no scenes")
        self.dataset_config = DatasetConfig(root=cfg.data, image_size=tuple(cfg.image_size),
                                            near=cfg.near, far=cfg.far,
                                            with_depth=cfg.depth_weight > 0 or cfg.stage == "depth")
        views = range(cfg.context_views, max(cfg.context_views, cfg.context_views_max) + 1)
        self.samplers = [ViewSampler(ViewSamplerConfig(
            num_context_views=v, num_target_views=cfg.target_views,
            min_distance_between_context_views=cfg.min_gap,
            max_distance_between_context_views=cfg.max_gap,
            warm_up_steps=cfg.gap_warm_up_steps,
            initial_min_distance_between_context_views=max(v - 1, cfg.min_gap // 2),
            initial_max_distance_between_context_views=max(cfg.min_gap, cfg.max_gap // 2)), stage)
            for v in views]
        self.flip = cfg.flip and stage == "train"
        self.augment = cfg.photometric_aug and stage == "train"
        self.near_far_jitter = cfg.near_far_jitter if stage == "train" else 1.0
        self._chunks = ChunkCache(cache_chunks)
        self.examples_per_step = 1

    def __len__(self):  # examples are addressed by number; the sampler bounds them
        return 2 ** 62

    def __getitem__(self, e: int) -> dict:
        if self.cfg.overfit:
            e = 0
        gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + int(e))
        sampler = self.samplers[0]
        if len(self.samplers) > 1:
            sampler = self.samplers[int(torch.randint(len(self.samplers), (), generator=gen))]
        sampler.global_step = int(e) // max(1, self.examples_per_step)
        for _ in range(len(self.index)):
            key, path = self.index[int(torch.randint(len(self.index), (), generator=gen))]
            raw = self._chunks.scene(path, key)
            try:
                context, target = sampler.sample(len(raw["images"]), gen, scene=key)
            except NotEnoughFrames:
                continue
            break
        else:
            raise ValueError(f"{self.cfg.data}: no scene has enough frames for a context gap "
                             f"of {self.cfg.min_gap}")
        out = make_example(raw, path, self.dataset_config, context, target, 0)
        if self.flip and bool(torch.rand((), generator=gen) < 0.5):
            out["context"], out["target"] = flip_views(out["context"]), flip_views(out["target"])
        if self.augment:
            out["context"]["images"] = photometric_jitter(out["context"]["images"], gen)
        if self.near_far_jitter > 1:  # drawn last: the examples stay those of an unjittered run
            u = torch.rand(2, generator=gen, dtype=torch.float64)
            scale = self.near_far_jitter ** (2 * u - 1)
            for part in ("context", "target"):
                out[part]["near"] = out[part]["near"] * float(scale[0])
                out[part]["far"] = out[part]["far"] * float(scale[1])
        return out


def photometric_jitter(images: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Each of [V,3,H,W] as another camera and exposure might have taken it: gain 0.7-1.3,
    white balance ±8% per channel, gamma 0.8-1.25, sensor noise σ ≤ 0.02, and for a third of
    the views a Gaussian blur (σ 0.3-1 px). Photographs differ between views like this; the
    renders, and so the targets, do not."""
    v = images.shape[0]

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(shape or (v,), generator=gen, dtype=images.dtype)

    x = images.clamp(0, 1) ** torch.exp(u(-0.22, 0.22))[:, None, None, None]
    x = x * (u(0.7, 1.3)[:, None] * u(0.92, 1.08, v, 3))[:, :, None, None]
    blur = torch.rand(v, generator=gen) < 1 / 3
    sigma = u(0.3, 1.0)
    out = []
    for i in range(v):
        xi = x[i]
        if bool(blur[i]):
            r = torch.arange(-2, 3, dtype=x.dtype)
            k = torch.exp(-0.5 * (r / sigma[i]) ** 2)
            k = k / k.sum()
            xi = F.conv2d(F.pad(xi[:, None], (2, 2, 0, 0), mode="replicate"), k.view(1, 1, 1, 5))
            xi = F.conv2d(F.pad(xi, (0, 0, 2, 2), mode="replicate"), k.view(1, 1, 5, 1))[:, 0]
        out.append(xi)
    x = torch.stack(out)
    noise = torch.randn(x.shape, generator=gen, dtype=x.dtype) * u(0.0, 0.02)[:, None, None, None]
    return (x + noise).clamp(0, 1)


def flip_views(views: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Mirror images left-right and the world with them: viewmat' = F·V·S with
    F = S = diag(-1, 1, 1, 1) keeps every rotation proper, cx' = W - cx keeps fx positive."""
    out = dict(views)
    w = views["images"].shape[-1]
    out["images"] = views["images"].flip(-1)
    if "depths" in views:
        out["depths"] = views["depths"].flip(-1)
    ks = views["Ks"].clone()
    ks[..., 0, 2] = w - ks[..., 0, 2]
    out["Ks"] = ks
    s = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=views["viewmats"].dtype))
    out["viewmats"] = s @ views["viewmats"] @ s
    return out


class _RankSlots(torch.utils.data.Sampler):
    """Global example numbers of this rank from ``start_step`` on."""

    def __init__(self, start_step: int, steps: int, batch: int, rank: int, world: int):
        self.start, self.steps, self.batch, self.rank, self.world = start_step, steps, batch, rank, world

    def __iter__(self):
        for step in range(self.start, self.steps):
            base = step * self.batch * self.world + self.rank * self.batch
            yield from range(base, base + self.batch)

    def __len__(self):
        return max(0, self.steps - self.start) * self.batch


def _collate(items: List[dict]) -> dict:
    out = {"scene": [it["scene"] for it in items]}
    for part in ("context", "target"):
        out[part] = {k: torch.stack([it[part][k] for it in items]) for k in items[0][part]}
    return out


# --------------------------------------------------------------------------------------------
# model, loss, checkpoints


def build_model(cfg: TrainConfig) -> VolSplat:
    mcfg = VolSplatConfig.preset(cfg.preset, cfg.head)
    if cfg.voxel_size is not None:
        mcfg.lift.voxel_size = float(cfg.voxel_size)
    apply_overrides(mcfg, cfg.model_overrides)
    return VolSplat(mcfg)


def render_targets(model: VolSplat, batch: dict):
    ctx, tgt = batch["context"], batch["target"]
    net = model.module if hasattr(model, "module") else model
    gaussians, aux = model(ctx["images"], ctx["Ks"], ctx["viewmats"], ctx["near"][:, 0],
                           ctx["far"][:, 0], return_aux=True)
    h, w = tgt["images"].shape[-2:]
    images, _ = net.render(gaussians, tgt["viewmats"], tgt["Ks"], h, w)
    return images, gaussians, aux


def compute_loss(cfg: TrainConfig, pred: torch.Tensor, batch: dict, aux: dict):
    """pred [B,T,H,W,3] -> (total loss, parts)."""
    gt = batch["target"]["images"].permute(0, 1, 3, 4, 2)
    mse = F.mse_loss(pred, gt)
    parts = {"mse": mse.detach()}
    loss = mse
    if cfg.lpips_weight > 0:
        from .metrics import lpips
        lp = lpips(pred.flatten(0, 1).clamp(0, 1), gt.flatten(0, 1), net=cfg.lpips_net).mean()
        loss = loss + cfg.lpips_weight * lp
        parts["lpips"] = lp.detach()
    if cfg.depth_weight > 0 and "depths" in batch["context"]:
        true_depth = batch["context"]["depths"]
        if cfg.depth_max_span > 0:  # the other examples' depth counts as unknown (0)
            narrow = camera_span(batch["context"]["viewmats"]) < cfg.depth_max_span
            true_depth = true_depth * narrow.to(true_depth.dtype)[:, None, None, None]
        dl, _, ce = depth_loss(cfg, aux, true_depth)
        loss = loss + cfg.depth_weight * dl
        parts["depth"] = dl.detach()
        parts["depth_ce"] = ce.detach()
    if cfg.depth_consistency_weight > 0:
        ctx = batch["context"]
        dc = multiview_depth_consistency(aux["depth"], ctx["Ks"], ctx["viewmats"])
        loss = loss + cfg.depth_consistency_weight * dc
        parts["depth_consistency"] = dc.detach()
    with torch.no_grad():
        parts["psnr"] = -10 * torch.log10(F.mse_loss(pred.clamp(0, 1), gt).clamp_min(1e-10))
    return loss, parts


def inverse_depth_l1(pred: torch.Tensor, gt: torch.Tensor):
    """(mean |1/pred - 1/gt| in 1/m, mean AbsRel) over pixels with ground truth (gt > 0)."""
    valid = gt > 0
    if not bool(valid.any()):
        zero = pred.sum() * 0
        return zero, zero.detach()
    p, g = pred[valid], gt[valid]
    l1 = (1.0 / p - 1.0 / g).abs().mean()
    return l1, ((p - g).abs() / g).mean().detach()


# depth ratios beyond this between a view's point and the other view's depth where it lands are
# taken for occlusions (or gross errors) and left out of the consistency loss
CONSISTENCY_BAND = 1.25


def multiview_depth_consistency(depth: torch.Tensor, Ks: torch.Tensor,
                                viewmats: torch.Tensor) -> torch.Tensor:
    """Mean |log z_ab - log d_b(u_ab)| over ordered pairs of views (a, b): z_ab is the depth in
    view b of view a's pixel unprojected with its depth, d_b(u_ab) view b's depth bilinearly
    read where that point lands. Pairs count where the point lands inside b in front of its
    camera and the ratio is within CONSISTENCY_BAND. depth [B,V,H,W], Ks [B,V,3,3] (pixels of
    the depth map), viewmats [B,V,4,4] world-to-camera; differentiable in both depths."""
    b, v, h, w = depth.shape
    points = unproject_depth(depth, Ks, viewmats)  # [B,V,H,W,3]
    total = depth.new_zeros(())
    count = depth.new_zeros(())
    band = math.log(CONSISTENCY_BAND)
    for a in range(v):
        for o in range(v):
            if a == o:
                continue
            rot, trans = viewmats[:, o, :3, :3], viewmats[:, o, :3, 3]
            cam = torch.einsum("bij,bhwj->bhwi", rot, points[:, a]) + trans[:, None, None]
            z = cam[..., 2]
            front = z > 1e-3
            uvw = torch.einsum("bij,bhwj->bhwi", Ks[:, o], cam)
            uv = uvw[..., :2] / uvw[..., 2:].clamp_min(1e-3)
            # pixel centres sit at half-integers (gaussian_math.pixel_centers)
            grid = torch.stack([uv[..., 0] / w * 2 - 1, uv[..., 1] / h * 2 - 1], -1)
            inside = front & (grid.abs() <= 1).all(-1)
            seen = F.grid_sample(depth[:, o, None], grid.detach().where(inside[..., None], 0.0),
                                 mode="bilinear", padding_mode="border",
                                 align_corners=False)[:, 0]
            gap = (z.clamp_min(1e-3).log() - seen.clamp_min(1e-3).log()).abs()
            use = inside & (gap < band)
            total = total + torch.where(use, gap, torch.zeros_like(gap)).sum()
            count = count + use.sum()
    return total / count.clamp_min(1.0)


def candidate_cross_entropy(logits: torch.Tensor, candidates: torch.Tensor,
                            gt: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of logits [B,V,D,h,w] over depth candidates [B,V,D] (ordered by
    inverse depth) against the ground truth gt [B,V,H,W] (0 = unknown): the target puts the
    ground truth's inverse depth, averaged over each low-resolution cell, on its two nearest
    candidates, linearly; cells with under half their pixels known are left out."""
    b, v, d, h, w = logits.shape
    known = (gt > 0).to(logits.dtype).flatten(0, 1)[:, None]
    inv = torch.where(gt > 0, 1.0 / gt.clamp_min(1e-12), torch.zeros_like(gt)).flatten(0, 1)[:, None]
    share = F.adaptive_avg_pool2d(known, (h, w))[:, 0]
    inv = (F.adaptive_avg_pool2d(inv.to(logits.dtype), (h, w))[:, 0] / share.clamp_min(1e-6))
    cand = (1.0 / candidates).flatten(0, 1).to(logits.dtype)  # [N, D], increasing
    if bool((cand[:, 1:] < cand[:, :-1]).any()):
        cand, order = cand.sort(1)
        logits = torch.gather(logits.flatten(0, 1), 1, order[:, :, None, None].expand(-1, -1, h, w))
        logits = logits.view(b, v, d, h, w)
    hi = torch.searchsorted(cand.contiguous(), inv.flatten(1).contiguous()).clamp(1, d - 1)  # [N, h*w]
    lo = hi - 1
    c_lo, c_hi = torch.gather(cand, 1, lo), torch.gather(cand, 1, hi)
    frac = ((inv.flatten(1) - c_lo) / (c_hi - c_lo)).clamp(0, 1)
    logp = torch.log_softmax(logits.flatten(0, 1).flatten(2), 1)  # [N, D, h*w]
    nll = -((1 - frac) * torch.gather(logp, 1, lo[:, None])[:, 0]
            + frac * torch.gather(logp, 1, hi[:, None])[:, 0])
    use = (share.flatten(1) >= 0.5).to(nll.dtype)
    return (nll * use).sum() / use.sum().clamp_min(1.0)


def depth_loss(cfg: "TrainConfig", d: dict, gt: torch.Tensor):
    """(L1 inverse depth of the full-resolution depth + depth_ce_weight x the coarse
    candidates' cross-entropy, AbsRel, the cross-entropy)."""
    l1, abs_rel = inverse_depth_l1(d["depth"], gt)
    ce = candidate_cross_entropy(d["coarse_logits"], d["candidates"], gt)
    return l1 + cfg.depth_ce_weight * ce, abs_rel, ce


def depth_stage_loss(cfg: "TrainConfig", model, batch: dict):
    """The depth-first stage: :func:`depth_loss` of every context view against ground truth."""
    ctx = batch["context"]
    if "depths" not in ctx:
        raise ValueError("--stage depth needs ground-truth depth in the data (make-data writes it)")
    net = model.module if hasattr(model, "module") else model
    d = net.predict_depth(ctx["images"], ctx["Ks"], ctx["viewmats"], ctx["near"][:, 0],
                          ctx["far"][:, 0])
    loss, abs_rel, ce = depth_loss(cfg, d, ctx["depths"])
    return loss, {"depth": loss.detach(), "depth_ce": ce.detach(), "abs_rel": abs_rel}


def make_optimizer(cfg: TrainConfig, model):
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total = max(2, cfg.steps)
    # OneCycleLR divides by its warm-up length in steps: keep it at least 2 steps long
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=total,
                                                pct_start=min(0.75, max(0.05, 2.5 / total)),
                                                anneal_strategy="cos",
                                                cycle_momentum=False)
    return opt, sched


def _rng_state() -> dict:
    """Every RNG's state as plain data (checkpoints are read with weights_only=True)."""
    return {"torch": torch.get_rng_state(), "numpy": numpy_rng_state(),
            "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    set_numpy_rng_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: str, model, opt, sched, step: int, cfg: TrainConfig) -> None:
    """Atomic: a temp file in the same directory, then rename over ``path``."""
    net = model.module if hasattr(model, "module") else model
    state = {"model": net.state_dict(), "optimizer": opt.state_dict(),
             "scheduler": sched.state_dict(), "step": step, "rng": _rng_state(),
             "train_config": dataclasses.asdict(cfg),
             "model_config": dataclasses.asdict(net.config)}
    with atomic_output(path, ".pt") as tmp:
        torch.save(state, tmp)


def export_checkpoint(src: str, dst: str, command: Optional[str] = None,
                      model_overrides: str = "") -> Dict[str, object]:
    """The inference part of a training checkpoint: weights, model and train configs, step (no
    optimizer, scheduler or RNG state), at ``dst``; beside it ``<dst stem>.json`` records the
    configs, the parameter count, ``command`` (how the run was made) and ``model_overrides``.
    Both written atomically. Returns the JSON record.

    ``model_overrides`` ("depth.ncc_stride=0", as ``train --model-overrides``) changes model
    config fields that leave the weights' shapes alone, for inference: the JSON keeps them, so
    the card says how the shipped config differs from the trained one."""
    state = read_checkpoint(src)
    missing = {"model", "model_config", "train_config", "step"} - set(state)
    if missing:
        raise CheckpointError(f"{src}: not a volsplat-cl training checkpoint (missing "
                              f"{sorted(missing)})")
    model_config = state["model_config"]
    if model_overrides:
        model_config = dataclasses.asdict(checkpoint_config(src, state, model_overrides))
    slim = {k: state[k] for k in ("model", "train_config", "step")}
    slim["model_config"] = model_config
    with atomic_output(dst, ".pt") as tmp:
        torch.save(slim, tmp)
    record = {"checkpoint": os.path.basename(dst), "step": int(state["step"]),
              "parameters": int(sum(v.numel() for v in state["model"].values())),
              "command": command, "model_overrides": model_overrides,
              "train_config": state["train_config"], "model_config": model_config}
    write_json(os.path.splitext(dst)[0] + ".json", record)
    return record


# --------------------------------------------------------------------------------------------
# the loop


def init_weights(model: VolSplat, path: str) -> List[str]:
    """Copy into ``model`` the weights the checkpoint at ``path`` trained: all of them, or for
    a depth-stage run the backbone and depth stages only (its other weights never learned).
    Returns the names left at initialisation."""
    state = read_checkpoint(path)
    weights = state.get("model")
    if not isinstance(weights, dict):
        raise ValueError(f"--init-from {path}: not a volsplat-cl checkpoint (no 'model' weights)")
    train_config = state.get("train_config")
    if isinstance(train_config, dict) and train_config.get("stage") == "depth":
        weights = {k: v for k, v in weights.items() if k.startswith(("backbone.", "depth."))}
    own = model.state_dict()
    mismatched = [k for k, v in weights.items() if k in own and own[k].shape != v.shape]
    if mismatched:
        raise ValueError(f"--init-from {path}: shapes differ for {mismatched[:3]} (another "
                         "model configuration)")
    taken = {k: v for k, v in weights.items() if k in own}
    if not taken:
        raise ValueError(f"--init-from {path}: no weight matches this model")
    model.load_state_dict(taken, strict=False)
    return sorted(set(own) - set(taken))


TRAIN_STAGES = ("full", "depth")


def _resume(path: str, model, opt, sched) -> int:
    """Weights, optimizer, scheduler and RNG states from training checkpoint ``path``; its step."""
    state = read_checkpoint(path)
    missing = {"model", "optimizer", "scheduler", "step", "rng"} - set(state)
    if missing:
        raise CheckpointError(f"--resume: {path} is not a training checkpoint (missing "
                              f"{sorted(missing)})")
    try:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        _set_rng_state(state["rng"])
        return int(state["step"])
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise CheckpointError(f"--resume: {path} does not fit this run's model or optimizer "
                              f"({type(exc).__name__}: {first_line(exc)})") from None


def _distributed() -> bool:
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def _init_distributed():
    if not _distributed():
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend=os.environ.get("VOLSPLAT_DIST_BACKEND", "gloo"))
    return dist.get_rank(), dist.get_world_size()


def evaluate(model, cfg: TrainConfig, examples: int) -> Dict[str, float]:
    """Mean PSNR over ``examples`` fixed validation examples (seed-offset draws)."""
    ds = StepExamples(dataclasses.replace(cfg, seed=cfg.seed + 7919, flip=False), stage="val")
    net = model.module if hasattr(model, "module") else model
    was_training = net.training
    net.eval()
    psnrs, abs_rels = [], []
    with torch.no_grad():
        for e in range(examples):
            batch = _collate([ds[e]])
            if cfg.stage == "depth":
                abs_rels.append(float(depth_stage_loss(cfg, net, batch)[1]["abs_rel"]))
                continue
            pred, _, _ = render_targets(net, batch)
            gt = batch["target"]["images"].permute(0, 1, 3, 4, 2)
            psnrs.append(float(-10 * torch.log10(F.mse_loss(pred.clamp(0, 1), gt))))
    net.train(was_training)
    if cfg.stage == "depth":
        return {"val_abs_rel": float(np.mean(abs_rels))}
    return {"val_psnr": float(np.mean(psnrs))}


def train(cfg: TrainConfig, resume: bool = False, stop_at: Optional[int] = None,
          backend: Optional[str] = None) -> List[dict]:
    """Run (or continue) training; returns the logged history of this process.

    ``stop_at`` ends this run after that global step (as an interruption would; the schedule
    still spans ``cfg.steps``). ``backend`` is the kernel backend of this process (default: the
    process default); it is a choice of where the run goes, not of the run, so no checkpoint
    holds it."""
    check_config(cfg)
    rank, world = _init_distributed()
    if cfg.stage == "depth" and world > 1:
        raise ValueError("--stage depth runs in one process (it calls the depth stages directly)")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    model = build_model(cfg)
    if cfg.init_from and not (resume and os.path.exists(os.path.join(cfg.out, "checkpoint.pt"))):
        init_weights(model, cfg.init_from)
    opt, sched = make_optimizer(cfg, model)
    ckpt = os.path.join(cfg.out, "checkpoint.pt")
    start = 0
    if resume and os.path.exists(ckpt):
        start = _resume(ckpt, model, opt, sched)
    elif resume:
        warnings.warn(f"--resume: no checkpoint at {ckpt}; starting from step 0", RuntimeWarning)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model)
    ds = StepExamples(cfg)
    ds.examples_per_step = cfg.batch_size * world
    loader = DataLoader(ds, batch_size=cfg.batch_size, collate_fn=_collate,
                        sampler=_RankSlots(start, cfg.steps, cfg.batch_size, rank, world),
                        num_workers=cfg.workers, persistent_workers=False)
    history: List[dict] = []
    bar = None
    if cfg.progress and rank == 0:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=start, desc="train", dynamic_ncols=True)
    model.train()
    t_last, images_since = time.perf_counter(), 0
    step = start
    with backend_scope(backend):
        for batch in loader:
            t_step = time.perf_counter()
            if cfg.stage == "depth":
                loss, parts = depth_stage_loss(cfg, model, batch)
                num_gaussians, views = 0.0, batch["context"]["images"].shape[:2]
            else:
                pred, gaussians, aux = render_targets(model, batch)
                loss, parts = compute_loss(cfg, pred, batch, aux)
                num_gaussians = gaussians.num / max(1, gaussians.batch_size)
                views = pred.shape[:2]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            step += 1
            images = views[0] * views[1] * world
            images_since += images
            seconds = time.perf_counter() - t_step  # this step's compute, data loading excluded
            record = {"step": step, "loss": float(loss.detach()), "grad_norm": float(grad_norm),
                      "sec_per_step": seconds, "images_per_sec": images / max(1e-9, seconds),
                      "gaussians": num_gaussians,
                      "lr": sched.get_last_lr()[0], **{k: float(v) for k, v in parts.items()}}
            if cfg.eval_every and step % cfg.eval_every == 0 and rank == 0:
                record.update(evaluate(model, cfg, cfg.eval_examples))
            history.append(record)
            if bar is not None:
                now = time.perf_counter()
                bar.set_postfix(loss=f"{record['loss']:.4f}",
                                psnr=f"{record.get('psnr', float('nan')):.2f}",
                                img_s=f"{images_since / max(1e-9, now - t_last):.1f}")
                bar.update(1)
                if step % cfg.log_every == 0:
                    t_last, images_since = now, 0
            if rank == 0 and (step % cfg.checkpoint_every == 0 or step == cfg.steps):
                save_checkpoint(ckpt, model, opt, sched, step, cfg)
                _append_log(cfg.out, history[-1])
            if stop_at is not None and step >= stop_at:
                break
    if bar is not None:
        bar.close()
    return history


def _append_log(out: str, record: dict) -> None:
    with open(os.path.join(out, "log.jsonl"), "a") as f:
        f.write(json.dumps(record) + "\n")


# --help of every `volsplat-cl train` option (one per TrainConfig field; tests check that none
# is missing). %(default)s is argparse's.
OPTION_HELP = {
    "data": "dataset directory: RE10K-format chunks and index.json (volsplat-cl make-data)",
    "out": "directory for checkpoint.pt and log.jsonl (default %(default)s)",
    "preset": "model size (default %(default)s)",
    "head": "Gaussian head (default %(default)s)",
    "image_size": "training image height and width, multiples of 4 (default 64 64)",
    "context_views_max": "draw each example's context-view count from [--context-views, this] "
                         "(default 0: always --context-views)",
    "context_views": "context views per example (default %(default)s)",
    "target_views": "target views rendered per example (default %(default)s)",
    "min_gap": "smallest frame gap between the outer context views (default %(default)s)",
    "max_gap": "largest frame gap between the outer context views (default %(default)s)",
    "gap_warm_up_steps": "steps over which the context gap widens to min/max-gap "
                         "(default %(default)s: from the start)",
    "near": "nearest depth of the cost volume, world units (default %(default)s)",
    "far": "farthest depth of the cost volume, world units (default %(default)s)",
    "near_far_jitter": "scale each training example's near and far by its own log-uniform "
                       "factor in [1/J, J] (default %(default)s: fixed)",
    "voxel_size": "voxel edge, world units (default: the preset's)",
    "model_overrides": "model config fields to change, e.g. 'depth.ncc_prior=false,"
                       "depth.num_depths=32' (ablations; default: none)",
    "batch_size": "examples per step and process (default %(default)s)",
    "steps": "optimizer steps of the whole run, also the schedule length (default %(default)s)",
    "lr": "peak learning rate of the one-cycle schedule (default %(default)s)",
    "weight_decay": "AdamW weight decay (default %(default)s)",
    "grad_clip": "gradient norm clip (default %(default)s)",
    "lpips_weight": "weight of the LPIPS loss, 0 to skip it (default %(default)s)",
    "lpips_net": "LPIPS network of the loss (default %(default)s)",
    "depth_weight": "weight of the depth loss (L1 on inverse depth, plus the candidates' "
                    "cross-entropy) against the chunks' depth maps, 0 to skip it "
                    "(default %(default)s)",
    "depth_consistency_weight": "weight of the multi-view depth consistency loss (each "
                                "context view's depth against the others' where its points "
                                "land; no ground truth), 0 to skip it (default %(default)s)",
    "depth_max_span": "apply the depth loss only to examples whose context cameras span "
                      "less than this many metres, 0 for all (default %(default)s)",
    "depth_ce_weight": "weight, inside each depth loss, of the coarse depth candidates' "
                       "cross-entropy against the ground truth (default %(default)s)",
    "flip": "mirror half the examples left-right (default: on)",
    "photometric_aug": "per context view: exposure, white balance, gamma, sensor noise, blur "
                       "(default: off)",
    "stage": "'full': Gaussians and renders; 'depth': the depth stages alone, on ground-truth "
             "depth (default %(default)s)",
    "init_from": "start from this checkpoint's weights (a depth-stage run gives its backbone "
                 "and depth stages; default: none)",
    "overfit": "repeat example 0 at every step (debugging; default: off)",
    "eval_every": "validation PSNR every N steps, 0 never (default %(default)s)",
    "eval_examples": "validation examples per evaluation (default %(default)s)",
    "checkpoint_every": "write OUT/checkpoint.pt every N steps and at the end (default %(default)s)",
    "log_every": "steps per progress-bar throughput window (default %(default)s)",
    "seed": "seed of the weights and of the data order (default %(default)s)",
    "workers": "DataLoader worker processes (default %(default)s)",
    "progress": "progress bar (default: on)",
}


def build_parser() -> argparse.ArgumentParser:
    from .model.heads import HEADS
    from .model.volsplat import PRESETS

    p = ArgumentParser(prog="volsplat-cl train", description="Train VolSplat.")
    defaults = TrainConfig()
    choices = {"preset": PRESETS, "head": tuple(HEADS), "lpips_net": ("alex", "vgg"),
               "stage": TRAIN_STAGES}
    for field in dataclasses.fields(TrainConfig):
        name = "--" + field.name.replace("_", "-")
        default = getattr(defaults, field.name)
        helptext = OPTION_HELP.get(field.name)
        if field.name == "image_size":
            p.add_argument(name, type=int, nargs=2, default=list(default), metavar=("H", "W"),
                           help=helptext)
        elif isinstance(default, bool):
            p.add_argument(name, action=argparse.BooleanOptionalAction, default=default,
                           help=helptext)
        elif field.name in ("voxel_size",):
            p.add_argument(name, type=float, default=default, help=helptext)
        elif field.name in choices:
            p.add_argument(name, choices=choices[field.name], default=default, help=helptext)
        else:
            p.add_argument(name, type=type(default), default=default, help=helptext)
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="kernel backend (default: $VOLSPLAT_BACKEND or auto)")
    return p


def check_config(cfg: TrainConfig) -> None:
    """Bad values of a run fail here, before any work, in one line naming the option."""
    if not cfg.data:
        raise ValueError("--data: a dataset directory is required")
    if not os.path.isdir(cfg.data):
        raise FileNotFoundError(f"--data {cfg.data}: no such dataset directory")
    if not os.path.isfile(os.path.join(cfg.data, "index.json")):
        raise FileNotFoundError(f"--data {cfg.data}: the directory has no index.json "
                                "(make one with volsplat-cl make-data)")
    size = tuple(cfg.image_size)
    if len(size) != 2 or any(not isinstance(v, int) or v < 4 or v % 4 for v in size):
        raise ValueError(f"--image-size: expected two positive multiples of 4, got {list(size)}")
    if not 0 < cfg.near < cfg.far < float("inf"):
        raise ValueError(f"--near/--far: expected 0 < near < far, got {cfg.near} and {cfg.far}")
    if not cfg.near_far_jitter >= 1:
        raise ValueError(f"--near-far-jitter: expected >= 1, got {cfg.near_far_jitter}")
    if not cfg.near * cfg.near_far_jitter < cfg.far / cfg.near_far_jitter:
        raise ValueError(f"--near-far-jitter: expected near·J < far/J so every draw keeps "
                         f"near < far, got J={cfg.near_far_jitter} with near {cfg.near} and "
                         f"far {cfg.far}")
    if cfg.voxel_size is not None and not cfg.voxel_size > 0:
        raise ValueError(f"--voxel-size: expected > 0, got {cfg.voxel_size}")
    at_least = {"context_views": 2, "target_views": 1, "min_gap": 1, "batch_size": 1, "steps": 1,
                "eval_examples": 1, "checkpoint_every": 1, "log_every": 1, "gap_warm_up_steps": 0,
                "eval_every": 0, "workers": 0}
    for name, low in at_least.items():
        if getattr(cfg, name) < low:
            raise ValueError(f"--{name.replace('_', '-')}: expected >= {low}, "
                             f"got {getattr(cfg, name)}")
    if cfg.max_gap < cfg.min_gap:
        raise ValueError(f"--max-gap: expected >= --min-gap {cfg.min_gap}, got {cfg.max_gap}")
    if cfg.stage not in TRAIN_STAGES:
        raise ValueError(f"--stage: expected one of {TRAIN_STAGES}, got {cfg.stage!r}")
    if cfg.context_views_max and cfg.context_views_max < cfg.context_views:
        raise ValueError(f"--context-views-max: expected 0 or >= --context-views "
                         f"{cfg.context_views}, got {cfg.context_views_max}")
    if cfg.init_from and not os.path.isfile(cfg.init_from):
        raise FileNotFoundError(f"--init-from {cfg.init_from}: no such checkpoint")
    for name in ("lr", "grad_clip"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')}: expected > 0, got {getattr(cfg, name)}")
    for name in ("weight_decay", "lpips_weight", "depth_weight", "depth_ce_weight",
                 "depth_max_span", "depth_consistency_weight"):
        if not getattr(cfg, name) >= 0:
            raise ValueError(f"--{name.replace('_', '-')}: expected >= 0, got {getattr(cfg, name)}")


def train_main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    resume = args.resume
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)}
    values["image_size"] = tuple(values["image_size"])
    cfg = TrainConfig(**values)
    history = train(cfg, resume=resume, backend=args.backend)
    if history and (not _distributed() or dist.get_rank() == 0):
        last = history[-1]
        print(json.dumps({k: last[k] for k in ("step", "loss", "psnr", "gaussians") if k in last}))
    if _distributed() and dist.is_initialized():
        dist.destroy_process_group()
    return 0
