"""torch datasets over a directory of RealEstate10K-format chunks.

- ``Re10kDataset`` (IterableDataset, training/validation): chunks are split over DataLoader workers
  (worker w reads chunks w, w + n, ...), shuffled per epoch from a seed, and every scene yields one
  example with views from the bounded ``ViewSampler``; only the chosen frames are decoded.
- ``Re10kEvalDataset`` (map-style): the fixed views of an evaluation index JSON.

An example is ``{"scene": key, "context": views, "target": views, "skipped": n}`` where ``views`` holds
``images[V,3,h,w]`` (float32 in [0,1]), ``Ks[V,3,3]`` (pixels), ``viewmats[V,4,4]`` (world-to-camera),
``near[V]``, ``far[V]``, ``index[V]`` and, when the chunks carry depth, ``depths[V,h,w]``.
Nothing is skipped silently: scenes too short for the sampler (and, with ``on_error="skip"``, corrupt
chunks and scenes) are logged and counted, in ``skipped`` of an example from the same worker (the
next one, or the worker's last for skips at its end; summing the batches' ``skipped`` counts them all,
across workers) and in ``dataset.skip_log`` in-process (num_workers=0).
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import pathlib
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Tuple, Union

import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from .re10k import ChunkError, Scene, load_scene_frames, read_index, read_raw_chunk, resize_and_crop
from .sampling import NotEnoughFrames, ViewSampler, ViewSamplerConfig, read_evaluation_index

log = logging.getLogger(__name__)

__all__ = ["ChunkCache", "DatasetConfig", "Re10kDataset", "Re10kEvalDataset", "list_chunks", "scene_views"]


@dataclass
class DatasetConfig:
    root: Union[str, os.PathLike]
    image_size: Optional[Tuple[int, int]] = (256, 256)  # (h, w); None keeps the stored size
    near: float = 1.0
    far: float = 100.0
    view_sampler: ViewSamplerConfig = field(default_factory=ViewSamplerConfig)
    shuffle: bool = True
    seed: int = 0
    with_depth: bool = True
    on_error: str = "raise"  # "raise" | "skip" (corrupt scenes skipped, logged and counted)

    def __post_init__(self):
        if self.on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {self.on_error!r}")
        if not (0 < self.near < self.far):
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")


def list_chunks(root: Union[str, os.PathLike]) -> List[pathlib.Path]:
    root = pathlib.Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset directory {root} does not exist")
    chunks = sorted(root.glob("*.torch"))
    if not chunks:
        raise FileNotFoundError(f"{root} holds no .torch chunks")
    return chunks


def scene_views(scene: Scene, config: DatasetConfig, frames: torch.Tensor) -> Dict[str, torch.Tensor]:
    """The views ``frames`` (indices into ``scene``'s decoded frames) resized to ``image_size``."""
    images, ks = scene.images[frames], scene.Ks[frames]
    depths = scene.depths[frames] if scene.depths is not None else None
    if config.image_size is not None:
        images, ks, depths = resize_and_crop(images, ks, config.image_size, depths)
    v = len(frames)
    views = {"images": images, "Ks": ks, "viewmats": scene.viewmats[frames],
             "near": torch.full((v,), float(config.near)), "far": torch.full((v,), float(config.far))}
    if depths is not None and config.with_depth:
        views["depths"] = depths
    return views


def make_example(raw: dict, path, config: DatasetConfig, context: torch.Tensor, target: torch.Tensor,
                 skipped: int) -> dict:
    wanted = sorted(set(context.tolist()) | set(target.tolist()))
    scene = load_scene_frames(raw, path, frames=wanted, with_depth=config.with_depth)
    pos = {f: i for i, f in enumerate(wanted)}
    out = {"scene": scene.key, "skipped": skipped}
    for name, idx in (("context", context), ("target", target)):
        views = scene_views(scene, config, torch.tensor([pos[int(i)] for i in idx], dtype=torch.long))
        views["index"] = idx.clone()
        out[name] = views
    return out


class Re10kDataset(IterableDataset):
    def __init__(self, config: DatasetConfig, stage: str = "train"):
        super().__init__()
        self.config = config
        self.stage = stage
        self.chunks = list_chunks(config.root)
        self.sampler = ViewSampler(config.view_sampler, stage)
        # Shared with the workers so that the gap warm-up follows the training step.
        self._step = multiprocessing.Value("q", 0, lock=False)
        self._epoch = 0
        self.skip_log: List[str] = []

    def set_global_step(self, step: int) -> None:
        self._step.value = int(step)

    def set_epoch(self, epoch: int) -> None:
        """Reshuffle for ``epoch`` (call before creating the iterator, as with DistributedSampler)."""
        self._epoch = int(epoch)

    def _skip(self, reason: str) -> None:
        log.warning("skipping %s", reason)
        self.skip_log.append(reason)

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        # A seed every worker process computes alike (no str hash: that is salted per process).
        stage_id = ("train", "val", "test").index(self.stage)
        gen = torch.Generator().manual_seed((self.config.seed * 1_000_003 + self._epoch) * 3 + stage_id)
        chunks = list(self.chunks)
        if self.config.shuffle:
            chunks = [chunks[i] for i in torch.randperm(len(chunks), generator=gen)]
        # Every worker draws the same chunk order, then keeps its own share; views are then drawn
        # from a generator of its own so that workers do not repeat each other's choices.
        gen = torch.Generator().manual_seed(int(torch.randint(2 ** 62, (), generator=gen)) + worker)
        # Each example carries the number of scenes skipped before it; the latest example is held
        # back one step so that skips after it (the end of the share) ride on it too.
        pending = 0
        held = None
        for path in chunks[worker::workers]:
            try:
                raws = read_raw_chunk(path)
            except ChunkError as e:
                if self.config.on_error == "raise":
                    raise
                self._skip(str(e))
                pending += 1
                continue
            order = torch.randperm(len(raws), generator=gen).tolist() if self.config.shuffle \
                else range(len(raws))
            for i in order:
                raw = raws[i]
                self.sampler.global_step = self._step.value
                try:
                    context, target = self.sampler.sample(len(raw["images"]), gen, scene=str(raw["key"]))
                    example = make_example(raw, path, self.config, context, target, pending)
                except NotEnoughFrames as e:
                    self._skip(f"{path}: {e}")
                    pending += 1
                    continue
                except ChunkError as e:
                    if self.config.on_error == "raise":
                        raise
                    self._skip(str(e))
                    pending += 1
                    continue
                pending = 0
                if held is not None:
                    yield held
                held = example
        if held is not None:
            held["skipped"] += pending
            yield held
        elif pending:
            log.warning("worker %d skipped all of its %d scene(s); no example carries the count",
                        worker, pending)


class ChunkCache:
    """The raw scenes of the last few chunks read (LRU): scenes are looked up by (chunk, key)."""

    def __init__(self, size: int = 2):
        self._chunks: "OrderedDict[pathlib.Path, Dict[str, dict]]" = OrderedDict()
        self._size = max(1, int(size))

    def scene(self, path: pathlib.Path, key: str) -> dict:
        if path not in self._chunks:
            self._chunks[path] = {str(r["key"]): r for r in read_raw_chunk(path)}
            while len(self._chunks) > self._size:
                self._chunks.popitem(last=False)
        self._chunks.move_to_end(path)
        scenes = self._chunks[path]
        if key not in scenes:
            raise ChunkError(f"{path}: scene {key!r} listed in index.json is not in the chunk")
        return scenes[key]


class Re10kEvalDataset(Dataset):
    """The examples of an evaluation index (``{scene: {"context": [...], "target": [...]}}``).
    ``skipped`` lists (scene, reason) for null entries and scenes absent from the dataset."""

    def __init__(self, config: DatasetConfig, evaluation_index: Union[str, os.PathLike],
                 cache_chunks: int = 2):
        self.config = config
        index = read_index(config.root)
        entries, nulls = read_evaluation_index(evaluation_index)
        self.skipped: List[Tuple[str, str]] = [(k, "null entry in the evaluation index") for k in nulls]
        self.items = []
        for key in sorted(entries):
            if key not in index:
                self.skipped.append((key, f"not in {pathlib.Path(config.root) / 'index.json'}"))
                continue
            self.items.append((key, index[key], entries[key]))
        for key, reason in self.skipped:
            log.warning("evaluation skips scene %r: %s", key, reason)
        self._chunks = ChunkCache(cache_chunks)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        key, path, entry = self.items[i]
        raw = self._chunks.scene(path, key)
        t = len(raw["images"])
        bad = [j for j in entry.context + entry.target if j >= t]
        if bad:
            raise ChunkError(f"{path}: scene {key!r} has {t} frames; evaluation index asks for {bad}")
        return make_example(raw, path, self.config, torch.tensor(entry.context), torch.tensor(entry.target), 0)
