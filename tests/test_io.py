"""Camera files, images and video writing."""
import json

import pytest
import torch

from volsplat_cl.io import (interpolate_cameras, read_cameras_json, read_colmap_text, read_image,
                            save_image, save_video)
from volsplat_cl.gaussian_math import quat_to_rotmat


def test_cameras_json(tmp_path):
    cams = [{"image": "a.png", "K": [[50, 0, 16], [0, 50, 16], [0, 0, 1]],
             "viewmat": torch.eye(4).tolist()}]
    (tmp_path / "c.json").write_text(json.dumps({"frames": cams}))
    out = read_cameras_json(str(tmp_path / "c.json"))
    assert out[0]["image"] == "a.png" and out[0]["K"][0, 0] == 50
    assert "width" not in out[0]
    (tmp_path / "sized.json").write_text(json.dumps([dict(cams[0], width=32, height=24)]))
    assert read_cameras_json(str(tmp_path / "sized.json"))[0]["height"] == 24
    (tmp_path / "badsize.json").write_text(json.dumps([dict(cams[0], width=-3)]))
    with pytest.raises(ValueError, match="width must be a positive integer"):
        read_cameras_json(str(tmp_path / "badsize.json"))
    (tmp_path / "bad.json").write_text(json.dumps([{"K": [[1, 0], [0, 1]], "viewmat": cams[0]["viewmat"]}]))
    with pytest.raises(ValueError, match="3x3"):
        read_cameras_json(str(tmp_path / "bad.json"))
    with pytest.raises(FileNotFoundError):
        read_cameras_json(str(tmp_path / "missing.json"))


def test_colmap_text(tmp_path):
    q = torch.nn.functional.normalize(torch.tensor([0.9, 0.1, -0.2, 0.3]), dim=0)
    (tmp_path / "cameras.txt").write_text("# c\n1 PINHOLE 64 48 60 61 32 24\n")
    (tmp_path / "images.txt").write_text(
        "# i\n1 {} {} {} {} 0.1 0.2 0.3 1 img0.png\n\n".format(*q.tolist()))
    out = read_colmap_text(str(tmp_path))
    assert out[0]["image"] == "img0.png"
    assert (out[0]["width"], out[0]["height"]) == (64, 48)
    torch.testing.assert_close(out[0]["K"], torch.tensor([[60.0, 0, 32], [0, 61, 24], [0, 0, 1]]))
    torch.testing.assert_close(out[0]["viewmat"][:3, :3], quat_to_rotmat(q), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[0]["viewmat"][:3, 3], torch.tensor([0.1, 0.2, 0.3]))


def test_image_round_trip_and_video(tmp_path):
    img = torch.rand(3, 20, 30)
    save_image(str(tmp_path / "x.png"), img)
    back = read_image(str(tmp_path / "x.png"))
    assert back.shape == (3, 20, 30)
    assert float((back - img).abs().max()) <= 0.5 / 255 + 1e-6
    (tmp_path / "broken.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="broken.png"):
        read_image(str(tmp_path / "broken.png"))
    save_video(str(tmp_path / "v.mp4"), [torch.rand(32, 32, 3) for _ in range(5)], fps=5)
    assert (tmp_path / "v.mp4").stat().st_size > 0
    assert not list(tmp_path.glob(".tmp-*"))


def test_interpolated_path_passes_through_cameras():
    vm = torch.eye(4).repeat(2, 1, 1)
    vm[1, :3, :3] = quat_to_rotmat(torch.nn.functional.normalize(torch.tensor([1.0, 0, 0.2, 0]), dim=0))
    vm[1, 0, 3] = -1.0
    path = interpolate_cameras(vm, 5)
    torch.testing.assert_close(path[0], vm[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(path[-1], vm[1], atol=1e-5, rtol=0)
    assert bool((torch.linalg.det(path[:, :3, :3]) > 0.999).all())
