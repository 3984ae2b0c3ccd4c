"""Inference: reconstruct a scene from posed images, render a 3DGS PLY, evaluate a checkpoint on
an evaluation index, and the demo that strings them together on the bundled test scene.

The commands of :mod:`volsplat_cl.cli` (``demo``, ``reconstruct``, ``render``, ``eval``) are thin
argument parsers over the functions here."""
from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import time
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from .arguments import short_repr
from .checkpoint import CheckpointError, first_line, read_checkpoint
from .config import apply_overrides, restore
from .io import (image_size_of, interpolate_cameras, read_cameras_json, read_colmap_text,
                 read_image, save_image, save_video, write_json)
from .metrics import depth_metrics
from .model.gaussians import Gaussians
from .model.geometry import camera_centers
from .model.volsplat import VolSplat, VolSplatConfig, render
from .runtime import backend_scope

SHIPPED_CHECKPOINT = "volsplat-cpu-small-128-sh38.pt"
_ASSETS = pathlib.Path(__file__).resolve().parent / "assets"


class StageTimer:
    """Wall time per named stage, in first-entry order; re-entering a stage adds to it."""

    def __init__(self):
        self.times: Dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0

    def table(self) -> str:
        total = sum(self.times.values())
        width = max([len(k) for k in self.times] + [5])
        lines = [f"  {k:<{width}}  {1e3 * v:9.1f} ms" for k, v in self.times.items()]
        lines.append(f"  {'total':<{width}}  {1e3 * total:9.1f} ms")
        return "\n".join(lines)


# ------------------------------------------------------------------------------ checkpoints

def shipped_checkpoint() -> pathlib.Path:
    """The checkpoint bundled with the package (cpu-small, voxel-aligned; see
    ``assets/checkpoints/README.md`` for how it was trained)."""
    path = _ASSETS / "checkpoints" / SHIPPED_CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"the shipped checkpoint is missing at {path}")
    return path


@dataclasses.dataclass
class LoadedModel:
    model: VolSplat
    path: str
    near: float                     # the depth range and image size it was trained with
    far: float
    image_size: Tuple[int, int]
    step: int


def load_model(checkpoint: Optional[str] = None, model_overrides: str = "") -> LoadedModel:
    """A checkpoint written by ``volsplat-cl train`` (or the shipped one when ``None``), in eval
    mode, with the near/far and image size of its training run as inference defaults.

    ``model_overrides`` ("depth.ncc_stride=1", as ``train --model-overrides``) changes fields of
    its model config that leave the weights' shapes alone; one that changes them is refused with
    the checkpoint's weight mismatch.

    The file is read as plain data (:func:`volsplat_cl.checkpoint.read_checkpoint`); its weights
    are checked against its ``model_config`` on a model without storage before the model is
    built, so a config claiming a huge model allocates nothing."""
    path = str(shipped_checkpoint()) if checkpoint is None else checkpoint
    state = read_checkpoint(path)
    if "model" not in state or "model_config" not in state:
        raise CheckpointError(f"checkpoint {path} is not a volsplat-cl checkpoint "
                              "(needs 'model' and 'model_config')")
    config = checkpoint_config(path, state, model_overrides)
    model = VolSplat(config)
    model.load_state_dict(state["model"])
    model.eval()
    near, far, size = _training_defaults(path, state.get("train_config", {}))
    step = state.get("step", 0)
    if not isinstance(step, int) or isinstance(step, bool):
        raise CheckpointError(f"checkpoint {path}: step must be an integer, got {short_repr(step)}")
    return LoadedModel(model=model, path=path, near=near, far=far, image_size=size, step=step)


def checkpoint_config(path: str, state: Dict[str, object], model_overrides: str = ""
                      ) -> VolSplatConfig:
    """The model config of a read checkpoint with ``model_overrides`` applied, checked against
    its weights (names and shapes, on a model without storage): an override that would change a
    weight's shape is refused."""
    config = restore(VolSplatConfig, state["model_config"], f"checkpoint {path}: model_config")
    apply_overrides(config, model_overrides)
    weights = state["model"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise CheckpointError(f"checkpoint {path}: 'model' must map parameter names to tensors")
    _check_weights(path, config, weights)
    return config


def _check_weights(path: str, config: VolSplatConfig, weights: Dict[str, torch.Tensor]) -> None:
    """The checkpoint's tensors against the names and shapes its config implies. The model is
    built without storage, and the build stops once it has made more parameters than the
    checkpoint holds tensors (a config claiming 10^8 layers would otherwise take hours)."""
    made = [0]

    def count(module, name, param):
        made[0] += 1
        if made[0] > len(weights):
            raise CheckpointError(f"checkpoint {path}: its model_config makes more parameters "
                                  f"than the {len(weights)} tensors it holds")

    hook = torch.nn.modules.module.register_module_parameter_registration_hook(count)
    try:
        with torch.device("meta"):  # parameters without storage: nothing is allocated
            expected = {k: tuple(v.shape) for k, v in VolSplat(config).state_dict().items()}
    except CheckpointError:
        raise
    except (ValueError, RuntimeError, TypeError, ZeroDivisionError, IndexError) as exc:
        raise CheckpointError(f"checkpoint {path}: its model_config builds no model "
                              f"({type(exc).__name__}: {first_line(exc)})") from None
    finally:
        hook.remove()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path}: weights do not match its model_config "
                              f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    for name, shape in expected.items():
        if tuple(weights[name].shape) != shape:
            raise CheckpointError(f"checkpoint {path}: weight {name} has shape "
                                  f"{list(weights[name].shape)}, its model_config implies {list(shape)}")


def _training_defaults(path: str, tc: object) -> Tuple[float, float, Tuple[int, int]]:
    """near, far and image size of the training run (``train_config``), checked."""
    if not isinstance(tc, dict):
        raise CheckpointError(f"checkpoint {path}: train_config must be a dict")
    near, far, size = tc.get("near", 0.5), tc.get("far", 10.0), tc.get("image_size", (64, 64))
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (near, far)) \
            or not 0 < near < far < float("inf"):
        raise CheckpointError(f"checkpoint {path}: train_config needs 0 < near < far, got "
                              f"near={short_repr(near)}, far={short_repr(far)}")
    if not (isinstance(size, (list, tuple)) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 1 << 15
                    for v in size)):
        raise CheckpointError(f"checkpoint {path}: train_config image_size must be two positive "
                              f"integers, got {short_repr(size)}")
    return float(near), float(far), (int(size[0]), int(size[1]))


# ------------------------------------------------------------------------------ views

def resize_views(images: torch.Tensor, Ks: torch.Tensor, size: Optional[Sequence[int]]):
    """images [V,3,H,W] and Ks [V,3,3] -> both at ``size`` (h, w): area filter for
    downscaling, bilinear for upscaling; K scales with the image (pixel edges at 0 and W keep
    the first pixel's centre at (0.5, 0.5))."""
    if size is None or tuple(images.shape[-2:]) == tuple(size):
        return images, Ks
    h, w = int(size[0]), int(size[1])
    H, W = images.shape[-2:]
    mode = "area" if h <= H and w <= W else "bilinear"
    kw = {} if mode == "area" else {"align_corners": False}
    out = F.interpolate(images, size=(h, w), mode=mode, **kw).clamp(0, 1)
    Ks = Ks.clone()
    Ks[:, 0] *= w / W
    Ks[:, 1] *= h / H
    Ks[:, 2] = torch.tensor([0.0, 0.0, 1.0], dtype=Ks.dtype)
    return out, Ks


def load_cameras(cameras: str) -> List[Dict[str, object]]:
    """A COLMAP model directory (binary cameras.bin + images.bin, else text), a nerfstudio /
    instant-ngp transforms.json (frames with 'transform_matrix') or our cameras.json."""
    import json

    from .io import read_colmap_binary, read_transforms_json

    if os.path.isdir(cameras):
        if os.path.isfile(os.path.join(cameras, "cameras.bin")):
            return read_colmap_binary(cameras)
        return read_colmap_text(cameras)
    if os.path.isfile(cameras):
        try:
            data = json.loads(pathlib.Path(cameras).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            data = None  # the cameras.json reader says what is wrong
        frames = data.get("frames") if isinstance(data, dict) else None
        if isinstance(frames, list) and frames and isinstance(frames[0], dict) \
                and "transform_matrix" in frames[0]:
            return read_transforms_json(cameras)
    return read_cameras_json(cameras)


def load_posed_images(images: Sequence[str], cameras: str):
    """Image files + their cameras -> (images [V,3,H,W], Ks [V,3,3], viewmats [V,4,4]).

    Cameras are matched to images by file name where the camera file names images, else by
    order (then the counts must agree)."""
    if len(images) < 2:
        raise ValueError(f"--images: VolSplat needs at least 2 posed images, got {len(images)}")
    loaded = [read_image(p) for p in images]  # a missing or undecodable file says so first
    cams = load_cameras(cameras)
    by_name = {os.path.basename(str(c["image"])): c for c in cams if c.get("image")}
    if by_name:
        # a name without an extension (Blender-style transforms.json) matches by stem
        def camera_of(p):
            name = os.path.basename(p)
            return by_name.get(name, by_name.get(os.path.splitext(name)[0]))

        missing = [os.path.basename(p) for p in images if camera_of(p) is None]
        if missing:
            raise ValueError(f"--cameras {cameras}: no camera for image(s) {missing}; it names "
                             f"{sorted(by_name)[:8]}{'...' if len(by_name) > 8 else ''}")
        chosen = [camera_of(p) for p in images]
    else:
        if len(cams) != len(images):
            raise ValueError(f"--cameras {cameras}: {len(cams)} unnamed cameras for "
                             f"{len(images)} images (match by order needs equal counts)")
        chosen = cams
    h, w = image_size_of(loaded)
    for p, c in zip(images, chosen):
        if ("width" in c and c["width"] != w) or ("height" in c and c["height"] != h):
            raise ValueError(f"--cameras {cameras}: camera of {os.path.basename(p)} is "
                             f"{c.get('width')}x{c.get('height')} but the image is {w}x{h}")
    return (torch.stack(loaded), torch.stack([c["K"] for c in chosen]),
            torch.stack([c["viewmat"] for c in chosen]))


# ------------------------------------------------------------------------------ the model

def reconstruct(model: VolSplat, images: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor,
                near: float, far: float, timer: Optional[StageTimer] = None,
                backend: Optional[str] = None, return_aux: bool = False):
    """One scene: images [V,3,H,W] in [0, 1] -> its Gaussians (no gradients), and with
    ``return_aux`` the model's intermediate results (depth [1,V,H,W], ...); ``timer`` receives
    the time of each model stage."""
    model.eval()
    with torch.no_grad(), backend_scope(backend):
        return model(images[None].float(), Ks[None].float(), viewmats[None].float(),
                     torch.tensor([float(near)]), torch.tensor([float(far)]),
                     return_aux=return_aux, stage_timer=timer)


def choose_scene_units(loaded: LoadedModel, images: torch.Tensor, Ks: torch.Tensor,
                       viewmats: torch.Tensor, points=None, near: Optional[float] = None,
                       far: Optional[float] = None, voxel_size: Optional[float] = None,
                       model_size: Optional[Sequence[int]] = None):
    """The :class:`volsplat_cl.units.SceneUnits` of a posed scene (images [V,3,H,W] at the
    size Ks are for): from the depths of ``points`` [N,3] (world; e.g. an SfM's) where given,
    else of SIFT matches triangulated with the cameras; ``near``/``far``/``voxel_size`` in the
    scene's units override. ``model_size`` (h, w; default the images') is the size the model
    will see, which sets its voxel edge (``LiftConfig.voxel_size_for``)."""
    from .poses import scene_depths, triangulate_posed_views
    from .units import choose_units

    if points is None:
        points = triangulate_posed_views(images, Ks, viewmats)
    h, w = images.shape[-2:]
    depths = scene_depths(points, Ks.double().numpy(), viewmats.double().numpy(), w, h)
    centres = camera_centers(viewmats.double())
    baseline = float(torch.cdist(centres, centres).max()) if len(centres) > 1 else None
    mh, mw = model_size if model_size is not None else (h, w)
    return choose_units(depths, loaded.near, loaded.far,
                        loaded.model.lifter.cfg.voxel_size_for(mh, mw),
                        near=near, far=far, voxel_size=voxel_size, baseline=baseline)


def reconstruct_in_units(model: VolSplat, images: torch.Tensor, Ks: torch.Tensor,
                         viewmats: torch.Tensor, units, timer: Optional[StageTimer] = None,
                         backend: Optional[str] = None) -> Gaussians:
    """:func:`reconstruct` of a scene in the model's trained units (``units``, a
    :class:`volsplat_cl.units.SceneUnits`): the world divided by ``units.scale`` goes in, its
    depth range and voxel edge with it, and the Gaussians come back in world units. A voxel
    edge the user gave (``units.voxel_size_given``) is used as it is, without the config's
    footprint cap."""
    from .units import scale_gaussians, scale_viewmats

    s = float(units.scale)
    lift = model.lifter.cfg
    trained = lift.voxel_size, lift.voxel_size_side, lift.voxel_footprints
    # units.voxel_size is this input size's edge already (choose_scene_units): no rescaling
    lift.voxel_size, lift.voxel_size_side = float(units.voxel_size) / s, 0
    if units.voxel_size_given:
        lift.voxel_footprints = 0.0
    try:
        g = reconstruct(model, images, Ks, scale_viewmats(viewmats.double(), 1.0 / s).float(),
                        units.near / s, units.far / s, timer=timer, backend=backend)
    finally:
        lift.voxel_size, lift.voxel_size_side, lift.voxel_footprints = trained
    return scale_gaussians(g, s)


def render_views(gaussians: Gaussians, viewmats: torch.Tensor, Ks: torch.Tensor, height: int,
                 width: int, backend: Optional[str] = None, batch: int = 8,
                 progress: Optional[str] = None, depth: bool = False) -> torch.Tensor:
    """Gaussians of one scene into C cameras (viewmats [C,4,4], Ks [C,3,3]) -> [C,H,W,3] in
    [0, 1], ``batch`` cameras per rasterizer call; ``progress`` names a progress bar. With
    ``depth``, the expected depth [C,H,W] instead (gsplat's "ED": the blend weights' mean depth
    along each ray; 0 where nothing covers the pixel)."""
    from tqdm import tqdm

    out = []
    starts = range(0, viewmats.shape[0], batch)
    with torch.no_grad(), backend_scope(backend):
        for s in tqdm(starts, desc=progress, disable=progress is None, leave=False):
            vm, K = viewmats[s:s + batch].float(), Ks[s:s + batch].float()
            img, _ = render(gaussians, vm[None], K[None], height, width,
                            render_mode="ED" if depth else "RGB")
            out.append(img[0, ..., 0] if depth else img[0].clamp(0, 1))
    return torch.cat(out)


def fly_through_cameras(viewmats: torch.Tensor, frames: int) -> torch.Tensor:
    """A there-and-back path through ``viewmats`` (ordered as given): ``frames`` poses."""
    if frames < 2:
        raise ValueError(f"frames: a fly-through needs at least 2 frames, got {frames}")
    n = frames // 2 + 1
    there = interpolate_cameras(viewmats, n)
    return torch.cat([there, there.flip(0)[1:frames - n + 1]])


def render_fly_through(gaussians: Gaussians, viewmats: torch.Tensor, K: torch.Tensor,
                       height: int, width: int, frames: int, backend: Optional[str] = None,
                       progress: Optional[str] = None) -> torch.Tensor:
    """:func:`fly_through_cameras` through ``viewmats``, all frames seen with intrinsics ``K``
    [3,3] -> [frames,H,W,3]."""
    path = fly_through_cameras(viewmats, frames)
    return render_views(gaussians, path, K.expand(path.shape[0], 3, 3), height, width,
                        backend=backend, progress=progress)


# ------------------------------------------------------------------------------ evaluation

def image_metrics(pred: torch.Tensor, gt: torch.Tensor, lpips_net: str = "vgg") -> Dict[str, float]:
    """pred, gt [N,H,W,3] in [0, 1] -> mean PSNR, SSIM and LPIPS (None without LPIPS weights)."""
    from .metrics import LPIPSWeightsMissing, lpips, psnr, ssim

    out = {"psnr": float(psnr(pred, gt).mean()), "ssim": float(ssim(pred, gt).mean())}
    try:
        with torch.no_grad():
            out["lpips"] = float(lpips(pred, gt, net=lpips_net).mean())
    except LPIPSWeightsMissing:
        out["lpips"] = None
    return out


def evaluation_dataset(loaded: LoadedModel, data: str, index: str,
                       image_size: Optional[Sequence[int]] = None, near: Optional[float] = None,
                       far: Optional[float] = None):
    """The examples of an evaluation index over ``data`` at ``image_size`` (default: the
    checkpoint's training size), with their depth maps where the data has them."""
    from .data import DatasetConfig, Re10kEvalDataset

    if not os.path.isdir(data):
        raise FileNotFoundError(f"--data {data} is not a directory")
    if not os.path.isfile(index):
        raise FileNotFoundError(f"--index {index} does not exist")
    size = tuple(image_size) if image_size else loaded.image_size
    return Re10kEvalDataset(DatasetConfig(root=data, image_size=size, with_depth=True,
                                          near=loaded.near if near is None else near,
                                          far=loaded.far if far is None else far), index)


def context_depth_metrics(gaussians: Gaussians, aux: Dict[str, torch.Tensor],
                          context: Dict[str, torch.Tensor], backend: Optional[str] = None
                          ) -> Optional[Dict[str, Dict[str, float]]]:
    """:func:`~volsplat_cl.metrics.depth_metrics` of the context views against their true depth
    maps (None where the data has none): "depth", of the depth stage's maps (``aux`` of
    :func:`reconstruct`), and "rendered", of the Gaussians' own expected depth rendered into
    the same views (the heads' offsets move the Gaussians off the depth maps)."""
    if "depths" not in context or not bool((context["depths"] > 0).any()):
        return None
    h, w = context["images"].shape[-2:]
    rendered = render_views(gaussians, context["viewmats"], context["Ks"], h, w, backend,
                            depth=True)
    return {"depth": depth_metrics(aux["depth"][0], context["depths"]),
            "rendered": depth_metrics(rendered, context["depths"])}


def evaluate(loaded: LoadedModel, data: str, index: str, image_size: Optional[Sequence[int]] = None,
             near: Optional[float] = None, far: Optional[float] = None, lpips_net: str = "vgg",
             backend: Optional[str] = None, progress: bool = True) -> Dict[str, object]:
    """Metrics per scene of an evaluation index (``{scene: {"context": [...], "target": [...]}}``)
    and their mean. Images come at ``image_size`` (default: the checkpoint's training size)."""
    from tqdm import tqdm

    ds = evaluation_dataset(loaded, data, index, image_size, near, far)
    cfg, size = ds.config, ds.config.image_size
    if len(ds):  # untimed warm-up: kernel builds and first allocations are not scene time
        ex = ds[0]
        reconstruct(loaded.model, ex["context"]["images"], ex["context"]["Ks"],
                    ex["context"]["viewmats"], cfg.near, cfg.far, backend=backend)
    rows = []
    for i in tqdm(range(len(ds)), desc="eval", disable=not progress):
        ex = ds[i]
        ctx, tgt = ex["context"], ex["target"]
        timer = StageTimer()
        with timer("encode"):
            g, aux = reconstruct(loaded.model, ctx["images"], ctx["Ks"], ctx["viewmats"],
                                 float(ctx["near"][0]), float(ctx["far"][0]), backend=backend,
                                 return_aux=True)
        depth = context_depth_metrics(g, aux, ctx, backend)
        h, w = tgt["images"].shape[-2:]
        with timer("render"):
            pred = render_views(g, tgt["viewmats"], tgt["Ks"], h, w, backend=backend)
        gt = tgt["images"].permute(0, 2, 3, 1)
        rows.append({"scene": ex["scene"], **image_metrics(pred, gt, lpips_net),
                     "depth_abs_rel": depth and depth["depth"]["abs_rel"],
                     "rendered_depth_abs_rel": depth and depth["rendered"]["abs_rel"],
                     "gaussians": g.num, "context_views": int(ctx["images"].shape[0]),
                     "encode_s": timer.times["encode"],
                     "render_s_per_view": timer.times["render"] / pred.shape[0]})
    keys = ("psnr", "ssim", "lpips", "depth_abs_rel", "rendered_depth_abs_rel", "gaussians",
            "encode_s", "render_s_per_view")
    mean = {}
    for k in keys:
        vals = [r[k] for r in rows if r[k] is not None]
        mean[k] = sum(vals) / len(vals) if vals and len(vals) == len(rows) else None
    return {"checkpoint": loaded.path, "data": str(data), "index": str(index),
            "image_size": list(size), "near": cfg.near, "far": cfg.far, "lpips_net": lpips_net,
            "scenes": rows, "mean": mean, "skipped": [list(s) for s in ds.skipped]}


def metrics_markdown(result: Dict[str, object]) -> str:
    cols = [("scene", "scene"), ("psnr", "PSNR ↑"), ("ssim", "SSIM ↑"), ("lpips", "LPIPS ↓"),
            ("depth_abs_rel", "depth AbsRel ↓"),
            ("rendered_depth_abs_rel", "rendered depth AbsRel ↓"), ("gaussians", "Gaussians"),
            ("encode_s", "encode s"), ("render_s_per_view", "render s/view")]
    fmt = {"psnr": "{:.2f}", "ssim": "{:.4f}", "lpips": "{:.4f}", "depth_abs_rel": "{:.3f}",
           "rendered_depth_abs_rel": "{:.3f}",
           "gaussians": "{:.0f}",
           "encode_s": "{:.3f}", "render_s_per_view": "{:.4f}"}
    lines = ["| " + " | ".join(c[1] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in list(result["scenes"]) + [dict(result["mean"], scene="**mean**")]:
        cells = []
        for key, _ in cols:
            v = r[key]
            cells.append("–" if v is None else (fmt[key].format(v) if key in fmt else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save_eval(result: Dict[str, object], out_dir: str) -> Dict[str, str]:
    """metrics.json and metrics.md in ``out_dir`` (each written atomically)."""
    from .io import write_text

    paths = {"json": os.path.join(out_dir, "metrics.json"),
             "markdown": os.path.join(out_dir, "metrics.md")}
    write_json(paths["json"], result)
    write_text(paths["markdown"], metrics_markdown(result) + "\n")
    return paths


# ------------------------------------------------------------------------------ demo

@dataclasses.dataclass
class DemoConfig:
    out: str = "runs/demo"
    checkpoint: Optional[str] = None      # None: the shipped checkpoint
    data: Optional[str] = None            # None: the packaged synthetic test split
    context_views: int = 2                # picks evaluation_index_ctx{N}.json
    scene: Optional[str] = None           # None: the first scene of that index
    video_frames: int = 48
    video_scale: int = 2                  # fly-through at this multiple of the model's size
    fps: float = 24.0
    lpips_net: str = "vgg"
    backend: Optional[str] = None
    progress: bool = True


def demo(cfg: DemoConfig) -> Dict[str, object]:
    """Reconstruct one scene of the bundled test split from its context views, write scene.ply,
    render the target views (PNG, with the ground truth beside them) and a fly-through MP4,
    and measure PSNR/SSIM/LPIPS; returns the summary also written to summary.json."""
    from .data import DatasetConfig, Re10kEvalDataset, packaged_test_split

    timer = StageTimer()
    with timer("load checkpoint"):
        loaded = load_model(cfg.checkpoint)
    data = pathlib.Path(cfg.data) if cfg.data else packaged_test_split()
    index = data / f"evaluation_index_ctx{cfg.context_views}.json"
    if not index.is_file():
        raise FileNotFoundError(f"{data} has no evaluation index for {cfg.context_views} "
                                f"context views ({index.name})")
    with timer("load views"):
        ds = Re10kEvalDataset(DatasetConfig(root=data, image_size=loaded.image_size,
                                            with_depth=False, near=loaded.near,
                                            far=loaded.far), index)
        names = [item[0] for item in ds.items]
        if cfg.scene is not None and cfg.scene not in names:
            raise ValueError(f"scene {cfg.scene!r} is not in {index}; it lists {names}")
        ex = ds[names.index(cfg.scene) if cfg.scene else 0]
    ctx, tgt = ex["context"], ex["target"]
    g = reconstruct(loaded.model, ctx["images"], ctx["Ks"], ctx["viewmats"], loaded.near,
                    loaded.far, timer=timer, backend=cfg.backend)
    os.makedirs(cfg.out, exist_ok=True)
    ply = os.path.join(cfg.out, "scene.ply")
    with timer("export PLY"):
        g.save_ply(ply)
    h, w = tgt["images"].shape[-2:]
    with timer("render targets"):
        pred = render_views(g, tgt["viewmats"], tgt["Ks"], h, w, backend=cfg.backend)
    gt = tgt["images"].permute(0, 2, 3, 1)
    with timer("metrics"):
        metrics = image_metrics(pred, gt, cfg.lpips_net)
    target_dir = os.path.join(cfg.out, "targets")
    pngs = []
    for i in range(pred.shape[0]):
        path = os.path.join(target_dir, f"target_{i:02d}.png")
        save_image(path, pred[i])
        save_image(os.path.join(target_dir, f"target_{i:02d}_vs_gt.png"),
                   torch.cat([gt[i], pred[i]], 1))
        pngs.append(path)
    vh, vw = h * cfg.video_scale, w * cfg.video_scale
    with timer("fly-through"):
        K = ctx["Ks"][0].clone()
        K[:2] *= cfg.video_scale
        frames = render_fly_through(g, ctx["viewmats"], K, vh, vw, cfg.video_frames,
                                    backend=cfg.backend,
                                    progress="video" if cfg.progress else None)
    video = os.path.join(cfg.out, "flythrough.mp4")
    save_video(video, list(frames), fps=cfg.fps)
    summary = {"scene": ex["scene"], "checkpoint": loaded.path, "context_views": cfg.context_views,
               "image_size": [h, w], "gaussians": g.num, "pixels_in_context": int(ctx["images"][:, 0].numel()),
               **metrics, "lpips_net": cfg.lpips_net, "times_s": dict(timer.times),
               "files": {"ply": ply, "targets": pngs, "video": video}}
    write_json(os.path.join(cfg.out, "summary.json"), summary)
    summary["timer"] = timer
    return summary
