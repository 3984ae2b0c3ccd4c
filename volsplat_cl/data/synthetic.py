"""Synthetic RealEstate10K-like scenes: indoor rooms with objects, real-photo and procedural textures.

Each scene is a room (axis-aligned box seen from inside: four walls, floor, ceiling) holding boxes
(yawed), spheres, vertical cylinders (pillars that occlude) and photo posters on the walls. Surfaces are
textured with scikit-image's bundled photographs (they load offline) and procedural patterns, and a
few are nearly uniform (low texture, as real walls are). Shading is Lambertian from a fixed
directional light plus a soft ceiling lamp, so a surface point has the same colour from every view
(photometric consistency holds exactly, up to resampling). Cameras follow smooth RealEstate-like
paths: a forward walk, a pan, or an orbit around an object.

The renderer is a vectorised torch ray caster: every primitive is intersected with all rays at once,
the nearest hit wins, and its texture is sampled bilinearly (pixel centres at +0.5, wrap-around for
tiled textures). Colours are averaged over ``supersample``² rays per pixel; depth is the z-depth of
the ray through the pixel centre. Everything is drawn from ``numpy.random.default_rng([seed, i])`` so a
scene depends only on (seed, scene index, frames, size).

Output: RealEstate10K chunks (see ``re10k``) with a ``depths`` entry per frame (16-bit PNG,
millimetres), an ``index.json`` and evaluation indices for the requested context-view counts.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import pathlib
import sys
from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..arguments import ArgumentParser
from .re10k import encode_depth, encode_image, pixel_to_cameras, write_index, write_re10k_chunk
from .sampling import EvaluationEntry, write_evaluation_index

__all__ = ["SyntheticConfig", "Camera", "Material", "SyntheticScene", "build_scene", "render_view",
           "render_points", "single_threaded",
           "render_scene", "scene_to_chunk_dict", "write_dataset", "make_evaluation_index",
           "make_data_main", "load_photo_textures"]

# scikit-image images bundled with the wheel (no pooch download needed).
PHOTOS_RGB = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field",
              "colorwheel")
PHOTOS_GRAY = ("brick", "grass", "gravel", "camera", "coins", "moon", "page", "text", "clock", "cell")


@dataclass
class SyntheticConfig:
    frames: int = 32
    height: int = 128
    width: int = 128
    supersample: int = 2          # rays per pixel per axis for the colour
    image_format: str = "jpeg"    # "jpeg" (as RealEstate10K) | "png" (lossless)
    jpeg_quality: int = 95
    depth_scale: float = 1000.0   # depth PNG units per metre (16 bits: rooms up to 65 m)
    fov_x_deg: Tuple[float, float] = (55.0, 75.0)
    num_objects: Tuple[int, int] = (3, 7)

    def __post_init__(self):
        if self.frames < 2:
            raise ValueError(f"frames must be >= 2, got {self.frames}")
        if self.height < 8 or self.width < 8:
            raise ValueError(f"size must be at least 8x8, got {self.height}x{self.width}")
        if self.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")
        if self.image_format not in ("jpeg", "png"):
            raise ValueError(f"image_format must be 'jpeg' or 'png', got {self.image_format!r}")


# ----------------------------------------------------------------------------- textures

@functools.lru_cache(maxsize=None)
def _photo(name: str, max_side: int = 256) -> torch.Tensor:
    """A bundled scikit-image photo as [h, w, 3] float32 in [0, 1], area-downscaled to ``max_side``
    (the renders are small, and a pre-filtered texture aliases less under bilinear lookup)."""
    import skimage.data
    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):
        img = img[0]
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3].astype(np.float32)
    img /= 255.0 if img.max() > 1.5 else 1.0
    t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None]
    scale = max_side / max(t.shape[-2:])
    if scale < 1:
        t = F.interpolate(t, scale_factor=scale, mode="area")
    return t[0].permute(1, 2, 0).contiguous()


def load_photo_textures() -> Dict[str, torch.Tensor]:
    return {n: _photo(n) for n in PHOTOS_RGB + PHOTOS_GRAY}


def _smooth_noise(rng, size: int, cells: int) -> torch.Tensor:
    grid = torch.from_numpy(rng.random((1, 1, cells, cells)).astype(np.float32))
    grid = torch.cat([grid, grid[..., :1, :]], dim=-2)
    grid = torch.cat([grid, grid[..., :1]], dim=-1)  # periodic so that tiling shows no seam
    return F.interpolate(grid, size=(size + size // cells, size + size // cells), mode="bicubic",
                         align_corners=True)[0, 0, :size, :size]


def procedural_texture(rng, kind: str, size: int = 128) -> torch.Tensor:
    """[size, size, 3] tileable pattern: checker, stripes, noise, tiles, wood or (near-)uniform."""
    c1, c2 = (torch.from_numpy(rng.uniform(0.1, 0.95, 3).astype(np.float32)) for _ in range(2))
    y, x = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32),
                          indexing="ij")
    if kind == "checker":
        n = int(rng.choice([2, 4, 8]))
        m = (((x * n // size) + (y * n // size)) % 2)
    elif kind == "stripes":
        n = int(rng.choice([3, 5, 8]))
        m = 0.5 + 0.5 * torch.sin(2 * math.pi * n * (x + y * float(rng.integers(0, 2))) / size)
    elif kind == "noise":
        m = sum(_smooth_noise(rng, size, c) * w for c, w in ((4, 0.5), (8, 0.3), (32, 0.2)))
    elif kind == "tiles":
        n = int(rng.choice([4, 8]))
        cell = size // n
        jitter = torch.from_numpy(rng.uniform(0.7, 1.0, (n, n)).astype(np.float32))
        m = jitter[(y // cell).long() % n, (x // cell).long() % n]
        grout = ((x % cell) < 2) | ((y % cell) < 2)
        m = torch.where(grout, torch.zeros_like(m), m)
    elif kind == "wood":
        n = _smooth_noise(rng, size, 4)
        m = 0.5 + 0.5 * torch.sin(2 * math.pi * (6 * y / size + 2.0 * n))
    elif kind == "uniform":
        c1 = 0.5 * c1 + 0.4  # muted, as painted walls are
        m = 0.5 + 0.02 * (_smooth_noise(rng, size, 4) - 0.5)  # low texture: a faint gradient only
        c2 = c1 * 0.9
    else:
        raise ValueError(f"unknown procedural texture {kind!r}")
    m = m.clamp(0, 1)[..., None]
    return (c1 * m + c2 * (1 - m)).contiguous()


@dataclass
class Material:
    texture: torch.Tensor         # [h, w, 3]
    metres_per_repeat: float = 1.0  # tiled: one texture copy per this many metres; <= 0: stretched
    tint: Tuple[float, float, float] = (1.0, 1.0, 1.0)


def _random_material(rng, photos: Dict[str, torch.Tensor], low_texture_p: float = 0.15,
                     photo_p: float = 0.5, metres: Tuple[float, float] = (0.8, 2.0)) -> Material:
    r = rng.random()
    if r < low_texture_p:
        return Material(procedural_texture(rng, "uniform"), 2.0)
    if r < low_texture_p + photo_p:
        name = str(rng.choice(PHOTOS_RGB + PHOTOS_GRAY))
        tint = (1.0, 1.0, 1.0) if name in PHOTOS_RGB else tuple(rng.uniform(0.55, 1.0, 3))
        return Material(photos[name], float(rng.uniform(*metres)), tint)
    kind = str(rng.choice(["checker", "stripes", "noise", "tiles", "wood"]))
    return Material(procedural_texture(rng, kind), float(rng.uniform(0.6, 1.6)))


def sample_texture(tex: torch.Tensor, u: torch.Tensor, v: torch.Tensor, wrap: bool) -> torch.Tensor:
    """Bilinear lookup at continuous texel coordinates (u along width, v along height; texel
    centres at +0.5), wrapping around (tiled) or clamping to the edge (stretched)."""
    h, w = tex.shape[:2]
    x = u - 0.5
    y = v - 0.5
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.long()
    y0 = y0.long()
    if wrap:
        xs = (x0 % w, (x0 + 1) % w)
        ys = (y0 % h, (y0 + 1) % h)
    else:
        xs = (x0.clamp(0, w - 1), (x0 + 1).clamp(0, w - 1))
        ys = (y0.clamp(0, h - 1), (y0 + 1).clamp(0, h - 1))
    flat = tex.reshape(-1, 3)
    c00 = flat[ys[0] * w + xs[0]]
    c01 = flat[ys[0] * w + xs[1]]
    c10 = flat[ys[1] * w + xs[0]]
    c11 = flat[ys[1] * w + xs[1]]
    return (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy


# ----------------------------------------------------------------------------- primitives
# World axes as the cameras' (OpenCV): x right, y down (gravity is +y), z forward.

@dataclass
class Room:
    lo: torch.Tensor      # [3] (x, y_ceiling, z) minimum corner
    hi: torch.Tensor      # [3] (x, y_floor, z) maximum corner
    materials: List[Material]  # 6 faces: -x, +x, -y (ceiling), +y (floor), -z, +z


@dataclass
class Box:
    centre: torch.Tensor
    half: torch.Tensor
    yaw: float
    material: Material


@dataclass
class Sphere:
    centre: torch.Tensor
    radius: float
    material: Material


@dataclass
class Cylinder:
    centre: torch.Tensor  # [3]; axis is vertical (y), spanning centre.y +- half_height
    radius: float
    half_height: float
    material: Material


@dataclass
class Camera:
    K: torch.Tensor        # [3, 3] pixels
    viewmat: torch.Tensor  # [4, 4] world-to-camera


@dataclass
class SyntheticScene:
    key: str
    room: Room
    objects: list
    cameras: List[Camera]
    light_dir: torch.Tensor
    lamp: torch.Tensor
    path_kind: str
    height: int
    width: int


INF = float("inf")
EPS = 1e-4


def _yaw_matrix(yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _uv_from_plane(p: torch.Tensor, axis: int) -> Tuple[torch.Tensor, torch.Tensor]:
    # The two in-plane coordinates of a face with normal along ``axis`` (metres).
    a, b = {0: (2, 1), 1: (0, 2), 2: (0, 1)}[axis]
    return p[:, a], p[:, b]


def _intersect_room(room: Room, o: torch.Tensor, d: torch.Tensor):
    # From inside: each axis exits through the bound the ray heads for; the nearest exit wins.
    bound = torch.where(d > 0, room.hi, room.lo)
    t_axes = torch.where(d.abs() > 1e-12, (bound - o) / d, torch.full_like(d, INF))
    t, axis = t_axes.min(dim=1)
    return t, axis


def _intersect_box(box: Box, o: torch.Tensor, d: torch.Tensor):
    r = _yaw_matrix(box.yaw)
    ol = (o - box.centre) @ r  # R^T (o - c) for row vectors
    dl = d @ r
    safe = torch.where(dl.abs() > 1e-12, dl, torch.full_like(dl, 1e-12))
    t1 = (-box.half - ol) / safe
    t2 = (box.half - ol) / safe
    tmin = torch.minimum(t1, t2)
    tmax = torch.maximum(t1, t2)
    t_near, axis = tmin.max(dim=1)
    t_far = tmax.min(dim=1).values
    hit = (t_near <= t_far) & (t_near > EPS)
    return torch.where(hit, t_near, torch.full_like(t_near, INF)), axis


def _intersect_sphere(s: Sphere, o: torch.Tensor, d: torch.Tensor):
    oc = o - s.centre
    a = (d * d).sum(1)
    b = (oc * d).sum(1)
    c = (oc * oc).sum(1) - s.radius ** 2
    disc = b * b - a * c
    t = (-b - torch.sqrt(disc.clamp_min(0))) / a
    return torch.where((disc >= 0) & (t > EPS), t, torch.full_like(t, INF))


def _intersect_cylinder(cyl: Cylinder, o: torch.Tensor, d: torch.Tensor):
    oc = o - cyl.centre
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = oc[:, 0] * d[:, 0] + oc[:, 2] * d[:, 2]
    c = oc[:, 0] ** 2 + oc[:, 2] ** 2 - cyl.radius ** 2
    disc = b * b - a * c
    t_side = (-b - torch.sqrt(disc.clamp_min(0))) / a.clamp_min(1e-12)
    y_side = oc[:, 1] + t_side * d[:, 1]
    side_ok = (disc >= 0) & (t_side > EPS) & (y_side.abs() <= cyl.half_height)
    t_side = torch.where(side_ok, t_side, torch.full_like(t_side, INF))
    best = t_side
    for cap in (-cyl.half_height, cyl.half_height):
        safe = torch.where(d[:, 1].abs() > 1e-12, d[:, 1], torch.full_like(d[:, 1], 1e-12))
        t_cap = (cap - oc[:, 1]) / safe
        px = oc[:, 0] + t_cap * d[:, 0]
        pz = oc[:, 2] + t_cap * d[:, 2]
        ok = (t_cap > EPS) & (px ** 2 + pz ** 2 <= cyl.radius ** 2)
        best = torch.minimum(best, torch.where(ok, t_cap, torch.full_like(t_cap, INF)))
    is_cap = best < t_side
    return best, is_cap


def _lookup(material: Material, u_m: torch.Tensor, v_m: torch.Tensor, extent: Optional[Tuple] = None):
    """Colour at in-plane coordinates (metres); ``extent`` = (u0, u1, v0, v1) stretches one copy."""
    tex = material.texture
    h, w = tex.shape[:2]
    if extent is not None:
        u0, u1, v0, v1 = extent
        u = (u_m - u0) / (u1 - u0) * w
        v = (v_m - v0) / (v1 - v0) * h
        col = sample_texture(tex, u, v, wrap=False)
    else:
        rep = material.metres_per_repeat
        col = sample_texture(tex, u_m / rep * w, v_m / rep * w, wrap=True)
    return col * torch.tensor(material.tint, dtype=col.dtype)


def _shade(scene: SyntheticScene, p: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    # View-independent Lambertian shading: ambient + directional + a soft lamp under the ceiling.
    lam = (n * -scene.light_dir).sum(1).clamp_min(0)
    to_lamp = scene.lamp - p
    dist2 = (to_lamp * to_lamp).sum(1)
    lamp = (n * to_lamp).sum(1).clamp_min(0) / torch.sqrt(dist2) / (1 + dist2 / 9.0)
    return (0.45 + 0.35 * lam + 0.45 * lamp).clamp(0, 1.3)[:, None]


def cast_rays(scene: SyntheticScene, o: torch.Tensor, d: torch.Tensor):
    """Nearest hit along rays o + t d (d need not be unit): returns (t [N], colour [N, 3])."""
    n_rays = d.shape[0]
    o = o.expand(n_rays, 3)
    t_room, room_axis = _intersect_room(scene.room, o, d)
    ts = [t_room]
    aux = [room_axis]
    for obj in scene.objects:
        if isinstance(obj, Box):
            t, axis = _intersect_box(obj, o, d)
            ts.append(t)
            aux.append(axis)
        elif isinstance(obj, Sphere):
            ts.append(_intersect_sphere(obj, o, d))
            aux.append(None)
        else:
            t, is_cap = _intersect_cylinder(obj, o, d)
            ts.append(t)
            aux.append(is_cap)
    t_all = torch.stack(ts)
    t_hit, winner = t_all.min(dim=0)
    colour = torch.zeros(n_rays, 3)
    normal = torch.zeros(n_rays, 3)
    p_all = o + t_hit[:, None] * d
    # Room faces.
    sel = torch.nonzero(winner == 0).squeeze(1)
    if sel.numel():
        p = p_all[sel]
        axis = room_axis[sel]
        positive = d[sel].gather(1, axis[:, None]).squeeze(1) > 0
        face = axis * 2 + positive.long()
        nrm = torch.zeros(sel.numel(), 3)
        nrm[torch.arange(sel.numel()), axis] = torch.where(positive, -1.0, 1.0)  # facing inward
        col = torch.zeros(sel.numel(), 3)
        for f in range(6):
            m = torch.nonzero(face == f).squeeze(1)
            if m.numel():
                u, v = _uv_from_plane(p[m], f // 2)
                col[m] = _lookup(scene.room.materials[f], u, v)
        colour[sel] = col
        normal[sel] = nrm
    for k, obj in enumerate(scene.objects, start=1):
        sel = torch.nonzero(winner == k).squeeze(1)
        if not sel.numel():
            continue
        p = p_all[sel]
        if isinstance(obj, Box):
            r = _yaw_matrix(obj.yaw)
            pl = (p - obj.centre) @ r
            axis = aux[k][sel]
            sign = torch.sign(pl.gather(1, axis[:, None]).squeeze(1))
            nl = torch.zeros(sel.numel(), 3)
            nl[torch.arange(sel.numel()), axis] = sign
            nrm = nl @ r.T
            col = torch.zeros(sel.numel(), 3)
            for ax in range(3):
                m = torch.nonzero(axis == ax).squeeze(1)
                if m.numel():
                    u, v = _uv_from_plane(pl[m], ax)
                    a, b = {0: (2, 1), 1: (0, 2), 2: (0, 1)}[ax]
                    stretched = obj.material.metres_per_repeat <= 0
                    extent = (-obj.half[a].item(), obj.half[a].item(), -obj.half[b].item(),
                              obj.half[b].item()) if stretched else None
                    col[m] = _lookup(obj.material, u, v, extent)
        elif isinstance(obj, Sphere):
            q = (p - obj.centre) / obj.radius
            nrm = q
            phi = torch.atan2(q[:, 2], q[:, 0])
            theta = torch.acos(q[:, 1].clamp(-1, 1))
            col = _lookup(obj.material, phi * obj.radius, theta * obj.radius)
        else:
            q = p - obj.centre
            is_cap = aux[k][sel]
            side_n = torch.stack([q[:, 0], torch.zeros_like(q[:, 0]), q[:, 2]], 1) / obj.radius
            cap_n = torch.stack([torch.zeros_like(q[:, 0]), torch.sign(q[:, 1]), torch.zeros_like(q[:, 0])], 1)
            nrm = torch.where(is_cap[:, None], cap_n, side_n)
            phi = torch.atan2(q[:, 2], q[:, 0])
            u = torch.where(is_cap, q[:, 0], phi * obj.radius)
            v = torch.where(is_cap, q[:, 2], q[:, 1])
            col = _lookup(obj.material, u, v)
        colour[sel] = col
        normal[sel] = nrm
    colour = (colour * _shade(scene, p_all, normal)).clamp(0, 1)
    return t_hit, colour


def _rays_through(cam: Camera, xy: torch.Tensor):
    """World-space ray origin and unnormalised directions (camera z = 1, so t is z-depth) through
    continuous image points ``xy[N, 2]`` (pixel (i, j) has its centre at (j + 0.5, i + 0.5))."""
    c2w = torch.linalg.inv(cam.viewmat.double()).float()
    k_inv = torch.linalg.inv(cam.K.double()).float()
    pix = torch.cat([xy.float(), torch.ones(xy.shape[0], 1)], 1)
    return c2w[:3, 3], (pix @ k_inv.T) @ c2w[:3, :3].T


def _pixel_rays(cam: Camera, h: int, w: int, offsets: Sequence[float]):
    """Rays through the points (j + ox, i + oy) of every pixel, for each (ox, oy) offset pair:
    origin [3] and directions [S, H*W, 3]."""
    i, j = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                          indexing="ij")
    dirs = []
    for oy in offsets:
        for ox in offsets:
            origin, d = _rays_through(cam, torch.stack([j.reshape(-1) + ox, i.reshape(-1) + oy], 1))
            dirs.append(d)
    return origin, torch.stack(dirs)


def render_points(scene: SyntheticScene, cam: Camera, xy: torch.Tensor):
    """(colour [N, 3], z-depth [N]) of the single rays through image points ``xy[N, 2]``."""
    origin, d = _rays_through(cam, xy)
    depth, colour = cast_rays(scene, origin, d)
    return colour, depth


def render_view(scene: SyntheticScene, cam: Camera, supersample: int = 2):
    """(image [H, W, 3] float32 in [0, 1], z-depth [H, W] float32 metres) of one camera."""
    h, w = scene.height, scene.width
    origin, centre_dirs = _pixel_rays(cam, h, w, [0.5])
    depth, _ = cast_rays(scene, origin, centre_dirs[0])
    offsets = [(s + 0.5) / supersample for s in range(supersample)]
    _, dirs = _pixel_rays(cam, h, w, offsets)
    _, colours = cast_rays(scene, origin, dirs.reshape(-1, 3))
    image = colours.reshape(len(offsets) ** 2, h * w, 3).mean(0)
    return image.reshape(h, w, 3), depth.reshape(h, w)


@contextlib.contextmanager
def single_threaded():
    """The caster's tensors are small (H*W rays): intra-op threads gain little and, on a shared
    machine, stall for seconds at their barriers; one thread renders steadily."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def render_scene(scene: SyntheticScene, supersample: int = 2):
    """(images [T, H, W, 3], depths [T, H, W]) of every camera of the scene."""
    with single_threaded():
        out = [render_view(scene, cam, supersample) for cam in scene.cameras]
    return torch.stack([o[0] for o in out]), torch.stack([o[1] for o in out])


# ----------------------------------------------------------------------------- scene building

def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    f = target - position
    f = f / np.linalg.norm(f)
    right = np.cross(np.array([0.0, 1.0, 0.0]), f)
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    return np.stack([right, down, f], axis=1)  # camera-to-world rotation (columns = camera axes)


def _yaw_pitch(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return r_yaw @ r_pitch


def _camera_path(rng, kind: str, frames: int, lo: np.ndarray, hi: np.ndarray, eye_y: float):
    """Camera-to-world (R [T,3,3], positions [T,3]) of a smooth path inside the room box."""
    s = np.linspace(0.0, 1.0, frames)
    ease = 0.5 - 0.5 * np.cos(np.pi * s)  # starts and stops smoothly, like a hand-held walk
    centre = (lo + hi) / 2
    size = hi - lo
    margin = 0.6
    wobble = 0.02 * np.sin(2 * np.pi * (rng.uniform(0.5, 1.5) * s + rng.uniform()))
    pitch = np.deg2rad(rng.uniform(-6, 6)) + np.deg2rad(2) * np.sin(2 * np.pi * s * rng.uniform(0.3, 1))
    if kind == "forward":
        yaw0 = rng.uniform(-0.4, 0.4) + (np.pi if rng.random() < 0.5 else 0.0)
        heading = np.array([math.sin(yaw0), 0.0, math.cos(yaw0)])
        length = min(rng.uniform(1.2, 2.2), 0.5 * size[2])
        start = centre - heading * length / 2 + np.array([rng.uniform(-0.5, 0.5) * (size[0] / 2 - margin), 0, 0])
        pos = start[None] + ease[:, None] * length * heading[None]
        yaw = yaw0 + np.deg2rad(rng.uniform(-8, 8)) * np.sin(np.pi * s)
        rots = np.stack([_yaw_pitch(a, b) for a, b in zip(yaw, pitch)])
    elif kind == "pan":
        yaw0 = rng.uniform(-np.pi, np.pi)
        sweep = np.deg2rad(rng.uniform(35, 70)) * (1 if rng.random() < 0.5 else -1)
        start = centre + np.array([rng.uniform(-1, 1) * (size[0] / 2 - margin - 0.3), 0,
                                   rng.uniform(-1, 1) * (size[2] / 2 - margin - 0.3)])
        drift = rng.normal(size=3) * np.array([0.25, 0, 0.25])
        pos = start[None] + ease[:, None] * drift[None]
        yaw = yaw0 + sweep * ease
        rots = np.stack([_yaw_pitch(a, b) for a, b in zip(yaw, pitch)])
    elif kind == "orbit":
        target = centre + np.array([rng.uniform(-0.5, 0.5), 0.3, rng.uniform(-0.5, 0.5)])
        radius = min(rng.uniform(1.4, 2.2), size[0] / 2 - margin, size[2] / 2 - margin)
        a0 = rng.uniform(-np.pi, np.pi)
        sweep = np.deg2rad(rng.uniform(40, 80)) * (1 if rng.random() < 0.5 else -1)
        ang = a0 + sweep * ease
        pos = target[None] + radius * np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], 1)
        pos[:, 1] = eye_y
        rots = np.stack([_look_at(p, target) for p in pos])
    else:
        raise ValueError(f"unknown camera path {kind!r}")
    pos = pos.copy()
    pos[:, 1] = eye_y + wobble
    pos = np.clip(pos, lo + margin, hi - margin)
    return rots, pos


def build_scene(seed: int, index: int, config: SyntheticConfig,
                photos: Optional[Dict[str, torch.Tensor]] = None) -> SyntheticScene:
    rng = np.random.default_rng([int(seed), int(index)])
    photos = load_photo_textures() if photos is None else photos
    width, depth, height = rng.uniform(4.0, 7.0), rng.uniform(5.0, 9.0), rng.uniform(2.5, 3.2)
    eye_height = rng.uniform(1.4, 1.7)
    # Cameras sit at y ~ 0; the floor is at +eye_height (y points down), the ceiling above.
    lo = np.array([-width / 2, eye_height - height, -depth / 2])
    hi = np.array([width / 2, eye_height, depth / 2])
    # Walls: mostly large-scale photo or pattern textures, some plain (the low-texture case).
    wall = _random_material(rng, photos, low_texture_p=0.2, photo_p=0.55, metres=(1.5, 3.0))
    materials = [wall if rng.random() < 0.5 else
                 _random_material(rng, photos, low_texture_p=0.2, photo_p=0.55, metres=(1.5, 3.0))
                 for _ in range(4)]
    ceiling = Material(procedural_texture(rng, "uniform"), 2.0)
    floor = Material(procedural_texture(rng, str(rng.choice(["tiles", "wood", "checker", "noise"]))),
                     float(rng.uniform(0.6, 1.5)))
    materials = [materials[0], materials[1], ceiling, floor, materials[2], materials[3]]
    room = Room(torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32), materials)

    kind = str(rng.choice(["forward", "pan", "orbit"]))
    rots, positions = _camera_path(rng, kind, config.frames, lo, hi, eye_y=0.0)
    fov = math.radians(rng.uniform(*config.fov_x_deg))
    fx = config.width / 2 / math.tan(fov / 2)
    k = torch.tensor([[fx, 0, config.width / 2], [0, fx, config.height / 2], [0, 0, 1]], dtype=torch.float32)
    cameras = []
    for r, p in zip(rots, positions):
        w2c = np.eye(4)
        w2c[:3, :3] = r.T
        w2c[:3, 3] = -r.T @ p
        cameras.append(Camera(k.clone(), torch.tensor(w2c, dtype=torch.float32)))

    objects = []

    def clear_of_path(c: np.ndarray, radius: float) -> bool:
        return bool(np.min(np.linalg.norm((positions - c)[:, [0, 2]], axis=1)) > radius + 0.45)

    n_objects = int(rng.integers(config.num_objects[0], config.num_objects[1] + 1))
    tries = 0
    while len(objects) < n_objects and tries < 200:
        tries += 1
        kind_obj = str(rng.choice(["box", "box", "sphere", "cylinder", "pillar"]))
        mat = _random_material(rng, photos, low_texture_p=0.1, photo_p=0.6, metres=(0.6, 1.5))
        x = rng.uniform(lo[0] + 0.4, hi[0] - 0.4)
        z = rng.uniform(lo[2] + 0.4, hi[2] - 0.4)
        if kind_obj == "box":
            half = rng.uniform([0.2, 0.15, 0.2], [0.6, 0.6, 0.6])
            c = np.array([x, hi[1] - half[1], z])
            if clear_of_path(c, float(np.linalg.norm(half[[0, 2]]))):
                objects.append(Box(torch.tensor(c, dtype=torch.float32), torch.tensor(half, dtype=torch.float32),
                                   float(rng.uniform(0, np.pi)), mat))
        elif kind_obj == "sphere":
            radius = rng.uniform(0.2, 0.5)
            c = np.array([x, hi[1] - radius - rng.uniform(0, 0.8), z])
            if clear_of_path(c, radius):
                objects.append(Sphere(torch.tensor(c, dtype=torch.float32), float(radius), mat))
        else:
            radius = rng.uniform(0.12, 0.25) if kind_obj == "pillar" else rng.uniform(0.2, 0.45)
            half_h = (hi[1] - lo[1]) / 2 if kind_obj == "pillar" else rng.uniform(0.2, 0.6)
            c = np.array([x, hi[1] - half_h, z])
            if clear_of_path(c, radius):
                objects.append(Cylinder(torch.tensor(c, dtype=torch.float32), float(radius), float(half_h), mat))
    # Photo posters: thin boxes against the walls carrying one stretched photograph each.
    for _ in range(int(rng.integers(3, 7))):
        name = str(rng.choice(PHOTOS_RGB))
        tex = photos[name]
        aspect = tex.shape[1] / tex.shape[0]
        ph = rng.uniform(0.6, 1.2)
        pw = ph * aspect
        wall_idx = int(rng.integers(0, 4))
        y = rng.uniform(lo[1] + ph / 2 + 0.3, hi[1] - ph / 2 - 0.8)
        if wall_idx < 2:  # x walls: poster spans z
            x = lo[0] + 0.011 if wall_idx == 0 else hi[0] - 0.011
            z = rng.uniform(lo[2] + pw / 2 + 0.1, hi[2] - pw / 2 - 0.1)
            half, yaw = np.array([0.01, ph / 2, pw / 2]), 0.0
            c = np.array([x, y, z])
        else:  # z walls: poster spans x
            z = lo[2] + 0.011 if wall_idx == 2 else hi[2] - 0.011
            x = rng.uniform(lo[0] + pw / 2 + 0.1, hi[0] - pw / 2 - 0.1)
            half, yaw = np.array([pw / 2, ph / 2, 0.01]), 0.0
            c = np.array([x, y, z])
        objects.append(Box(torch.tensor(c, dtype=torch.float32), torch.tensor(half, dtype=torch.float32),
                           yaw, Material(tex, -1.0)))
    light = np.array([rng.uniform(-0.6, 0.6), 1.0, rng.uniform(-0.6, 0.6)])  # pointing down-ish
    lamp = np.array([rng.uniform(lo[0] + 1, hi[0] - 1), lo[1] + 0.3, rng.uniform(lo[2] + 1, hi[2] - 1)])
    return SyntheticScene(key=f"synthetic_{seed:04d}_{index:06d}", room=room, objects=objects, cameras=cameras,
                          light_dir=torch.tensor(light / np.linalg.norm(light), dtype=torch.float32),
                          lamp=torch.tensor(lamp, dtype=torch.float32), path_kind=kind,
                          height=config.height, width=config.width)


# ----------------------------------------------------------------------------- writing

def scene_to_chunk_dict(scene: SyntheticScene, images: torch.Tensor, depths: torch.Tensor,
                        config: SyntheticConfig) -> dict:
    ks = torch.stack([c.K for c in scene.cameras])
    viewmats = torch.stack([c.viewmat for c in scene.cameras])
    t = len(scene.cameras)
    return {
        "key": scene.key,
        "url": f"synthetic://volsplat-cl/{scene.key}",
        "timestamps": torch.arange(t, dtype=torch.int64) * 33_333,  # microseconds at 30 fps, as RE10K
        "cameras": pixel_to_cameras(ks, viewmats, scene.height, scene.width),
        "images": [encode_image(im, config.image_format, config.jpeg_quality) for im in images],
        "depths": [encode_depth(d, config.depth_scale) for d in depths],
        "depth_scale": float(config.depth_scale),
        "path_kind": scene.path_kind,
    }


def make_evaluation_index(keys: Sequence[str], num_frames: int, num_context: int, num_targets: int,
                          seed: int) -> Dict[str, EvaluationEntry]:
    """Fixed evaluation views per scene: the context views spread evenly over the middle 80% of the
    sequence (a wide baseline, as RE10K's evaluation index), targets drawn between them."""
    entries = {}
    for i, key in enumerate(keys):
        rng = np.random.default_rng([int(seed), 7919, i, num_context])
        span = max(num_context, int(round(0.8 * (num_frames - 1))))
        left = int(rng.integers(0, num_frames - span)) if num_frames - 1 > span else 0
        right = min(num_frames - 1, left + span)
        context = sorted({int(round(x)) for x in np.linspace(left, right, num_context)})
        if len(context) < num_context:
            raise ValueError(f"{num_frames} frames cannot hold {num_context} distinct context views")
        candidates = [f for f in range(left + 1, right) if f not in context]
        if len(candidates) < num_targets:
            raise ValueError(f"{num_frames} frames leave {len(candidates)} target views, need {num_targets}")
        targets = sorted(rng.choice(candidates, size=num_targets, replace=False).tolist())
        entries[key] = EvaluationEntry(context, [int(t) for t in targets])
    return entries


def write_dataset(out: pathlib.Path, num_scenes: int, seed: int, config: SyntheticConfig,
                  scenes_per_chunk: int = 16, evaluation_contexts: Sequence[int] = (2, 6),
                  num_eval_targets: int = 3, progress: bool = True) -> pathlib.Path:
    """Render ``num_scenes`` scenes into chunks under ``out`` (+ index.json, evaluation indices and a
    manifest of the parameters)."""
    from tqdm import tqdm
    for n in evaluation_contexts:  # fail before rendering if the frames cannot hold the views
        make_evaluation_index(["check"], config.frames, n, num_eval_targets, seed)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    photos = load_photo_textures()
    chunk_keys: Dict[str, List[str]] = {}
    pending: List[dict] = []
    keys: List[str] = []

    def flush():
        if pending:
            name = f"{len(chunk_keys):06d}.torch"
            write_re10k_chunk(out / name, pending)
            chunk_keys[name] = [s["key"] for s in pending]
            pending.clear()

    depth_range = [INF, 0.0]
    for i in tqdm(range(num_scenes), desc="rendering scenes", unit="scene", disable=not progress):
        scene = build_scene(seed, i, config, photos)
        images, depths = render_scene(scene, config.supersample)
        depth_range = [min(depth_range[0], float(depths.min())), max(depth_range[1], float(depths.max()))]
        pending.append(scene_to_chunk_dict(scene, images, depths, config))
        keys.append(scene.key)
        if len(pending) >= scenes_per_chunk:
            flush()
    flush()
    write_index(out, chunk_keys)
    for n in evaluation_contexts:
        write_evaluation_index(out / f"evaluation_index_ctx{n}.json",
                               make_evaluation_index(keys, config.frames, n, num_eval_targets, seed))
    manifest = {"generator": "volsplat_cl.data.synthetic", "scenes": num_scenes, "seed": seed,
                "scenes_per_chunk": scenes_per_chunk, "evaluation_contexts": list(evaluation_contexts),
                "num_eval_targets": num_eval_targets, "config": asdict(config),
                "depth_range": depth_range,
                # near/far planes for DatasetConfig that bracket every rendered depth.
                "suggested_near_far": [round(0.8 * depth_range[0], 3), round(1.25 * depth_range[1], 3)]}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out


def _parse_size(text: str) -> Tuple[int, int]:
    parts = text.lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be N or HxW, got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or min(values) < 8:
        raise argparse.ArgumentTypeError(f"size must be N or HxW with sides >= 8, got {text!r}")
    return values[0], values[1]


def make_data_parser(parser: Optional[argparse.ArgumentParser] = None) -> argparse.ArgumentParser:
    parser = parser or ArgumentParser(
        prog="volsplat-cl make-data",
        description="Render synthetic RealEstate10K-format scenes (chunks + index.json + depth).")
    parser.add_argument("--scenes", type=int, default=16, help="number of scenes (default 16)")
    parser.add_argument("--frames", type=int, default=32, help="frames per scene (default 32)")
    parser.add_argument("--size", type=_parse_size, default=(128, 128),
                        help="image size N or HxW, sides >= 8 (default 128)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--scenes-per-chunk", type=int, default=16,
                        help="scenes per .torch chunk file (default 16)")
    parser.add_argument("--format", choices=("jpeg", "png"), default="jpeg",
                        help="encoding of the frames in the chunks (default jpeg)")
    parser.add_argument("--jpeg-quality", type=int, default=95,
                        help="JPEG quality 1-100 for --format jpeg (default 95)")
    parser.add_argument("--supersample", type=int, default=2, help="rays per pixel per axis (default 2)")
    parser.add_argument("--eval-contexts", type=int, nargs="*", default=[2, 6],
                        help="write evaluation_index_ctx<N>.json for these context counts "
                        "(default 2 6)")
    parser.add_argument("--eval-targets", type=int, default=3,
                        help="target views per evaluation scene (default 3)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def make_data_main(argv: Optional[Sequence[str]] = None) -> int:
    parser = make_data_parser()
    args = parser.parse_args(argv)
    for name, low in (("scenes", 1), ("frames", 2), ("scenes_per_chunk", 1), ("jpeg_quality", 1),
                      ("supersample", 1), ("eval_targets", 1)):
        if getattr(args, name) < low:
            parser.error(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    if args.jpeg_quality > 100:
        parser.error(f"--jpeg-quality must be <= 100, got {args.jpeg_quality}")
    for n in args.eval_contexts:  # fail before rendering if the frames cannot hold the views
        if n < 2:
            parser.error(f"--eval-contexts: each count must be >= 2, got {n}")
        try:
            make_evaluation_index(["check"], args.frames, n, args.eval_targets, args.seed)
        except ValueError as exc:
            parser.error(f"--frames {args.frames} is too few for --eval-contexts {n} with "
                         f"--eval-targets {args.eval_targets} ({exc})")
    config = SyntheticConfig(frames=args.frames, height=args.size[0], width=args.size[1],
                             supersample=args.supersample, image_format=args.format,
                             jpeg_quality=args.jpeg_quality)
    out = write_dataset(pathlib.Path(args.out), args.scenes, args.seed, config, args.scenes_per_chunk,
                        args.eval_contexts, args.eval_targets, progress=not args.quiet)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["command"] = "volsplat-cl make-data " + " ".join(
        a for a in (argv if argv is not None else sys.argv[1:]) if a != "--quiet")
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"wrote {args.scenes} scenes to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(make_data_main())
