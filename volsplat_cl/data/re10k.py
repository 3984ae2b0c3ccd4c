"""RealEstate10K chunks in the pixelSplat/MVSplat layout.

A chunk is a ``.torch`` file (``torch.save`` of a list of scenes). Each scene is a dict::

    {"key": str, "url": str, "timestamps": int64[T],
     "cameras": float32[T, 18],   # fx fy cx cy (normalised by W, H), 0, 0, 3x4 world-to-camera row-major
     "images": [uint8[nbytes], ...]}   # one encoded JPEG/PNG per frame

plus, in chunks written by the synthetic generator, ``"depths"`` (one 16-bit PNG per frame holding
z-depth times ``"depth_scale"``; 0 = no depth). A dataset directory holds the chunks and an
``index.json`` mapping each scene key to its chunk file name (relative to the directory).
"""
from __future__ import annotations

import json
import os
import pathlib
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..arguments import short_repr
from ..checkpoint import load_plain
from ..io import decode_image_bytes, read_json

PathLike = Union[str, os.PathLike]

__all__ = ["ChunkError", "Scene", "load_re10k_chunk", "write_re10k_chunk", "read_index", "write_index",
           "cameras_to_pixel", "pixel_to_cameras", "decode_image", "encode_image", "decode_depth",
           "encode_depth", "resize_and_crop", "load_scene_frames"]


class ChunkError(ValueError):
    """A chunk, scene or frame that cannot be read; the message names the file and the scene."""


@dataclass
class Scene:
    """One scene of a chunk. ``images`` is [T, 3, H, W] float32 in [0, 1]; ``depths`` [T, H, W] float32
    metres (0 where unknown) or None; ``Ks`` are pixel intrinsics; ``viewmats`` world-to-camera."""
    key: str
    url: str
    timestamps: torch.Tensor
    Ks: torch.Tensor
    viewmats: torch.Tensor
    images: torch.Tensor
    depths: Optional[torch.Tensor] = None
    source: str = ""
    extras: Dict[str, object] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.viewmats.shape[0])


# ----------------------------------------------------------------------------- cameras

def cameras_to_pixel(cameras: torch.Tensor, height: int, width: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """[T, 18] chunk cameras -> (Ks [T,3,3] in pixels, viewmats [T,4,4] world-to-camera)."""
    if not isinstance(cameras, torch.Tensor) or cameras.dim() != 2 or cameras.shape[1] != 18:
        got = list(cameras.shape) if isinstance(cameras, torch.Tensor) else type(cameras).__name__
        raise ValueError(f"cameras must have shape [T, 18], got {got}")
    cameras = cameras.to(torch.float32)
    t = cameras.shape[0]
    ks = torch.zeros(t, 3, 3)
    ks[:, 0, 0] = cameras[:, 0] * width
    ks[:, 1, 1] = cameras[:, 1] * height
    ks[:, 0, 2] = cameras[:, 2] * width
    ks[:, 1, 2] = cameras[:, 3] * height
    ks[:, 2, 2] = 1
    viewmats = torch.eye(4).repeat(t, 1, 1)
    viewmats[:, :3, :] = cameras[:, 6:].reshape(t, 3, 4)
    return ks, viewmats


def pixel_to_cameras(Ks: torch.Tensor, viewmats: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Inverse of ``cameras_to_pixel`` (skew and the last viewmat row are not stored)."""
    t = Ks.shape[0]
    cams = torch.zeros(t, 18, dtype=torch.float32)
    cams[:, 0] = Ks[:, 0, 0] / width
    cams[:, 1] = Ks[:, 1, 1] / height
    cams[:, 2] = Ks[:, 0, 2] / width
    cams[:, 3] = Ks[:, 1, 2] / height
    cams[:, 6:] = viewmats[:, :3, :].reshape(t, 12).to(torch.float32)
    return cams


# ----------------------------------------------------------------------------- images

def encode_image(image: Union[np.ndarray, torch.Tensor], fmt: str = "jpeg", quality: int = 95) -> torch.Tensor:
    """[H, W, 3] uint8 RGB (or float in [0,1], or a [3,H,W] tensor) -> encoded bytes as uint8 tensor."""
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu()
        if image.dim() == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
            image = image.permute(1, 2, 0)
        image = image.numpy()
    if image.dtype != np.uint8:
        image = np.clip(np.rint(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must have shape [H, W, 3], got {list(image.shape)}")
    bgr = np.ascontiguousarray(image[:, :, ::-1])
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    else:
        raise ValueError(f"fmt must be 'jpeg' or 'png', got {fmt!r}")
    if not ok:
        raise ValueError(f"could not encode a {list(image.shape)} image as {fmt}")
    return torch.from_numpy(buf.reshape(-1).copy())


def _as_bytes(encoded) -> np.ndarray:
    if isinstance(encoded, torch.Tensor) and encoded.dtype == torch.uint8:
        return encoded.detach().cpu().reshape(-1).numpy()
    if isinstance(encoded, (bytes, bytearray)):
        return np.frombuffer(bytes(encoded), dtype=np.uint8)
    raise TypeError(f"an encoded image must be a uint8 tensor or bytes, got {type(encoded).__name__}")


def decode_image(encoded, where: str = "image") -> torch.Tensor:
    """Encoded JPEG/PNG -> [3, H, W] float32 in [0, 1]; ChunkError naming ``where`` if it fails."""
    try:
        img = decode_image_bytes(_as_bytes(encoded), where)
    except (TypeError, ValueError) as e:
        raise ChunkError(str(e) if isinstance(e, ValueError) else f"{where}: {e}") from None
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    elif img.shape[2] != 3:
        raise ChunkError(f"{where}: an image of {img.shape[2]} channels")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    rgb = np.ascontiguousarray(img[:, :, ::-1]).astype(np.float32) / scale
    return torch.from_numpy(rgb).permute(2, 0, 1).contiguous()


def encode_depth(depth: Union[np.ndarray, torch.Tensor], depth_scale: float) -> torch.Tensor:
    """[H, W] metres -> 16-bit PNG bytes of round(depth * depth_scale); raises if it does not fit."""
    if isinstance(depth, torch.Tensor):
        depth = depth.detach().cpu().numpy()
    q = np.rint(np.asarray(depth, np.float64) * depth_scale)
    if not np.isfinite(q).all() or q.min() < 0 or q.max() > 65535:
        raise ValueError(f"depth * depth_scale must lie in [0, 65535] for a 16-bit PNG, got range "
                         f"[{np.nanmin(q)}, {np.nanmax(q)}] (depth_scale={depth_scale})")
    ok, buf = cv2.imencode(".png", q.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ValueError("could not encode depth as a 16-bit PNG")
    return torch.from_numpy(buf.reshape(-1).copy())


def decode_depth(encoded, depth_scale: float, where: str = "depth") -> torch.Tensor:
    try:
        d = decode_image_bytes(_as_bytes(encoded), where)
    except (TypeError, ValueError) as e:
        raise ChunkError(str(e) if isinstance(e, ValueError) else f"{where}: {e}") from None
    if d.ndim != 2 or d.dtype != np.uint16:
        raise ChunkError(f"{where}: not a 16-bit single-channel depth PNG")
    return torch.from_numpy(d.astype(np.float32) / float(depth_scale))


# ----------------------------------------------------------------------------- chunk files

def write_re10k_chunk(path: PathLike, scenes: Sequence[dict]) -> pathlib.Path:
    """Write a list of raw scene dicts (chunk layout above) to ``path`` atomically."""
    path = pathlib.Path(path)
    for s in scenes:
        for key in ("key", "url", "timestamps", "cameras", "images"):
            if key not in s:
                raise ValueError(f"scene {s.get('key', '?')!r} lacks {key!r}")
        t = len(s["images"])
        if tuple(s["cameras"].shape) != (t, 18) or tuple(s["timestamps"].shape) != (t,):
            raise ValueError(f"scene {s['key']!r}: cameras must be [T, 18] and timestamps [T] with T={t} "
                             f"images, got {list(s['cameras'].shape)} and {list(s['timestamps'].shape)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(list(scenes), tmp)
    os.replace(tmp, path)
    return path


def read_raw_chunk(path: PathLike) -> List[dict]:
    """The raw list of scene dicts of one chunk (images still encoded)."""
    path = pathlib.Path(path)
    raw = load_plain(str(path), "chunk", ChunkError)
    if not isinstance(raw, list):
        raise ChunkError(f"{path}: a chunk must be a list of scene dicts, got {type(raw).__name__}")
    for i, s in enumerate(raw):
        if not isinstance(s, dict):
            raise ChunkError(f"{path}: scene #{i} is a {type(s).__name__}, not a dict")
        missing = [k for k in ("key", "cameras", "images") if k not in s]
        if missing:
            raise ChunkError(f"{path}: scene #{i} ({short_repr(s.get('key', '?'))}) lacks {missing}")
    return raw


def _scene_where(path, raw: dict) -> str:
    return f"{path}: scene {short_repr(raw.get('key', '?'))}"


def load_scene_frames(raw: dict, path: PathLike = "", frames: Optional[Sequence[int]] = None,
                      with_depth: bool = True) -> Scene:
    """Decode the frames ``frames`` (all when None) of one raw scene dict into a Scene."""
    where = _scene_where(path, raw)
    cams = raw["cameras"]
    images_enc = raw["images"]
    if not isinstance(raw["key"], str):
        raise ChunkError(f"{where}: the scene key must be a string")
    if not isinstance(cams, torch.Tensor) or cams.dim() != 2 or cams.shape[1] != 18 \
            or not cams.is_floating_point():
        got = list(cams.shape) if isinstance(cams, torch.Tensor) else type(cams).__name__
        raise ChunkError(f"{where}: cameras must be a [T, 18] float tensor, got {got}")
    if not isinstance(images_enc, (list, tuple)):
        raise ChunkError(f"{where}: images must be a list of encoded images, got "
                         f"{type(images_enc).__name__}")
    if len(images_enc) != cams.shape[0]:
        raise ChunkError(f"{where}: {len(images_enc)} images but {cams.shape[0]} cameras")
    cams = cams.to(torch.float32)
    if not bool(torch.isfinite(cams).all()):
        raise ChunkError(f"{where}: cameras contain NaN/inf")
    t_all = cams.shape[0]
    timestamps = raw.get("timestamps", torch.arange(t_all))
    if not isinstance(timestamps, torch.Tensor) or tuple(timestamps.shape) != (t_all,):
        raise ChunkError(f"{where}: timestamps must be a tensor of one value per camera")
    if t_all == 0:
        raise ChunkError(f"{where}: the scene has no frames")
    idx = list(range(t_all)) if frames is None else [int(i) for i in frames]
    if not idx:
        raise ChunkError(f"{where}: no frames requested")
    for i in idx:
        if not 0 <= i < t_all:
            raise ChunkError(f"{where}: frame index {i} out of range [0, {t_all})")
    images = [decode_image(images_enc[i], where=f"{where} frame {i}") for i in idx]
    shapes = {tuple(im.shape) for im in images}
    if len(shapes) > 1:
        raise ChunkError(f"{where}: frames have different sizes {sorted(shapes)}")
    h, w = images[0].shape[-2:]
    ks, viewmats = cameras_to_pixel(cams[idx], h, w)
    depths = None
    if with_depth and "depths" in raw:
        scale = raw.get("depth_scale", 1000.0)
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) \
                or not 0 < scale < float("inf"):
            raise ChunkError(f"{where}: depth_scale must be a positive number, got {short_repr(scale)}")
        if not isinstance(raw["depths"], (list, tuple)) or len(raw["depths"]) != t_all:
            raise ChunkError(f"{where}: depths must be a list of one 16-bit PNG per camera")
        depths = torch.stack([decode_depth(raw["depths"][i], scale, where=f"{where} depth {i}") for i in idx])
        if depths.shape[-2:] != (h, w):
            raise ChunkError(f"{where}: depth maps are {list(depths.shape[-2:])}, images {[h, w]}")
    extras = {k: v for k, v in raw.items()
              if k not in ("key", "url", "timestamps", "cameras", "images", "depths", "depth_scale")}
    return Scene(key=str(raw["key"]), url=str(raw.get("url", "")), timestamps=timestamps[idx],
                 Ks=ks, viewmats=viewmats, images=torch.stack(images),
                 depths=depths, source=str(path), extras=extras)


def load_re10k_chunk(path: PathLike, with_depth: bool = True) -> List[Scene]:
    """All scenes of one chunk, decoded: pixel ``Ks[T,3,3]``, ``viewmats[T,4,4]`` (world-to-camera),
    ``images[T,3,H,W]`` float32 in [0, 1] (and ``depths[T,H,W]`` where the chunk carries them)."""
    return [load_scene_frames(raw, path, with_depth=with_depth) for raw in read_raw_chunk(path)]


# ----------------------------------------------------------------------------- index.json

def read_index(root: PathLike) -> Dict[str, pathlib.Path]:
    """``index.json`` of a dataset directory: scene key -> chunk path."""
    root = pathlib.Path(root)
    path = root / "index.json"
    try:
        index = read_json(path, "dataset index")
    except FileNotFoundError:
        raise
    except ValueError as e:
        raise ChunkError(str(e)) from None
    if not isinstance(index, dict) or not all(isinstance(v, str) for v in index.values()):
        raise ChunkError(f"{path}: must map scene keys to chunk file names")
    return {k: root / v for k, v in index.items()}


def write_index(root: PathLike, chunk_keys: Dict[str, Iterable[str]]) -> pathlib.Path:
    """Write ``index.json`` from {chunk file name: scene keys}."""
    root = pathlib.Path(root)
    index = {}
    for chunk, keys in chunk_keys.items():
        for k in keys:
            if k in index:
                raise ValueError(f"scene key {k!r} appears in {index[k]} and {chunk}")
            index[k] = str(chunk)
    path = root / "index.json"
    path.write_text(json.dumps(index, indent=1, sort_keys=True))
    return path


# ----------------------------------------------------------------------------- resize / crop

def resize_and_crop(images: torch.Tensor, Ks: torch.Tensor, size: Tuple[int, int],
                    depths: Optional[torch.Tensor] = None):
    """Scale ``images[T,3,H,W]`` so that they cover ``size = (h, w)`` (one scale for both axes, as
    MVSplat's crop shim does), then centre-crop; returns (images, Ks, depths) with the intrinsics
    adjusted so that every 3D point still lands on the same image content. Downscaling is
    antialiased; depth maps are resampled with nearest neighbour (no mixed depths at edges)."""
    out_h, out_w = int(size[0]), int(size[1])
    if out_h <= 0 or out_w <= 0:
        raise ValueError(f"size must be two positive ints (h, w), got {size}")
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must have shape [T, 3, H, W], got {list(images.shape)}")
    in_h, in_w = images.shape[-2:]
    scale = max(out_h / in_h, out_w / in_w)
    res_h = max(out_h, int(round(in_h * scale)))
    res_w = max(out_w, int(round(in_w * scale)))
    ks = Ks.clone().to(torch.float32)
    if (res_h, res_w) != (in_h, in_w):
        images = F.interpolate(images, size=(res_h, res_w), mode="bilinear", align_corners=False,
                               antialias=res_h < in_h or res_w < in_w).clamp(0, 1)
        # With pixel centres at (j + 0.5, i + 0.5) a resize maps x -> x * res_w / in_w exactly.
        ks[:, 0, :] *= res_w / in_w
        ks[:, 1, :] *= res_h / in_h
        if depths is not None:
            depths = F.interpolate(depths[:, None], size=(res_h, res_w), mode="nearest-exact")[:, 0]
    top = (res_h - out_h) // 2
    left = (res_w - out_w) // 2
    images = images[:, :, top:top + out_h, left:left + out_w].contiguous()
    ks[:, 0, 2] -= left
    ks[:, 1, 2] -= top
    if depths is not None:
        depths = depths[:, top:top + out_h, left:left + out_w].contiguous()
    return images, ks, depths
