"""Camera files people have: COLMAP binary models, nerfstudio / instant-ngp transforms.json and
our cameras.json, each on a small file written here against cameras known in advance; and
fuzzing of the new readers (they return valid cameras or raise a ValueError, never allocate
more than the input justifies)."""
import json
import math
import struct
import tracemalloc

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from volsplat_cl.inference import load_cameras
from volsplat_cl.io import (cameras_json_entries, read_cameras_json, read_colmap_binary,
                            read_colmap_text, read_transforms_json, write_json)
from volsplat_cl.gaussian_math import rotmat_to_quat


def _known_cameras(n=3, seed=0):
    """n random rigid world-to-camera transforms and pinhole Ks (64x48 images)."""
    rng = np.random.default_rng(seed)
    vms, Ks = [], []
    for _ in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        from volsplat_cl.gaussian_math import quat_to_rotmat
        vm = torch.eye(4, dtype=torch.float64)
        vm[:3, :3] = quat_to_rotmat(torch.from_numpy(q))
        vm[:3, 3] = torch.from_numpy(rng.normal(size=3))
        vms.append(vm)
        f = rng.uniform(40, 80)
        Ks.append(torch.tensor([[f, 0, rng.uniform(28, 36)], [0, f * 1.01, rng.uniform(20, 28)],
                                [0, 0, 1]], dtype=torch.float64))
    return torch.stack(Ks), torch.stack(vms)


def _colmap_binary_bytes(Ks, vms, model_id=1, points=2):
    cams = struct.pack("<Q", len(Ks))
    imgs = struct.pack("<Q", len(Ks))
    for i, (K, vm) in enumerate(zip(Ks.tolist(), vms)):
        params = [K[0][0], K[1][1], K[0][2], K[1][2]] if model_id == 1 else \
            [K[0][0], K[0][2], K[1][2]]
        cams += struct.pack("<iiQQ", i + 1, model_id, 64, 48) + struct.pack(f"<{len(params)}d", *params)
        q = rotmat_to_quat(vm[:3, :3]).tolist()
        imgs += struct.pack("<i4d3di", i + 10, *q, *vm[:3, 3].tolist(), i + 1)
        imgs += f"img_{i}.png".encode() + b"\0" + struct.pack("<Q", points)
        imgs += b"".join(struct.pack("<ddq", 1.5 * p, 2.5, -1) for p in range(points))
    return cams, imgs


def test_colmap_binary_reads_what_the_text_model_says(tmp_path):
    Ks, vms = _known_cameras()
    cams, imgs = _colmap_binary_bytes(Ks, vms)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "cameras.bin").write_bytes(cams)
    (tmp_path / "bin" / "images.bin").write_bytes(imgs)
    got = load_cameras(str(tmp_path / "bin"))
    assert [c["image"] for c in got] == ["img_0.png", "img_1.png", "img_2.png"]
    for c, K, vm in zip(got, Ks, vms):
        torch.testing.assert_close(c["viewmat"].double(), vm, atol=1e-6, rtol=0)
        torch.testing.assert_close(c["K"].double(), K, atol=1e-4, rtol=0)
        assert (c["width"], c["height"]) == (64, 48)
    # the same model as text gives the same cameras
    (tmp_path / "txt").mkdir()
    (tmp_path / "txt" / "cameras.txt").write_text("".join(
        f"{i + 1} PINHOLE 64 48 {K[0, 0]:.17g} {K[1, 1]:.17g} {K[0, 2]:.17g} {K[1, 2]:.17g}\n"
        for i, K in enumerate(Ks)))
    (tmp_path / "txt" / "images.txt").write_text("".join(
        " ".join([str(i + 10)] + [f"{v:.17g}" for v in rotmat_to_quat(vm[:3, :3]).tolist()]
                 + [f"{v:.17g}" for v in vm[:3, 3].tolist()] + [str(i + 1), f"img_{i}.png"])
        + "\n1.5 2.5 -1\n" for i, vm in enumerate(vms)))
    for a, b in zip(got, read_colmap_text(str(tmp_path / "txt"))):
        assert a["image"] == b["image"]
        torch.testing.assert_close(a["viewmat"], b["viewmat"])
        torch.testing.assert_close(a["K"], b["K"])


def test_colmap_binary_errors(tmp_path):
    Ks, vms = _known_cameras(2)
    cams, imgs = _colmap_binary_bytes(Ks, vms)
    (tmp_path / "cameras.bin").write_bytes(cams)
    with pytest.raises(FileNotFoundError, match="lacks images.bin"):
        read_colmap_binary(str(tmp_path))
    (tmp_path / "images.bin").write_bytes(imgs[:-5])
    with pytest.raises(ValueError, match="truncated"):
        read_colmap_binary(str(tmp_path))
    fisheye, _ = _colmap_binary_bytes(Ks, vms, model_id=1)
    fisheye = fisheye[:12] + struct.pack("<i", 5) + fisheye[16:]
    (tmp_path / "cameras.bin").write_bytes(fisheye)
    (tmp_path / "images.bin").write_bytes(imgs)
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not supported"):
        read_colmap_binary(str(tmp_path))


def _opengl_project(c2w_gl, fx, fy, cx, cy, X):
    """Pixels of world points in a camera given as nerfstudio does (camera-to-world, the
    camera looks down -z with y up); written from that convention, not from the reader."""
    cam = (X - c2w_gl[:3, 3]) @ c2w_gl[:3, :3]  # world -> camera (R^T (X - c))
    x, y, z = cam.T
    return np.stack([cx + fx * x / -z, cy - fy * y / -z], 1)


def test_transforms_json_opengl_to_opencv(tmp_path):
    Ks, vms = _known_cameras()
    flip = np.diag([1.0, -1, -1, 1])
    frames = []
    for i, (K, vm) in enumerate(zip(Ks.numpy(), vms.numpy())):
        c2w_gl = np.linalg.inv(vm) @ flip
        frames.append({"file_path": f"images/frame_{i:05d}.png", "transform_matrix": c2w_gl.tolist(),
                       "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]})
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({"w": 64, "h": 48, "camera_model": "OPENCV", "k1": 0.0,
                                "frames": frames}))
    got = load_cameras(str(path))
    rng = np.random.default_rng(3)
    for c, fr in zip(got, frames):
        assert c["image"] == fr["file_path"] and (c["width"], c["height"]) == (64, 48)
        c2w_gl = np.array(fr["transform_matrix"])
        # points in front of the camera: 2 m down its -z axis, spread sideways
        X = c2w_gl[:3, 3] + (np.c_[rng.normal(size=(20, 2)), -2 * np.ones(20)]) @ c2w_gl[:3, :3].T
        want = _opengl_project(c2w_gl, fr["fl_x"], fr["fl_y"], fr["cx"], fr["cy"], X)
        cam = X @ c["viewmat"][:3, :3].double().numpy().T + c["viewmat"][:3, 3].double().numpy()
        assert (cam[:, 2] > 0).all()
        uv = (cam @ c["K"].double().numpy().T)
        np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], want, atol=1e-3)


def test_transforms_json_instant_ngp_angle_and_defaults(tmp_path):
    c2w = np.eye(4)
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({"camera_angle_x": math.radians(90), "w": 100, "h": 50,
                                "frames": [{"file_path": "./train/r_0", "transform_matrix": c2w.tolist()}]}))
    (c,) = read_transforms_json(str(path))
    torch.testing.assert_close(c["K"], torch.tensor([[50.0, 0, 50], [0, 50, 25], [0, 0, 1]]))
    # OpenGL identity pose: the OpenCV camera is flipped about x (y and z negated)
    torch.testing.assert_close(c["viewmat"], torch.diag(torch.tensor([1.0, -1, -1, 1])))
    for bad, match in (({"frames": []}, "at least one frame"),
                       ({"w": 10, "h": 10, "frames": [{"file_path": "a", "transform_matrix": [[1]]}]},
                        "needs 'fl_x'"),
                       ({"w": 10, "h": 10, "fl_x": 5, "frames": [{"file_path": "a",
                                                                 "transform_matrix": [[1]]}]},
                        "rigid 4x4"),
                       ({"fl_x": 5, "frames": [{"file_path": "a", "transform_matrix": c2w.tolist()}]},
                        "'w' and 'h'"),
                       ({"w": 10, "h": 10, "fl_x": 5, "camera_model": "OPENCV_FISHEYE",
                         "frames": [{"file_path": "a", "transform_matrix": c2w.tolist()}]},
                        "not supported")):
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=match):
            read_transforms_json(str(path))


def test_cameras_json_written_by_pose_estimation_reads_back(tmp_path):
    Ks, vms = _known_cameras()
    path = tmp_path / "cameras.json"
    write_json(str(path), cameras_json_entries([f"/x/img_{i}.png" for i in range(3)], Ks, vms, 64, 48))
    got = load_cameras(str(path))
    assert [c["image"] for c in got] == ["img_0.png", "img_1.png", "img_2.png"]
    for c, K, vm in zip(got, Ks, vms):
        torch.testing.assert_close(c["viewmat"], vm.float())
        torch.testing.assert_close(c["K"], K.float())
        assert (c["width"], c["height"]) == (64, 48)
    assert read_cameras_json(str(path))[0]["image"] == "img_0.png"


# ------------------------------------------------------------------------------ fuzzing

def _valid_entries(entries):
    for c in entries:
        assert c["K"].shape == (3, 3) and c["viewmat"].shape == (4, 4)
        assert bool(torch.isfinite(c["K"]).all()) and bool(torch.isfinite(c["viewmat"]).all())
        assert c["width"] >= 1 and c["height"] >= 1 and isinstance(c["image"], str)


def _peak_bytes(fn):
    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


_BINARY = _colmap_binary_bytes(*_known_cameras(2))


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["cameras", "images"]), cut=st.integers(0, 400),
       edits=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), max_size=6),
       huge=st.booleans())
def test_fuzz_colmap_binary(tmp_path, which, cut, edits, huge):
    """Truncated and byte-edited models (and counts set to 2^63): cameras or a ValueError,
    with a peak allocation bounded by the file sizes (plus a constant)."""
    cams, imgs = (bytearray(b) for b in _BINARY)
    target = cams if which == "cameras" else imgs
    for pos, value in edits:
        if pos < len(target):
            target[pos] = value
    if huge:
        target[0:8] = struct.pack("<Q", 2 ** 63)
    del target[min(cut, len(target)) if cut < len(target) else len(target):]
    (tmp_path / "cameras.bin").write_bytes(bytes(cams))
    (tmp_path / "images.bin").write_bytes(bytes(imgs))

    def run():
        try:
            _valid_entries(read_colmap_binary(str(tmp_path)))
        except ValueError:
            pass

    assert _peak_bytes(run) < 256 * 1024 + 50 * (len(cams) + len(imgs))


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6) | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=5),
    max_leaves=30)
_frame = st.fixed_dictionaries({}, optional={
    "file_path": st.text(max_size=8) | _json_values,
    "transform_matrix": st.just(np.eye(4).tolist()) | st.lists(st.lists(st.floats(), min_size=4,
                                                                            max_size=4), max_size=5)
    | _json_values,
    "fl_x": st.floats() | _json_values, "w": st.integers(-5, 2 ** 40) | _json_values})


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(top=st.fixed_dictionaries({}, optional={
    "w": st.integers(-5, 2 ** 40) | _json_values, "h": st.integers(-5, 2 ** 40) | _json_values,
    "fl_x": st.floats() | _json_values, "camera_angle_x": st.floats() | _json_values,
    "cx": _json_values, "camera_model": st.sampled_from(["OPENCV", "FISHEYE"]) | _json_values,
    "frames": st.lists(_frame, max_size=4) | _json_values}))
def test_fuzz_transforms_json(tmp_path, top):
    """Random transforms.json documents: cameras or a ValueError, never another exception,
    with a peak allocation bounded by the file size (plus a constant)."""
    path = tmp_path / "transforms.json"
    text = json.dumps(top)
    path.write_text(text)

    def run():
        try:
            _valid_entries(read_transforms_json(str(path)))
        except ValueError:
            pass

    assert _peak_bytes(run) < 256 * 1024 + 200 * len(text)
