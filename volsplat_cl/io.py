"""Images, videos and camera files. Every writer goes through a temp file and a rename, so a
reader never sees a half-written file."""
from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import tempfile
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch


@contextlib.contextmanager
def atomic_output(path: str, suffix: Optional[str] = None) -> Iterator[str]:
    """A temp file name beside ``path`` to write to; on a clean exit it is renamed over ``path``
    (a reader never sees a half-written file), on an error removed. The file gets the mode a
    plain ``open`` would give it (mkstemp's is 0600)."""
    directory = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix or pathlib.Path(path).suffix,
                               dir=directory)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _to_uint8(image: torch.Tensor) -> np.ndarray:
    """[H, W, 3] or [3, H, W] float in [0, 1] -> HxWx3 uint8 BGR (OpenCV's order)."""
    if image.dim() == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
        image = image.permute(1, 2, 0)
    arr = (image.detach().float().clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
    return np.ascontiguousarray(arr[..., ::-1])


def save_image(path: str, image: torch.Tensor) -> None:
    import cv2

    with atomic_output(path, pathlib.Path(path).suffix or ".png") as tmp:
        if not cv2.imwrite(tmp, _to_uint8(image)):
            raise OSError(f"could not encode {path}")


def read_image(path: str) -> torch.Tensor:
    """[3, H, W] float32 in [0, 1]; a clear error for a missing or unreadable file."""
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"image {path} does not exist")
    arr = cv2.imread(path, cv2.IMREAD_COLOR)
    if arr is None:
        raise ValueError(f"image {path} could not be decoded")
    return torch.from_numpy(arr[..., ::-1].copy()).permute(2, 0, 1).float() / 255.0


def save_video(path: str, frames: Sequence[torch.Tensor], fps: float = 24.0) -> None:
    """MP4 (mp4v) through OpenCV; frames [H, W, 3] in [0, 1]."""
    import cv2

    if not frames:
        raise ValueError("save_video: no frames")
    h, w = frames[0].shape[:2]
    with atomic_output(path, ".mp4") as tmp:
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise OSError(f"OpenCV cannot write MP4 video {path}")
        for f in frames:
            writer.write(_to_uint8(f))
        writer.release()


def write_json(path: str, obj) -> None:
    with atomic_output(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(obj, f, indent=1)


def write_text(path: str, text: str) -> None:
    with atomic_output(path, pathlib.Path(path).suffix or ".txt") as tmp, open(tmp, "w") as f:
        f.write(text)


def read_cameras_json(path: str) -> List[Dict[str, object]]:
    """cameras.json: ``[{"image": name, "K": 3x3 pixels, "viewmat": 4x4 world-to-camera}, ...]``
    (OpenCV axes) or ``{"frames": [...]}``; each entry becomes {"image", "K", "viewmat"} plus
    "width" and "height" (pixels) where the entry gives them."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"cameras file {path} does not exist")
    try:
        data = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    frames = data.get("frames") if isinstance(data, dict) else data
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: expected a non-empty list of cameras (or {{'frames': [...]}})")
    out = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or "K" not in fr or "viewmat" not in fr:
            raise ValueError(f"{path}: camera #{i} needs 'K' (3x3) and 'viewmat' (4x4)")
        K = torch.tensor(fr["K"], dtype=torch.float32)
        vm = torch.tensor(fr["viewmat"], dtype=torch.float32)
        if K.shape != (3, 3) or vm.shape != (4, 4):
            raise ValueError(f"{path}: camera #{i}: K must be 3x3 and viewmat 4x4, got "
                             f"{list(K.shape)} and {list(vm.shape)}")
        size = {}
        for key in ("width", "height"):
            if key in fr:
                if not isinstance(fr[key], int) or fr[key] < 1:
                    raise ValueError(f"{path}: camera #{i}: {key} must be a positive integer, "
                                     f"got {fr[key]!r}")
                size[key] = fr[key]
        out.append({"image": fr.get("image"), "K": K, "viewmat": vm, **size})
    return out


def _qvec_to_rotmat(q: Sequence[float]) -> torch.Tensor:
    from .model.gaussians import quat_to_rotmat
    return quat_to_rotmat(torch.tensor(q, dtype=torch.float64)).float()


def colmap_intrinsics(model: str, params: Sequence[float], where: str) -> torch.Tensor:
    """K [3,3] of a COLMAP camera model's parameters (distortion ignored; focal lengths and
    principal point kept), for the text and the binary model readers."""
    counts = {"SIMPLE_PINHOLE": 3, "SIMPLE_RADIAL": 4, "RADIAL": 5, "PINHOLE": 4, "OPENCV": 8,
              "FULL_OPENCV": 12}
    if model not in counts:
        raise ValueError(f"{where}: camera model {model} is not supported "
                         f"(supported: {', '.join(counts)})")
    if len(params) < counts[model]:
        raise ValueError(f"{where}: camera model {model} needs {counts[model]} parameters, "
                         f"got {len(params)}")
    if model.startswith("SIMPLE") or model == "RADIAL":
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    else:
        fx, fy, cx, cy = params[:4]
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32)


def read_colmap_text(model_dir: str) -> List[Dict[str, object]]:
    """A COLMAP text model (cameras.txt + images.txt) as {"image", "K", "viewmat", "width",
    "height"} entries.

    COLMAP's camera frame is OpenCV's (x right, y down, z forward) and its pose is
    world-to-camera, so R, t map directly; pixel coordinates put the first pixel's centre at
    (0.5, 0.5), as DESIGN.md does. Models PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL/RADIAL/OPENCV
    (distortion ignored, with the principal point and focal lengths kept)."""
    cams_path = os.path.join(model_dir, "cameras.txt")
    imgs_path = os.path.join(model_dir, "images.txt")
    for p in (cams_path, imgs_path):
        if not os.path.isfile(p):
            raise FileNotFoundError(f"COLMAP model {model_dir} lacks {os.path.basename(p)}")
    cameras = {}
    for line in pathlib.Path(cams_path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        cam_id, model, params = int(parts[0]), parts[1], [float(x) for x in parts[4:]]
        width, height = int(parts[2]), int(parts[3])
        cameras[cam_id] = (colmap_intrinsics(model, params, cams_path), width, height)
    out = []
    lines = [ln for ln in pathlib.Path(imgs_path).read_text().splitlines() if not ln.startswith("#")]
    # images.txt alternates a pose line and a 2D-points line (possibly empty)
    i = 0
    while i < len(lines):
        if not lines[i].strip():
            i += 1
            continue
        parts = lines[i].split()
        q = [float(x) for x in parts[1:5]]
        t = torch.tensor([float(x) for x in parts[5:8]])
        cam_id, name = int(parts[8]), parts[9]
        if cam_id not in cameras:
            raise ValueError(f"{imgs_path}: image {name} names unknown camera {cam_id}")
        vm = torch.eye(4)
        vm[:3, :3] = _qvec_to_rotmat(q)
        vm[:3, 3] = t
        K, width, height = cameras[cam_id]
        out.append({"image": name, "K": K, "viewmat": vm, "width": width, "height": height})
        i += 2
    if not out:
        raise ValueError(f"{imgs_path}: no images")
    return out


def interpolate_cameras(viewmats: torch.Tensor, frames: int) -> torch.Tensor:
    """A smooth path through the camera centres of ``viewmats`` [V,4,4] (slerp of rotations,
    linear centres) with ``frames`` poses."""
    from .model.gaussians import quat_to_rotmat, rotmat_to_quat

    v = viewmats.shape[0]
    c2w = torch.linalg.inv(viewmats.double())
    quats = rotmat_to_quat(c2w[:, :3, :3])
    centres = c2w[:, :3, 3]
    out = []
    for f in range(frames):
        s = f / max(1, frames - 1) * (v - 1)
        i = min(int(s), v - 2) if v > 1 else 0
        a = s - i if v > 1 else 0.0
        q0, q1 = quats[i], quats[min(i + 1, v - 1)]
        if float((q0 * q1).sum()) < 0:
            q1 = -q1
        dot = min(float((q0 * q1).sum()), 1.0)
        theta = np.arccos(dot)
        if theta < 1e-6:
            q = q0
        else:
            q = (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = quat_to_rotmat(q)
        m[:3, 3] = (1 - a) * centres[i] + a * centres[min(i + 1, v - 1)]
        out.append(torch.linalg.inv(m))
    return torch.stack(out).to(viewmats.dtype)


def image_size_of(images: Sequence[torch.Tensor]) -> Tuple[int, int]:
    sizes = {tuple(im.shape[-2:]) for im in images}
    if len(sizes) != 1:
        raise ValueError(f"all images must have the same size, got {sorted(sizes)}")
    return sizes.pop()


# ------------------------------------------------------------------------------ more camera files

class CameraFileError(ValueError):
    """A camera file that is not what it claims to be: one line naming the file and the fault."""


# COLMAP's camera model ids (src/colmap/sensor/models.h) and their parameter counts.
COLMAP_MODEL_IDS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4),
                    3: ("RADIAL", 5), 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8),
                    6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
                    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
                    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16)}


class _BinaryReader:
    """Little-endian fields of a COLMAP binary file, each checked against the bytes left, so a
    count in a corrupt file never makes it allocate or loop more than the file's size allows."""

    def __init__(self, data: bytes, path: str):
        self.data, self.path, self.pos = data, path, 0

    def need(self, nbytes: int, what: str) -> None:
        if nbytes > len(self.data) - self.pos:
            raise CameraFileError(f"{self.path}: truncated ({what} needs {nbytes} bytes at offset "
                                  f"{self.pos}, {len(self.data) - self.pos} left)")

    def unpack(self, fmt: str, what: str):
        import struct

        size = struct.calcsize("<" + fmt)
        self.need(size, what)
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def name(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise CameraFileError(f"{self.path}: truncated (an image name has no terminator)")
        raw, self.pos = self.data[self.pos:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CameraFileError(f"{self.path}: an image name is not UTF-8") from None


def _finite(values: Sequence[float]) -> bool:
    return all(np.isfinite(v) for v in values)


def read_colmap_binary(model_dir: str) -> List[Dict[str, object]]:
    """A COLMAP binary model (cameras.bin + images.bin) as the entries of
    :func:`read_colmap_text` (the same conventions and camera models)."""
    cams_path = os.path.join(model_dir, "cameras.bin")
    imgs_path = os.path.join(model_dir, "images.bin")
    for p in (cams_path, imgs_path):
        if not os.path.isfile(p):
            raise FileNotFoundError(f"COLMAP model {model_dir} lacks {os.path.basename(p)}")
    r = _BinaryReader(pathlib.Path(cams_path).read_bytes(), cams_path)
    (count,) = r.unpack("Q", "the camera count")
    r.need(count * 24, f"{count} cameras")  # 24 bytes: the smallest camera record
    cameras = {}
    for _ in range(count):
        cam_id, model_id, width, height = r.unpack("iiQQ", "a camera")
        if model_id not in COLMAP_MODEL_IDS:
            raise CameraFileError(f"{cams_path}: camera {cam_id} has unknown model id {model_id}")
        model, nparams = COLMAP_MODEL_IDS[model_id]
        params = r.unpack(f"{nparams}d", f"camera {cam_id}'s parameters")
        if not (1 <= width < 2 ** 31 and 1 <= height < 2 ** 31) or not _finite(params):
            raise CameraFileError(f"{cams_path}: camera {cam_id} has size {width}x{height} and "
                                  f"parameters {list(params)}; expected a positive size and "
                                  "finite parameters")
        cameras[cam_id] = (colmap_intrinsics(model, params, cams_path), int(width), int(height))
    r = _BinaryReader(pathlib.Path(imgs_path).read_bytes(), imgs_path)
    (count,) = r.unpack("Q", "the image count")
    r.need(count * 73, f"{count} images")  # 73 bytes: the smallest image record
    out = []
    for _ in range(count):
        values = r.unpack("i7di", "an image pose")
        q, t, cam_id = values[1:5], values[5:8], values[8]
        name = r.name()
        (points,) = r.unpack("Q", f"image {name}'s point count")
        r.need(points * 24, f"image {name}'s {points} points")
        r.pos += points * 24  # 2D points (x, y, point3D id): not needed here
        out.append(_colmap_image(q, t, cam_id, name, cameras, imgs_path))
    if not out:
        raise CameraFileError(f"{imgs_path}: no images")
    return out


def _colmap_image(q, t, cam_id, name, cameras, where) -> Dict[str, object]:
    if cam_id not in cameras:
        raise CameraFileError(f"{where}: image {name} names unknown camera {cam_id}")
    norm = float(np.linalg.norm(q)) if _finite(q) else 0.0
    if not (norm > 1e-6 and _finite(t)):
        raise CameraFileError(f"{where}: image {name} has pose q={list(q)} t={list(t)}; "
                              "expected a non-zero quaternion and a finite translation")
    vm = torch.eye(4)
    vm[:3, :3] = _qvec_to_rotmat([v / norm for v in q])
    vm[:3, 3] = torch.tensor([float(v) for v in t])
    K, width, height = cameras[cam_id]
    return {"image": name, "K": K, "viewmat": vm, "width": width, "height": height}


# nerfstudio's and instant-ngp's cameras look down -z with y up (OpenGL); OpenCV's down +z, y down.
_OPENGL_TO_OPENCV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


def read_transforms_json(path: str) -> List[Dict[str, object]]:
    """A nerfstudio / instant-ngp ``transforms.json`` as {"image", "K", "viewmat", "width",
    "height"} entries: camera-to-world ``transform_matrix`` in OpenGL axes becomes an OpenCV
    world-to-camera viewmat; intrinsics ``fl_x``/``fl_y``/``cx``/``cy`` or ``camera_angle_x``
    (/``_y``), with ``w``/``h``, at the top level or per frame (distortion ignored). Both
    formats put pixel centres at +0.5, as DESIGN.md does."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"cameras file {path} does not exist")
    try:
        data = json.loads(pathlib.Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CameraFileError(f"{path}: not valid JSON ({exc})") from None
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list) or not frames:
        raise CameraFileError(f"{path}: expected {{'frames': [...]}} with at least one frame")
    out = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict):
            raise CameraFileError(f"{path}: frame #{i} is not an object")
        out.append(_transforms_frame(path, i, {**data, **fr}))
    return out


def _transforms_frame(path: str, i: int, fr: dict) -> Dict[str, object]:
    where = f"{path}: frame #{i}"
    model = fr.get("camera_model", "OPENCV")
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise CameraFileError(f"{where}: camera_model {model!r} is not supported "
                              "(OPENCV, PINHOLE or SIMPLE_PINHOLE)")

    def number(key, positive=True):
        v = fr.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) \
                or (positive and not v > 0):
            raise CameraFileError(f"{where}: {key} must be a {'positive ' if positive else ''}"
                                  f"finite number, got {v!r}")
        return float(v)

    w, h = number("w"), number("h")
    if w is None or h is None or w != int(w) or h != int(h) or max(w, h) >= 2 ** 31:
        raise CameraFileError(f"{where}: needs the image size 'w' and 'h' (positive integers), "
                              f"got w={fr.get('w')!r} h={fr.get('h')!r}")
    fx, fy = number("fl_x"), number("fl_y")
    angle_x, angle_y = number("camera_angle_x"), number("camera_angle_y")
    for angle, key in ((angle_x, "camera_angle_x"), (angle_y, "camera_angle_y")):
        if angle is not None and not angle < math.pi:
            raise CameraFileError(f"{where}: {key} must be below pi radians, got {angle}")
    if fx is None and angle_x is not None:
        fx = 0.5 * w / math.tan(0.5 * angle_x)
    if fy is None and angle_y is not None:
        fy = 0.5 * h / math.tan(0.5 * angle_y)
    fx, fy = fx or fy, fy or fx
    if fx is None:
        raise CameraFileError(f"{where}: needs 'fl_x' (pixels) or 'camera_angle_x' (radians)")
    cx, cy = number("cx", positive=False), number("cy", positive=False)
    cx, cy = w / 2 if cx is None else cx, h / 2 if cy is None else cy
    name = fr.get("file_path")
    if not isinstance(name, str) or not name:
        raise CameraFileError(f"{where}: needs 'file_path' (the image)")
    try:
        c2w = torch.tensor(fr.get("transform_matrix"), dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        c2w = None
    if c2w is None or c2w.shape != (4, 4) or not bool(torch.isfinite(c2w).all()) \
            or abs(float(torch.linalg.det(c2w[:3, :3])) - 1) > 1e-3:
        raise CameraFileError(f"{where}: 'transform_matrix' must be a rigid 4x4 camera-to-world "
                              "matrix of finite numbers")
    viewmat = torch.linalg.inv(c2w @ _OPENGL_TO_OPENCV).float()
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32)
    return {"image": name, "K": K, "viewmat": viewmat, "width": int(w), "height": int(h)}


def cameras_json_entries(images: Sequence[str], Ks: torch.Tensor, viewmats: torch.Tensor,
                         width: int, height: int) -> Dict[str, object]:
    """What :func:`read_cameras_json` reads: per image its file name, K, viewmat and size."""
    return {"frames": [{"image": os.path.basename(p), "K": K.tolist(), "viewmat": vm.tolist(),
                        "width": int(width), "height": int(height)}
                       for p, K, vm in zip(images, Ks.double(), viewmats.double())]}
