"""Context/target view choice: MVSplat/VolSplat's bounded sampler, and fixed evaluation indices.

The bounded sampler (MVSplat ``ViewSamplerBounded``) picks a context gap g uniformly in
[min_gap, max_gap] (both grow linearly from their initial values over ``warm_up_steps``; at test time
the gap is max_gap), a left context view l, the right one l + g, extra context views (when more than 2)
distinct and strictly between them, and targets uniformly in [l + m, l + g - m] with
m = ``min_distance_to_context_views`` (at test time every view from l to l + g).
"""
from __future__ import annotations

import json
import os
import pathlib
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple, Union

import torch

from ..arguments import short_repr
from ..io import read_json

__all__ = ["ViewSamplerConfig", "ViewSampler", "NotEnoughFrames", "EvaluationEntry",
           "read_evaluation_index", "write_evaluation_index"]


class NotEnoughFrames(ValueError):
    """The scene has fewer frames than the sampler's gap needs (callers skip and count it)."""


@dataclass
class ViewSamplerConfig:
    num_context_views: int = 2
    num_target_views: int = 4
    min_distance_between_context_views: int = 45
    max_distance_between_context_views: int = 192
    min_distance_to_context_views: int = 0
    warm_up_steps: int = 0
    initial_min_distance_between_context_views: int = 25
    initial_max_distance_between_context_views: int = 45
    cameras_are_circular: bool = False

    def __post_init__(self):
        if self.num_context_views < 1:
            raise ValueError(f"num_context_views must be >= 1, got {self.num_context_views}")
        if self.num_target_views < 1:
            raise ValueError(f"num_target_views must be >= 1, got {self.num_target_views}")
        if self.min_distance_to_context_views < 0:
            raise ValueError("min_distance_to_context_views must be >= 0, got "
                             f"{self.min_distance_to_context_views}")
        for lo, hi in ((self.min_distance_between_context_views, self.max_distance_between_context_views),
                       (self.initial_min_distance_between_context_views,
                        self.initial_max_distance_between_context_views)):
            if lo < 0 or hi < lo:
                raise ValueError(f"context gap range must satisfy 0 <= min <= max, got [{lo}, {hi}]")
        if self.warm_up_steps < 0:
            raise ValueError(f"warm_up_steps must be >= 0, got {self.warm_up_steps}")


class ViewSampler:
    def __init__(self, config: ViewSamplerConfig, stage: str = "train"):
        if stage not in ("train", "val", "test"):
            raise ValueError(f"stage must be 'train', 'val' or 'test', got {stage!r}")
        self.config = config
        self.stage = stage
        self.global_step = 0

    def _schedule(self, initial: int, final: int) -> int:
        fraction = min(self.global_step / self.config.warm_up_steps, 1.0)
        return int(initial + (final - initial) * fraction)

    def gap_range(self, num_views: int) -> Tuple[int, int]:
        c = self.config
        if self.stage == "test":
            min_gap = max_gap = c.max_distance_between_context_views
        elif c.warm_up_steps > 0:
            max_gap = self._schedule(c.initial_max_distance_between_context_views,
                                     c.max_distance_between_context_views)
            min_gap = self._schedule(c.initial_min_distance_between_context_views,
                                     c.min_distance_between_context_views)
        else:
            min_gap = c.min_distance_between_context_views
            max_gap = c.max_distance_between_context_views
        if not c.cameras_are_circular:
            max_gap = min(num_views - 1, max_gap)
        # Room for the targets and (num_context_views - 2) distinct views strictly inside the gap.
        min_gap = max(2 * c.min_distance_to_context_views, c.num_context_views - 1, min_gap)
        return min_gap, max_gap

    def sample(self, num_views: int, generator: Optional[torch.Generator] = None,
               scene: str = "") -> Tuple[torch.Tensor, torch.Tensor]:
        """(context indices [num_context_views], target indices) for a scene with ``num_views``."""
        c = self.config
        min_gap, max_gap = self.gap_range(num_views)
        if max_gap < min_gap:
            raise NotEnoughFrames(f"scene {scene!r} has {num_views} frames, too few for a context gap "
                                  f"of at least {min_gap} (needs {min_gap + 1} frames)")

        def randint(lo: int, hi: int, n: Optional[int] = None):  # lo <= x < hi
            shape = () if n is None else (n,)
            return torch.randint(lo, hi, shape, generator=generator)

        gap = int(randint(min_gap, max_gap + 1))
        left = 0 if self.stage == "test" else int(randint(0, num_views if c.cameras_are_circular
                                                          else num_views - gap))
        right = left + gap
        if self.stage == "test":
            targets = torch.arange(left, right + 1)
        else:
            m = c.min_distance_to_context_views
            targets = randint(left + m, right + 1 - m, c.num_target_views)
        extra: List[int] = []
        if c.num_context_views > 2:
            # Distinct views strictly between the two outer ones (a random subset of them).
            inner = torch.randperm(gap - 1, generator=generator)[:c.num_context_views - 2] + left + 1
            extra = sorted(inner.tolist())
        context = [left] if c.num_context_views == 1 else [left] + extra + [right]
        context_t = torch.tensor(context, dtype=torch.long)
        if c.cameras_are_circular:
            context_t %= num_views
            targets = targets % num_views
        return context_t, targets.to(torch.long)


@dataclass
class EvaluationEntry:
    context: List[int]
    target: List[int]


def read_evaluation_index(path: Union[str, os.PathLike]) -> Tuple[Dict[str, EvaluationEntry], List[str]]:
    """``{scene: {"context": [...], "target": [...]}}`` (MVSplat's evaluation index; a null entry
    means the scene is not evaluated). Returns (entries, the keys of the null entries)."""
    path = pathlib.Path(path)
    raw = read_json(path, "evaluation index")
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: an evaluation index maps scene keys to {{context, target}}, "
                         f"got {type(raw).__name__}")
    entries, skipped = {}, []
    for key, e in raw.items():
        if e is None:
            skipped.append(key)
            continue
        if not isinstance(e, dict) or "context" not in e or "target" not in e:
            raise ValueError(f"{path}: scene {key!r} must have 'context' and 'target' lists, got {short_repr(e)}")
        ctx, tgt = e["context"], e["target"]
        if not (isinstance(ctx, list) and isinstance(tgt, list) and ctx and tgt
                and all(isinstance(i, int) and i >= 0 for i in ctx + tgt)):
            raise ValueError(f"{path}: scene {key!r} context/target must be non-empty lists of "
                             f"non-negative ints, got {short_repr(e)}")
        entries[key] = EvaluationEntry(list(ctx), list(tgt))
    return entries, skipped


def write_evaluation_index(path: Union[str, os.PathLike], entries: Dict[str, Optional[EvaluationEntry]]):
    path = pathlib.Path(path)
    path.write_text(json.dumps({k: None if e is None else {"context": e.context, "target": e.target}
                                for k, e in entries.items()}, indent=1, sort_keys=True))
    return path
