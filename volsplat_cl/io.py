"""Images, videos and camera files. Every writer goes through a temp file and a rename, so a
reader never sees a half-written file."""
from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import struct
import tempfile
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .gaussian_math import quat_to_rotmat, rotmat_to_quat


def cache_dir() -> pathlib.Path:
    """``$VOLSPLAT_CACHE`` if set, else ``$XDG_CACHE_HOME/volsplat-cl`` (default ~/.cache/volsplat-cl)."""
    env = os.environ.get("VOLSPLAT_CACHE")
    if env:
        return pathlib.Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(xdg) / "volsplat-cl"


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


# Decoded pixels an image file may claim: at most 2^27 (e.g. 16384 x 8192), and no more than
# ~1100 per byte of file beyond the first 2^20 (deflate expands at most ~1032:1, so a PNG that
# claims more cannot hold it; a JPEG, coding an 8x8 block in a few bits at best, holds less).
MAX_IMAGE_PIXELS = 1 << 27
_PIXELS_PER_BYTE = 1100
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _image_header_size(buf: bytes) -> Optional[Tuple[str, int, int]]:
    """(format, height, width) from a PNG's IHDR or a JPEG's start-of-frame, read without
    decoding; None when ``buf`` is neither."""
    if buf[:8] == b"\x89PNG\r\n\x1a\n" and buf[12:16] == b"IHDR" and len(buf) >= 24:
        width, height = struct.unpack(">II", buf[16:24])
        return "PNG", height, width
    if buf[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(buf):
        if buf[pos] != 0xFF:
            return None
        marker = buf[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            pos += 2
            continue
        length = struct.unpack(">H", buf[pos + 2:pos + 4])[0]
        if marker in _JPEG_SOF:
            if pos + 9 > len(buf):
                return None
            height, width = struct.unpack(">HH", buf[pos + 5:pos + 9])
            return "JPEG", height, width
        if marker == 0xDA or length < 2:  # image data before any frame header
            return None
        pos += 2 + length
    return None


def decode_image_bytes(buf: np.ndarray, where: str, flags: Optional[int] = None) -> np.ndarray:
    """A PNG or JPEG held in the uint8 array ``buf`` -> OpenCV's decoded array (``flags``:
    cv2.IMREAD_*, default IMREAD_UNCHANGED). Other formats, and headers claiming more pixels
    than :data:`MAX_IMAGE_PIXELS` or than the file could hold, are refused before decoding; a
    ValueError names ``where``."""
    import cv2

    header = _image_header_size(buf[:1 << 16].tobytes())
    if header is None:
        raise ValueError(f"{where} could not be decoded: not a PNG or JPEG ({buf.size} bytes)")
    fmt, h, w = header
    budget = min(MAX_IMAGE_PIXELS, _PIXELS_PER_BYTE * buf.size + (1 << 20))
    if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE) or h * w > budget:
        raise ValueError(f"{where} could not be decoded: its {fmt} header claims {w}x{h} "
                         f"pixels, more than {buf.size} bytes can hold or sides outside "
                         f"[1, {MAX_IMAGE_SIDE}]")
    arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED if flags is None else flags)
    if arr is None or arr.shape[:2] != (h, w):
        raise ValueError(f"{where} could not be decoded: a damaged {fmt} ({buf.size} bytes)")
    return arr


def read_image(path: str) -> torch.Tensor:
    """A PNG or JPEG file -> [3, H, W] float32 in [0, 1]; a clear error for a missing or
    unreadable file (see :func:`decode_image_bytes`)."""
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"image {path} does not exist")
    arr = decode_image_bytes(np.fromfile(path, dtype=np.uint8), f"image {path}", cv2.IMREAD_COLOR)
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


# Image sides a camera file may claim (renders allocate H x W); 32768 is beyond any camera.
MAX_IMAGE_SIDE = 1 << 15


def _read_text(path: str, what: str) -> str:
    try:
        return pathlib.Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: {what} is not UTF-8 text (byte {exc.start})") from None


def read_json(path, what: str = "JSON file"):
    """The JSON document at ``path``; a one-line FileNotFoundError or ValueError naming it (and
    ``what`` it should be) for a missing file, bytes that are not UTF-8, bad or too deeply
    nested JSON."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        return json.loads(_read_text(path, what))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply") from None


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _matrix(value, rows: int, cols: int) -> Optional[torch.Tensor]:
    """A rows x cols list of finite numbers as a float32 tensor, else None."""
    if not (isinstance(value, list) and len(value) == rows
            and all(isinstance(r, list) and len(r) == cols and all(map(_is_number, r))
                    for r in value)):
        return None
    return torch.tensor(value, dtype=torch.float64).float()


def check_camera(K: torch.Tensor, viewmat: torch.Tensor) -> Optional[str]:
    """Why (K, viewmat) is not a pinhole camera with a rigid world-to-camera pose, or None."""
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0) or K[2].tolist() != [0.0, 0.0, 1.0]:
        return "K must have positive fx, fy and last row 0 0 1"
    rot = viewmat[:3, :3].double()
    if viewmat[3].tolist() != [0.0, 0.0, 0.0, 1.0] or not torch.allclose(
            rot @ rot.T, torch.eye(3, dtype=torch.float64), atol=1e-3):
        return "viewmat must be rigid (a rotation and a translation, last row 0 0 0 1)"
    return None


def read_cameras_json(path: str) -> List[Dict[str, object]]:
    """cameras.json: ``[{"image": name, "K": 3x3 pixels, "viewmat": 4x4 world-to-camera}, ...]``
    (OpenCV axes) or ``{"frames": [...]}``; each entry becomes {"image", "K", "viewmat"} plus
    "width" and "height" (pixels) where the entry gives them. Anything else (non-finite
    numbers, a non-rigid viewmat, sides beyond :data:`MAX_IMAGE_SIDE`) is a ValueError naming
    the file and the camera."""
    data = read_json(path, "cameras file")
    frames = data.get("frames") if isinstance(data, dict) else data
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: expected a non-empty list of cameras (or {{'frames': [...]}})")
    out = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or "K" not in fr or "viewmat" not in fr:
            raise ValueError(f"{path}: camera #{i} needs 'K' (3x3) and 'viewmat' (4x4)")
        K, vm = _matrix(fr["K"], 3, 3), _matrix(fr["viewmat"], 4, 4)
        if K is None or vm is None:
            raise ValueError(f"{path}: camera #{i}: K must be 3x3 and viewmat 4x4 lists of "
                             "finite numbers")
        why = check_camera(K, vm)
        if why:
            raise ValueError(f"{path}: camera #{i}: {why}")
        size = {}
        for key in ("width", "height"):
            if key in fr:
                v = fr[key]
                if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= MAX_IMAGE_SIDE:
                    raise ValueError(f"{path}: camera #{i}: {key} must be a positive integer "
                                     f"(at most {MAX_IMAGE_SIDE}), got {str(v)[:20]}")
                size[key] = v
        image = fr.get("image")
        if image is not None and not isinstance(image, str):
            raise ValueError(f"{path}: camera #{i}: image must be a file name")
        out.append({"image": image, "K": K, "viewmat": vm, **size})
    return out


def _qvec_to_rotmat(q: Sequence[float]) -> torch.Tensor:
    return quat_to_rotmat(torch.tensor(q, dtype=torch.float64)).float()


# COLMAP camera models read, with their parameter counts (distortion is ignored).
_COLMAP_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5,
                  "OPENCV": 8, "FULL_OPENCV": 12}


def _colmap_numbers(tokens: Sequence[str], where: str) -> List[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        values = [math.nan]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: expected finite numbers, got {' '.join(tokens)[:60]!r}")
    return values


def _colmap_int(token: str, where: str, low: int = 0, high: int = 1 << 62) -> int:
    if not token.isascii() or not token.isdigit() or not low <= int(token) <= high:
        raise ValueError(f"{where}: expected an integer in [{low}, {high}], got {token[:20]!r}")
    return int(token)


def colmap_intrinsics(model: str, params: Sequence[float], where: str) -> torch.Tensor:
    """K [3,3] of a COLMAP camera model's parameters (distortion ignored; focal lengths and
    principal point kept), for the text and the binary model readers."""
    if model not in _COLMAP_MODELS:
        raise ValueError(f"{where}: camera model {model[:30]} is not supported "
                         f"(supported: {', '.join(sorted(_COLMAP_MODELS))})")
    if len(params) != _COLMAP_MODELS[model]:
        raise ValueError(f"{where}: {model} has {_COLMAP_MODELS[model]} parameters, got "
                         f"{len(params)}")
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    else:
        fx, fy, cx, cy = params[:4]
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise ValueError(f"{where}: camera parameters must be finite")
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{where}: focal lengths must be > 0, got {fx} and {fy}")
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32)


def read_colmap_text(model_dir: str) -> List[Dict[str, object]]:
    """A COLMAP text model (cameras.txt + images.txt) as {"image", "K", "viewmat", "width",
    "height"} entries.

    COLMAP's camera frame is OpenCV's (x right, y down, z forward) and its pose is
    world-to-camera, so R, t map directly; pixel coordinates put the first pixel's centre at
    (0.5, 0.5), as docs/design.md does. Models PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL/RADIAL/OPENCV
    (distortion ignored, with the principal point and focal lengths kept). A malformed line is
    a ValueError naming the file and the line."""
    cams_path = os.path.join(model_dir, "cameras.txt")
    imgs_path = os.path.join(model_dir, "images.txt")
    for p in (cams_path, imgs_path):
        if not os.path.isfile(p):
            raise FileNotFoundError(f"COLMAP model {model_dir} lacks {os.path.basename(p)}")
    cameras = {}
    for n, line in enumerate(_read_text(cams_path, "cameras.txt").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        where = f"{cams_path} line {n}"
        parts = line.split()
        if len(parts) < 4 or parts[1] not in _COLMAP_MODELS:
            raise ValueError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS with MODEL "
                             f"one of {sorted(_COLMAP_MODELS)}, got {line[:60]!r}")
        model = parts[1]
        cam_id = _colmap_int(parts[0], where)
        width = _colmap_int(parts[2], where, 1, MAX_IMAGE_SIDE)
        height = _colmap_int(parts[3], where, 1, MAX_IMAGE_SIDE)
        params = _colmap_numbers(parts[4:], where)
        if cam_id in cameras:
            raise ValueError(f"{where}: camera {cam_id} is defined twice")
        cameras[cam_id] = (colmap_intrinsics(model, params, where), width, height)
    out = []
    lines = [(n, ln) for n, ln in enumerate(_read_text(imgs_path, "images.txt").splitlines(), 1)
             if not ln.startswith("#")]
    # images.txt alternates a pose line and a 2D-points line (possibly empty)
    i = 0
    while i < len(lines):
        n, line = lines[i]
        if not line.strip():
            i += 1
            continue
        where = f"{imgs_path} line {n}"
        parts = line.split()
        if len(parts) < 10:
            raise ValueError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                             f"got {line[:60]!r}")
        q = _colmap_numbers(parts[1:5], where)
        t = torch.tensor(_colmap_numbers(parts[5:8], where))
        cam_id, name = _colmap_int(parts[8], where), " ".join(parts[9:])
        if cam_id not in cameras:
            raise ValueError(f"{where}: image {name} names unknown camera {cam_id}")
        if math.hypot(*q) < 1e-6:
            raise ValueError(f"{where}: image {name} has a zero quaternion")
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
