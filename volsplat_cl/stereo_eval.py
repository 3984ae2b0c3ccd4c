"""Zero-shot depth on a rectified stereo pair with known calibration (`volsplat-cl stereo-eval`).

The model sees the two photographs as its two context views (left at the origin, right
``baseline`` along +x) and predicts the left view's depth, scored twice: the depth stage's map,
and the expected depth of the Gaussians it builds from the pair, rendered into the left view
(as ``eval``'s "rendered depth"). Beside them stands a matcher with no
learning at all: normalised 7x7 grey patches at half resolution through the project's own
plane-sweep op, winner-take-all over inverse-depth candidates (model/matching.py). Both use the
same near/far. Ground truth comes from the pair's disparity: depth = f·B / (d + doffs).

Pairs: the Middlebury 2014 "motorcycle" pair bundled with scikit-image (``--pair motorcycle``),
or any Middlebury-layout directory (im0.png, im1.png, calib.txt, disp0.pfm). The motorcycle pair
is for validation only: nothing in training or model selection may look at it.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .arguments import image_size, model_overrides_option
from .io import atomic_output, write_json
from .metrics import depth_metrics
from .model.geometry import nearest_views
from .model.matching import ncc_cost_volume
from .ops.cost_volume import inverse_depth_candidates


@dataclasses.dataclass
class StereoPair:
    left: torch.Tensor        # [3, H, W] in [0, 1]
    right: torch.Tensor
    K_left: torch.Tensor      # [3, 3] pixels, first pixel centre at (0.5, 0.5)
    K_right: torch.Tensor
    baseline: float           # metres (the right camera sits at +baseline on x)
    depth: torch.Tensor       # [H, W] left-view ground truth, 0 where unknown
    name: str

    @property
    def size(self) -> Tuple[int, int]:
        return tuple(self.left.shape[-2:])

    def viewmats(self) -> torch.Tensor:
        v = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        v[1, 0, 3] = -self.baseline  # world = left camera; x_right = x_left - B
        return v


def _from_disparity(left: np.ndarray, right: np.ndarray, disp: np.ndarray, f: float, cx: float,
                    cy: float, doffs: float, baseline: float, name: str) -> StereoPair:
    """Middlebury calibration (pixel centres at integers) -> our convention (+0.5)."""
    def image(a):
        a = np.asarray(a)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, -1)
        a = a[..., :3].astype(np.float32)
        return torch.from_numpy(a / (255.0 if a.max() > 1.0 else 1.0)).permute(2, 0, 1)

    disp = np.asarray(disp, dtype=np.float64)
    valid = np.isfinite(disp) & (disp + doffs > 0)
    depth = np.where(valid, f * baseline / np.where(valid, disp + doffs, 1.0), 0.0)
    K = torch.tensor([[f, 0.0, cx + 0.5], [0.0, f, cy + 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K_right = K.clone()
    K_right[0, 2] += doffs
    return StereoPair(image(left), image(right), K, K_right, float(baseline),
                      torch.from_numpy(depth.astype(np.float32)), name)


def motorcycle() -> StereoPair:
    """scikit-image's Middlebury 2014 motorcycle pair (its docstring's calibration, valid for
    the bundled 4x down-sampled images)."""
    import skimage.data
    left, right, disp = skimage.data.stereo_motorcycle()
    return _from_disparity(left, right, disp, f=994.978, cx=311.193, cy=254.877, doffs=31.086,
                           baseline=0.193001, name="middlebury2014-motorcycle")


def read_pfm(path: str) -> np.ndarray:
    """A PFM image (Middlebury's disparity format) as float32 [H, W], top row first."""
    with open(path, "rb") as f:
        header = f.readline().strip()
        if header not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file (header {header[:8]!r})")
        dims = f.readline().split()
        scale_line = f.readline().strip()
        try:
            w, h = int(dims[0]), int(dims[1])
            scale = float(scale_line)
        except (IndexError, ValueError):
            raise ValueError(f"{path}: bad PFM size or scale line") from None
        channels = 3 if header == b"PF" else 1
        if w <= 0 or h <= 0 or w * h > 1 << 28:
            raise ValueError(f"{path}: PFM size {w}x{h} out of range")
        data = np.fromfile(f, dtype="<f4" if scale < 0 else ">f4", count=w * h * channels)
    if data.size != w * h * channels:
        raise ValueError(f"{path}: PFM holds {data.size} values, its header says {w * h * channels}")
    data = data.reshape(h, w, channels)[::-1, :, 0]
    return np.ascontiguousarray(data, dtype=np.float32)


def load_middlebury(directory: str) -> StereoPair:
    """A Middlebury 2014 scene directory: im0.png, im1.png, calib.txt, disp0.pfm."""
    from .io import read_image
    calib_path = os.path.join(directory, "calib.txt")
    if not os.path.isfile(calib_path):
        raise FileNotFoundError(f"{directory}: no calib.txt (a Middlebury scene directory holds "
                                "im0.png, im1.png, calib.txt, disp0.pfm)")
    calib: Dict[str, str] = {}
    with open(calib_path) as f:
        for line in f:
            if "=" in line:
                k, v = line.split("=", 1)
                calib[k.strip()] = v.strip()
    try:
        nums = [float(x) for x in re.split(r"[\s;\[\]]+", calib["cam0"]) if x]
        f_px, cx, cy = nums[0], nums[2], nums[5]
        doffs, baseline = float(calib["doffs"]), float(calib["baseline"]) / 1000.0
    except (KeyError, IndexError, ValueError):
        raise ValueError(f"{calib_path}: expected cam0=[f 0 cx; 0 f cy; 0 0 1], doffs and "
                         "baseline (mm)") from None
    left = read_image(os.path.join(directory, "im0.png")).permute(1, 2, 0).numpy()
    right = read_image(os.path.join(directory, "im1.png")).permute(1, 2, 0).numpy()
    disp = read_pfm(os.path.join(directory, "disp0.pfm"))
    if disp.shape != left.shape[:2]:
        raise ValueError(f"{directory}: disp0.pfm is {disp.shape[1]}x{disp.shape[0]}, im0.png "
                         f"{left.shape[1]}x{left.shape[0]}")
    return _from_disparity(left, right, disp, f_px, cx, cy, doffs, baseline,
                           os.path.basename(os.path.normpath(directory)))


def resize_pair(pair: StereoPair, size: Sequence[int]) -> StereoPair:
    """Images (area filter) and K to ``size`` (h, w); ground-truth depth by nearest sample at
    the new pixel centres (no depth is averaged across an edge)."""
    h, w = int(size[0]), int(size[1])
    H, W = pair.size
    sx, sy = w / W, h / H

    def img(x):
        return F.interpolate(x[None], size=(h, w), mode="area")[0].clamp(0, 1)

    def k(K):
        K = K.clone()
        K[0] *= sx
        K[1] *= sy
        K[2] = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype)
        return K

    ys = ((torch.arange(h) + 0.5) / sy).long().clamp(0, H - 1)
    xs = ((torch.arange(w) + 0.5) / sx).long().clamp(0, W - 1)
    depth = pair.depth[ys][:, xs]
    return StereoPair(img(pair.left), img(pair.right), k(pair.K_left), k(pair.K_right),
                      pair.baseline, depth, pair.name)


def _batch(pair: StereoPair):
    images = torch.stack([pair.left, pair.right])[None].float()
    Ks = torch.stack([pair.K_left, pair.K_right])[None].float()
    return images, Ks, pair.viewmats()[None].float()


def patch_matcher_depth(pair: StereoPair, near: float, far: float, num_depths: int = 128,
                        patch: int = 7, stride: int = 2) -> torch.Tensor:
    """The no-learning baseline: NCC of ``patch``² grey patches at 1/``stride`` resolution over
    ``num_depths`` inverse-depth candidates, winner-take-all, nearest-upsampled -> [H, W]."""
    images, Ks, viewmats = _batch(pair)
    depths = inverse_depth_candidates(torch.tensor([near]), torch.tensor([far]),
                                      num_depths).repeat(2, 1)
    cost = ncc_cost_volume(images, nearest_views(viewmats, 1), Ks, viewmats, depths, patch,
                           stride)[0]
    best = depths[0][cost.argmax(0)]
    return F.interpolate(best[None, None], size=pair.size, mode="nearest")[0, 0]


def model_depths(model, pair: StereoPair, near: float, far: float,
                 backend: Optional[str] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """The model's depth of the left view, both photographs as context, from one
    reconstruction: (the depth stage's map, the expected depth of its Gaussians rendered into
    the left view, 0 where none covers a pixel), each [H, W]."""
    from .inference import reconstruct, render_views
    images, Ks, viewmats = _batch(pair)
    g, aux = reconstruct(model, images[0], Ks[0], viewmats[0], near, far, backend=backend,
                         return_aux=True)
    rendered = render_views(g, viewmats[0, :1], Ks[0, :1], *pair.size, backend=backend,
                            depth=True)[0]
    return aux["depth"][0, 0].float(), rendered.float()


def depth_picture(pair: StereoPair, maps: Dict[str, torch.Tensor], near: float, far: float
                  ) -> np.ndarray:
    """[H, (1 + len(maps)) * W, 3] uint8 BGR: the left image, then each depth map (inverse depth
    between near and far, turbo colours; unknown ground truth black), labelled."""
    import cv2
    left = (pair.left.permute(1, 2, 0).numpy()[..., ::-1] * 255).round().astype(np.uint8)
    tiles = [left]
    for name, d in maps.items():
        d = d.numpy().astype(np.float64)
        inv = np.where(d > 0, (1.0 / np.maximum(d, 1e-9) - 1.0 / far) / (1.0 / near - 1.0 / far), 0)
        col = cv2.applyColorMap((np.clip(inv, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        col[d <= 0] = 0
        tiles.append(col)
    out = np.concatenate(tiles, 1)
    h, w = pair.size
    scale = max(0.35, h / 300)
    for i, label in enumerate(["left"] + list(maps)):
        cv2.putText(out, label, (i * w + 4, int(14 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def evaluate_pair(loaded, pair: StereoPair, size: Sequence[int], near: float, far: float,
                  backend: Optional[str] = None) -> Dict[str, object]:
    """Both depths of ``pair`` resized to ``size`` against its ground truth."""
    small = resize_pair(pair, size)
    pred, rendered = model_depths(loaded.model, small, near, far, backend)
    base = patch_matcher_depth(small, near, far)
    return {"pair": pair.name, "size": list(small.size), "near": near, "far": far,
            "checkpoint": loaded.path,
            "model": depth_metrics(pred, small.depth),
            "model_rendered": depth_metrics(rendered, small.depth),
            "patch_matcher": depth_metrics(base, small.depth),
            "maps": {"ground truth": small.depth, "model": pred, "rendered": rendered,
                     "patch matcher": base},
            "resized": small}


def build_parser(p: Optional[argparse.ArgumentParser] = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="volsplat-cl stereo-eval", description=__doc__)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--pair", choices=["motorcycle"], default=None,
                     help="a bundled pair (default: motorcycle, from scikit-image)")
    src.add_argument("--middlebury", default=None,
                     help="a Middlebury 2014 scene directory (im0.png, im1.png, calib.txt, disp0.pfm)")
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--size", type=image_size, default=(128, 192),
                   help="evaluate at HxW, multiples of 4 (default 128x192)")
    p.add_argument("--near", type=float, default=None,
                   help="nearest depth candidate, metres (default: the checkpoint's)")
    p.add_argument("--far", type=float, default=None,
                   help="farthest depth candidate, metres (default: the checkpoint's)")
    p.add_argument("--out", default=None,
                   help="directory for stereo_eval.json and depth.png (default: print only)")
    model_overrides_option(p)
    return p


def run(args: argparse.Namespace, backend: Optional[str] = None) -> Dict[str, object]:
    from .inference import load_model
    size = tuple(args.size)
    if min(size) < 16 or size[0] % 4 or size[1] % 4:
        raise ValueError(f"--size: expected HxW, multiples of 4 and at least 16, got "
                         f"{size[0]}x{size[1]}")
    loaded = load_model(args.checkpoint, args.model_overrides)
    near = loaded.near if args.near is None else float(args.near)
    far = loaded.far if args.far is None else float(args.far)
    if not 0 < near < far:
        raise ValueError(f"--near/--far: need 0 < near < far, got {near} and {far}")
    pair = load_middlebury(args.middlebury) if args.middlebury else motorcycle()
    result = evaluate_pair(loaded, pair, size, near, far, backend)
    result["model_overrides"] = args.model_overrides
    if args.out:
        import cv2
        os.makedirs(args.out, exist_ok=True)
        pic = depth_picture(result["resized"], result["maps"], near, far)
        with atomic_output(os.path.join(args.out, "depth.png"), ".png") as tmp:
            if not cv2.imwrite(tmp, pic):
                raise ValueError(f"--out: could not write {args.out}/depth.png")
        write_json(os.path.join(args.out, "stereo_eval.json"),
                   {k: v for k, v in result.items() if k not in ("maps", "resized")})
    return result


def table(result: Dict[str, object]) -> str:
    lines = [f"{result['pair']} at {result['size'][0]}x{result['size'][1]}, near/far "
             f"{result['near']:g}/{result['far']:g} m, {result['model']['valid_pixels']} pixels "
             "with ground truth",
             "| depth of the left view | AbsRel ↓ | δ<1.25 ↑ | RMSE m ↓ |",
             "|---|---|---|---|"]
    for key, label in (("model", "model (zero-shot), depth map"),
                       ("model_rendered", "model (zero-shot), its Gaussians rendered"),
                       ("patch_matcher", "NCC 7x7 patches, half res, 128 candidates, WTA")):
        m = result[key]
        lines.append(f"| {label} | {m['abs_rel']:.3f} | {m['delta_1.25']:.3f} | {m['rmse']:.3f} |")
    return "\n".join(lines)
