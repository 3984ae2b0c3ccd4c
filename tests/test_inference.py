"""The inference commands (demo, reconstruct, render, eval), the PLY export of seed18
covariances, and the shipped checkpoint.

Most cases run a freshly initialised cpu-small checkpoint written to a temp directory, so they
test the commands, not the quality of training; ``test_shipped_checkpoint_*`` test the shipped
one."""
import json
import os

import pytest
import torch

from volsplat_cl.checkpoint import CheckpointError
from volsplat_cl.cli import main
from volsplat_cl.data import packaged_test_split
from volsplat_cl.inference import (fly_through_cameras, load_model, load_posed_images,
                                   metrics_markdown, resize_views, shipped_checkpoint)
from volsplat_cl.io import read_image, save_image
from volsplat_cl.model.gaussians import Gaussians
from volsplat_cl.model.volsplat import VolSplat, VolSplatConfig, render
from volsplat_cl.runtime import use_backend

from conftest import load_tool, requires_opencl


@pytest.fixture(scope="module")
def fresh_checkpoint(tmp_path_factory):
    """A cpu-small seed18 model at initialisation, saved as `volsplat-cl train` would (model
    and configs; near/far and image size of the packaged split)."""
    import dataclasses

    torch.manual_seed(0)
    model = VolSplat(VolSplatConfig.preset("cpu-small", "seed18"))
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    torch.save({"model": model.state_dict(), "model_config": dataclasses.asdict(model.config),
                "train_config": {"near": 0.5, "far": 10.0, "image_size": [32, 32]},
                "step": 0}, path)
    return str(path)


def _scene_views(frames=(0, 8, 16), size=32):
    """Images and cameras of the first packaged scene, resized to ``size``."""
    from volsplat_cl.data import DatasetConfig
    from volsplat_cl.data.dataset import ChunkCache, make_example
    from volsplat_cl.data.re10k import read_index

    root = packaged_test_split()
    key, path = sorted(read_index(root).items())[0]
    raw = ChunkCache(1).scene(path, key)
    cfg = DatasetConfig(root=root, image_size=(size, size), with_depth=False, near=0.5, far=10.0)
    idx = torch.tensor(frames)
    ex = make_example(raw, path, cfg, idx, idx[:1], 0)
    return ex["context"]


def _write_posed_images(tmp_path, frames=(0, 8, 16), size=32, named=True):
    views = _scene_views(frames, size)
    paths, cams = [], []
    for i in range(len(frames)):
        p = tmp_path / f"img_{i}.png"
        save_image(str(p), views["images"][i])
        paths.append(str(p))
        cam = {"K": views["Ks"][i].tolist(), "viewmat": views["viewmats"][i].tolist(),
               "width": size, "height": size}
        if named:
            cam["image"] = p.name
        cams.append(cam)
    cam_path = tmp_path / "cameras.json"
    cam_path.write_text(json.dumps({"frames": cams}))
    return paths, str(cam_path), views


# ------------------------------------------------------------------------------ PLY

@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_seed18_covariances_export_and_render_the_same(tmp_path, backend):
    """seed18 Gaussians carry full covariances; the PLY stores them as scale + rotation by
    eigen-decomposition. Rendering the loaded file must give the image of the original. fp32
    eigenvectors of near-degenerate covariances lose ~1e-6 relative, and the PLY stores
    logit(opacity) and log(scale) in fp32; images agree to 2e-4 (measured ~2e-5)."""
    plyfile = pytest.importorskip("plyfile")
    torch.manual_seed(3)
    n = 400
    a = torch.randn(n, 3, 3) * 0.05
    covars = a @ a.transpose(1, 2) + 1e-4 * torch.eye(3)
    g = Gaussians(means=torch.randn(n, 3) * 0.5 + torch.tensor([0.0, 0.0, 3.0]),
                  opacities=torch.rand(n) * 0.9 + 0.05, sh=torch.randn(n, 9, 3) * 0.3,
                  batch_index=torch.zeros(n, dtype=torch.int64), covars=covars)
    path = tmp_path / "scene.ply"
    g.save_ply(str(path))
    ply = plyfile.PlyData.read(str(path))
    assert ply["vertex"].count == n
    assert all(p.val_dtype in ("f4", "float32", "float") for p in ply["vertex"].properties)
    back = Gaussians.load_ply(str(path))
    torch.testing.assert_close(back.covariances(), covars, rtol=1e-4, atol=1e-6)
    vm = torch.eye(4)[None]
    K = torch.tensor([[[40.0, 0, 24], [0, 40, 24], [0, 0, 1]]])
    with use_backend(backend):
        ref, _ = render(g, vm[None], K[None], 48, 48)
        out, _ = render(back, vm[None], K[None], 48, 48)
    assert float(ref.std()) > 0.05  # the scene covers the image
    assert float((out - ref).abs().max()) < 2e-4


def test_render_command_rejects_a_ply_that_is_not_3dgs(tmp_path, capsys):
    plyfile = pytest.importorskip("plyfile")
    import numpy as np

    mesh = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(mesh, "vertex")]).write(str(tmp_path / "m.ply"))
    (tmp_path / "c.json").write_text(json.dumps([{"K": torch.eye(3).tolist(),
                                                  "viewmat": torch.eye(4).tolist()}]))
    rc = main(["render", str(tmp_path / "m.ply"), "--cameras", str(tmp_path / "c.json"),
               "--out", str(tmp_path / "r"), "--size", "16"])
    err = capsys.readouterr().err
    assert rc == 2 and "not a 3DGS PLY" in err and "f_dc_0" in err
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------------------ reconstruct / render

def test_reconstruct_then_render(tmp_path, fresh_checkpoint, capsys):
    paths, cams, views = _write_posed_images(tmp_path)
    ply = tmp_path / "out" / "scene.ply"
    rc = main(["reconstruct", "--images", *paths, "--cameras", cams, "--out", str(ply),
               "--checkpoint", fresh_checkpoint, "--backend", "torch"])
    out = capsys.readouterr().out
    assert rc == 0 and ply.is_file() and "Gaussians" in out and "U-Net" in out
    g = Gaussians.load_ply(str(ply))
    assert 0 < g.num <= 3 * 32 * 32
    assert bool(torch.isfinite(g.means).all())
    # render into the input cameras, with a video along them
    video = tmp_path / "fly.mp4"
    rc = main(["render", str(ply), "--cameras", cams, "--out", str(tmp_path / "renders"),
               "--video", str(video), "--video-frames", "6", "--quiet"])
    assert rc == 0
    pngs = sorted((tmp_path / "renders").glob("*.png"))
    assert [p.name for p in pngs] == ["img_0.png", "img_1.png", "img_2.png"]
    assert read_image(str(pngs[0])).shape == (3, 32, 32)
    assert video.stat().st_size > 0
    assert not list(tmp_path.rglob(".tmp-*"))


def test_cameras_matched_by_order_and_colmap(tmp_path, fresh_checkpoint):
    paths, cams, views = _write_posed_images(tmp_path, named=False)
    images, Ks, viewmats = load_posed_images(paths, cams)
    torch.testing.assert_close(viewmats, views["viewmats"])
    # the same cameras as a COLMAP text model
    from volsplat_cl.gaussian_math import rotmat_to_quat
    colmap = tmp_path / "colmap"
    colmap.mkdir()
    K = views["Ks"][0]
    (colmap / "cameras.txt").write_text(
        f"1 PINHOLE 32 32 {K[0, 0]:.9g} {K[1, 1]:.9g} {K[0, 2]:.9g} {K[1, 2]:.9g}\n")
    lines = []
    for i, vm in enumerate(views["viewmats"]):
        q = rotmat_to_quat(vm[:3, :3].double())
        lines.append(" ".join([str(i + 1)] + [f"{v:.12g}" for v in q.tolist()]
                              + [f"{v:.12g}" for v in vm[:3, 3].tolist()] + ["1", f"img_{i}.png"]))
        lines.append("")
    (colmap / "images.txt").write_text("\n".join(lines) + "\n")
    _, Ks2, viewmats2 = load_posed_images(paths, str(colmap))
    torch.testing.assert_close(viewmats2, views["viewmats"], atol=1e-5, rtol=0)
    torch.testing.assert_close(Ks2, views["Ks"], atol=1e-4, rtol=0)


def test_bad_inputs_give_one_line_errors(tmp_path, fresh_checkpoint, capsys):
    paths, cams, _ = _write_posed_images(tmp_path)
    base = ["reconstruct", "--cameras", cams, "--out", str(tmp_path / "s.ply"),
            "--checkpoint", fresh_checkpoint]

    def error_of(argv):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2, err
        assert "Traceback" not in err
        return err

    assert "does not exist" in error_of(base + ["--images", paths[0], str(tmp_path / "nope.png")])
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "img_1.png").write_bytes(b"\x89PNG garbage")
    assert "could not be decoded" in error_of(base + ["--images", paths[0],
                                                      str(tmp_path / "broken" / "img_1.png")])
    # an image the cameras do not name
    other = tmp_path / "other.png"
    save_image(str(other), torch.rand(3, 32, 32))
    assert "no camera for image" in error_of(base + ["--images", paths[0], str(other)])
    # cameras whose size disagrees with the images
    big = tmp_path / "big"
    big.mkdir()
    for p in paths[:2]:
        save_image(str(big / os.path.basename(p)), torch.rand(3, 40, 40))
    msg = error_of(base + ["--images", *(str(big / os.path.basename(p)) for p in paths[:2])])
    assert "32x32 but the image is 40x40" in msg
    assert "at least 2" in error_of(base + ["--images", paths[0]])
    assert "checkpoint" in error_of(["reconstruct", "--images", *paths, "--cameras", cams,
                                     "--out", str(tmp_path / "s.ply"),
                                     "--checkpoint", str(tmp_path / "none.pt")])
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert "could not be read" in error_of(["reconstruct", "--images", *paths, "--cameras", cams,
                                            "--out", str(tmp_path / "s.ply"),
                                            "--checkpoint", str(tmp_path / "junk.pt")])
    assert not (tmp_path / "s.ply").exists()
    # unnamed cameras matched by order need equal counts
    unnamed = tmp_path / "unnamed.json"
    unnamed.write_text(json.dumps([{"K": torch.eye(3).tolist(), "viewmat": torch.eye(4).tolist()}]))
    with pytest.raises(ValueError, match="1 unnamed cameras for 3 images"):
        load_posed_images(paths, str(unnamed))


def test_resize_views_scales_intrinsics():
    images = torch.rand(2, 3, 64, 48)
    Ks = torch.tensor([[50.0, 0, 24], [0, 52, 32], [0, 0, 1]]).repeat(2, 1, 1)
    out, K2 = resize_views(images, Ks, (32, 24))
    assert out.shape == (2, 3, 32, 24)
    torch.testing.assert_close(K2[0], torch.tensor([[25.0, 0, 12], [0, 26, 16], [0, 0, 1]]))


def test_fly_through_goes_there_and_back():
    views = _scene_views((0, 8, 16))
    path = fly_through_cameras(views["viewmats"], 9)
    assert path.shape == (9, 4, 4)
    torch.testing.assert_close(path[0], views["viewmats"][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(path[4], views["viewmats"][-1], atol=1e-5, rtol=0)
    torch.testing.assert_close(path[-1], path[0], atol=1e-5, rtol=0)


# ------------------------------------------------------------------------------ eval / demo

def test_eval_command_writes_json_and_markdown(tmp_path, fresh_checkpoint, capsys):
    root = packaged_test_split()
    full = json.loads((root / "evaluation_index_ctx2.json").read_text())
    keys = sorted(full)[:2]
    index = tmp_path / "index.json"
    index.write_text(json.dumps({**{k: full[k] for k in keys}, "absent_scene": full[keys[0]]}))
    rc = main(["eval", "--data", str(root), "--index", str(index), "--checkpoint",
               fresh_checkpoint, "--out", str(tmp_path / "ev"), "--quiet", "--lpips-net", "alex"])
    assert rc == 0
    result = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert [r["scene"] for r in result["scenes"]] == keys
    assert result["skipped"][0][0] == "absent_scene"
    for r in result["scenes"]:
        assert 5 < r["psnr"] < 60 and 0 < r["ssim"] <= 1 and r["gaussians"] > 0
        assert r["context_views"] == 2
    assert result["mean"]["psnr"] == pytest.approx(sum(r["psnr"] for r in result["scenes"]) / 2)
    md = (tmp_path / "ev" / "metrics.md").read_text()
    assert "**mean**" in md and keys[0] in md and "PSNR" in md
    # the metrics are those of the images: recompute one scene's PSNR from its render
    from volsplat_cl.data import DatasetConfig, Re10kEvalDataset
    from volsplat_cl.inference import reconstruct, render_views
    from volsplat_cl.metrics import psnr
    loaded = load_model(fresh_checkpoint)
    ex = Re10kEvalDataset(DatasetConfig(root=root, image_size=(32, 32), with_depth=False,
                                        near=0.5, far=10.0), index)[0]
    g = reconstruct(loaded.model, ex["context"]["images"], ex["context"]["Ks"],
                    ex["context"]["viewmats"], 0.5, 10.0)
    pred = render_views(g, ex["target"]["viewmats"], ex["target"]["Ks"], 32, 32)
    expect = float(psnr(pred, ex["target"]["images"].permute(0, 2, 3, 1)).mean())
    assert result["scenes"][0]["psnr"] == pytest.approx(expect, abs=1e-3)
    assert "| **mean** |" in metrics_markdown(result)


def test_eval_missing_index_is_a_clear_error(tmp_path, fresh_checkpoint, capsys):
    rc = main(["eval", "--index", str(tmp_path / "none.json"), "--checkpoint", fresh_checkpoint])
    assert rc == 2 and "--index" in capsys.readouterr().err


def test_model_overrides_change_the_config_not_the_weights():
    # the NCC prior at full resolution at every size (shipped: by input size): a config field
    # the weights do not depend on
    base, over = load_model(), load_model(model_overrides="depth.ncc_stride=1")
    assert base.model.config.depth.ncc_stride == 0 and over.model.config.depth.ncc_stride == 1
    a, b = base.model.state_dict(), over.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(CheckpointError, match="its model_config implies"):
        load_model(model_overrides="depth.num_depths=32")


def test_export_checkpoint_records_inference_overrides(tmp_path):
    from volsplat_cl.train import export_checkpoint

    src = str(shipped_checkpoint())
    export_checkpoint(src, str(tmp_path / "slim.pt"), command="train ...",
                      model_overrides="depth.ncc_stride=1")
    loaded, shipped = load_model(str(tmp_path / "slim.pt")), load_model()
    assert loaded.model.config.depth.ncc_stride == 1
    a, b = loaded.model.state_dict(), shipped.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    card = json.loads((tmp_path / "slim.json").read_text())
    assert card["model_overrides"] == "depth.ncc_stride=1"
    assert card["model_config"]["depth"]["ncc_stride"] == 1
    # an override that changes a weight's shape is refused, and nothing is written
    with pytest.raises(CheckpointError, match="its model_config implies"):
        export_checkpoint(src, str(tmp_path / "bad.pt"), model_overrides="depth.num_depths=32")
    assert not (tmp_path / "bad.pt").exists() and not (tmp_path / "bad.json").exists()


def test_shipped_checkpoint_is_small_and_documented():
    path = shipped_checkpoint()
    assert path.stat().st_size <= 20 * 2 ** 20
    card = path.parent / "README.md"
    assert card.is_file() and "volsplat-cl train" in card.read_text()
    config = json.loads((path.parent / (path.stem + ".json")).read_text())
    assert config["train_config"]["head"] in ("seed18", "sh38")
    loaded = load_model()
    assert loaded.model.config.head.kind == config["train_config"]["head"]
    assert loaded.step == config["train_config"]["steps"]


def test_demo_on_the_shipped_checkpoint(tmp_path, capsys):
    """The README's main command end to end (short video). The shipped checkpoint (128² sh38,
    0.02 voxels, centroid anchors, six stages) scored 20.25 dB on this scene (scene 0, 2 context
    views, 128²) with both backends; the floor leaves 1 dB for other platforms' rounding."""
    rc = main(["demo", "--out", str(tmp_path / "demo"), "--video-frames", "4", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    for key in ("ply", "video"):
        assert os.path.getsize(summary["files"][key]) > 0
    assert len(summary["files"]["targets"]) == 3
    assert summary["gaussians"] > 0
    assert summary["psnr"] > DEMO_PSNR_FLOOR
    for stage in ("backbone", "depth", "lifting", "U-Net", "head", "render targets"):
        assert stage in summary["times_s"] and stage in out
    assert "PSNR" in out and "wrote" in out


DEMO_PSNR_FLOOR = 19.2


def test_export_checkpoint_keeps_what_inference_needs(tmp_path):
    from volsplat_cl.train import (TrainConfig, build_model, export_checkpoint, make_optimizer,
                                   save_checkpoint)

    cfg = TrainConfig(data="unused", image_size=(32, 32), steps=10, near=0.7, far=8.0)
    model = build_model(cfg)
    opt, sched = make_optimizer(cfg, model)
    sum(p.square().sum() for p in model.parameters()).backward()
    opt.step()  # the optimizer now holds two moments per parameter
    save_checkpoint(str(tmp_path / "train.pt"), model, opt, sched, 7, cfg)
    record = export_checkpoint(str(tmp_path / "train.pt"), str(tmp_path / "slim.pt"),
                               command="volsplat-cl train --steps 10")
    assert (tmp_path / "slim.pt").stat().st_size < 0.5 * (tmp_path / "train.pt").stat().st_size
    assert (record["step"], record["model_overrides"]) == (7, "")
    loaded = load_model(str(tmp_path / "slim.pt"))
    assert (loaded.step, loaded.near, loaded.far, loaded.image_size) == (7, 0.7, 8.0, (32, 32))
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.model.state_dict()[k], v, rtol=0, atol=0)
    card = json.loads((tmp_path / "slim.json").read_text())
    assert card["command"] == "volsplat-cl train --steps 10"
    assert card["parameters"] == sum(v.numel() for v in model.state_dict().values())
    with pytest.raises(ValueError, match="not a volsplat-cl training checkpoint"):
        torch.save({"model": {}}, tmp_path / "other.pt")
        export_checkpoint(str(tmp_path / "other.pt"), str(tmp_path / "x.pt"))


def test_depth_metrics_median_ratio_is_the_scale_bias():
    """median(pred / gt) over the valid pixels: 1.5 where most pixels are 1.5 x too far, not
    moved by a few wild ones (which AbsRel is), blind to unknown truth and bad predictions."""
    from volsplat_cl.metrics import depth_metrics
    gt = torch.linspace(0.5, 8.0, 100, dtype=torch.float64).view(10, 10)
    pred = 1.5 * gt
    pred[0, :3] = 10 * gt[0, :3]            # three wild pixels
    pred[1, 0], pred[1, 1] = float("nan"), -1.0  # never valid
    gt2 = gt.clone()
    gt2[2, :] = 0                           # unknown truth
    m = depth_metrics(pred, gt2)
    assert m["median_ratio"] == pytest.approx(1.5, rel=1e-12)
    assert m["valid_pixels"] == 100 - 2 - 10
    assert m["abs_rel"] == pytest.approx((85 * 0.5 + 3 * 9.0) / 88, rel=1e-9)


def _plane_of_gaussians(z: float, half_width: float, step: float) -> "Gaussians":
    """Small opaque isotropic Gaussians on a grid over the plane z = ``z``."""
    from volsplat_cl.model.gaussians import Gaussians
    ticks = torch.arange(-half_width, half_width + 1e-6, step)
    xs, ys = torch.meshgrid(ticks, ticks, indexing="ij")
    means = torch.stack([xs.flatten(), ys.flatten(), torch.full((xs.numel(),), z)], 1)
    n = means.shape[0]
    return Gaussians(means=means, opacities=torch.full((n,), 0.99), sh=torch.zeros(n, 1, 3),
                     batch_index=torch.zeros(n, dtype=torch.int64),
                     scales=torch.full((n, 3), step),
                     quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1))


@pytest.mark.parametrize("backend", ["torch", pytest.param("opencl", marks=requires_opencl)])
def test_context_depth_metrics_measure_the_rendered_gaussians(backend):
    """The "rendered" depth is the Gaussians' own: a plane of them at 2.2 m seen by cameras
    whose true depth is 2 m everywhere reads 1.1x too far, whatever the depth maps say, and
    the depth maps' metrics are those of the maps."""
    from volsplat_cl.inference import context_depth_metrics
    g = _plane_of_gaussians(2.2, 3.0, 0.04)
    K = torch.tensor([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]])
    viewmats = torch.eye(4).repeat(2, 1, 1)
    viewmats[1, 0, 3] = 0.1                  # the second camera 0.1 m to the side
    context = {"images": torch.zeros(2, 3, 16, 16), "Ks": K.repeat(2, 1, 1),
               "viewmats": viewmats, "depths": torch.full((2, 16, 16), 2.0)}
    aux = {"depth": torch.full((1, 2, 16, 16), 1.8)}
    m = context_depth_metrics(g, aux, context, backend)
    assert m["depth"]["median_ratio"] == pytest.approx(0.9, rel=1e-6)
    # the blend is of Gaussians at exactly 2.2 m in depth: the expected depth is 2.2 up to
    # fp32 rounding wherever the plane covers the pixel, which it does everywhere
    assert m["rendered"]["median_ratio"] == pytest.approx(1.1, rel=1e-5)
    assert m["rendered"]["abs_rel"] == pytest.approx(0.1, rel=1e-4)
    del context["depths"]
    assert context_depth_metrics(g, aux, context, backend) is None


def test_depth_by_room_tool(tmp_path, fresh_checkpoint, capsys):
    """tools/depth_by_room.py: the camera span is the widest pair of centres, the rooms split
    at --span with their means, medians and the share too far, each room's row holds the depth
    metrics of that room's reconstruction, and bad arguments stop with status 2."""
    from volsplat_cl.data import DatasetConfig, Re10kEvalDataset
    from volsplat_cl.model.geometry import camera_span
    tool = load_tool("depth_by_room")
    centres = torch.tensor([[0.0, 0, 0], [0.375, 0, 0], [0.0, 0.5, 0]])  # exact in fp32
    viewmats = torch.eye(4).repeat(3, 1, 1)
    viewmats[:, :3, 3] = -centres           # identity rotation: the centre is -t
    assert float(camera_span(viewmats)) == pytest.approx(0.625, rel=1e-7)
    batched = camera_span(torch.stack([viewmats, viewmats[[0, 1, 0]]]))  # [2]: 0.625, 0.375
    assert batched.tolist() == pytest.approx([0.625, 0.375], rel=1e-7)

    rows = [{"camera_span": s, "depth": {"abs_rel": a, "median_ratio": r},
             "rendered": {"abs_rel": 2 * a, "median_ratio": 1.0}}
            for s, a, r in ((0.1, 0.4, 1.5), (0.5, 0.2, 0.9), (1.0, 0.1, 1.1), (2.0, 0.05, 1.0))]
    s = tool.summarize(rows, 0.6, "depth")
    assert s["narrow"] == pytest.approx({"rooms": 2, "mean_abs_rel": 0.3, "median_abs_rel": 0.3,
                                         "median_ratio": 1.2})
    assert s["wide"]["rooms"] == 2 and s["wide"]["mean_abs_rel"] == pytest.approx(0.075)
    assert s["all"]["rooms"] == 4 and s["share_too_far"] == 0.5  # 1.0 is not too far
    assert tool.summarize(rows, 0.05, "depth")["narrow"] == {"rooms": 0}
    rendered = tool.summarize(rows, 0.6, "rendered")
    assert rendered["narrow"]["mean_abs_rel"] == pytest.approx(0.6)
    assert rendered["share_too_far"] == 0

    out = tmp_path / "rooms"
    assert tool.main(["--checkpoint", fresh_checkpoint, "--contexts", "2", "--scenes", "2",
                      "--backend", "torch", "--out", str(out)]) == 0
    rec = json.loads((out / "depth_by_room.json").read_text())
    ds = Re10kEvalDataset(DatasetConfig(root=str(packaged_test_split()), image_size=(32, 32)),
                          str(packaged_test_split() / "evaluation_index_ctx2.json"))
    assert [r["scene"] for r in rec["rooms"]] == [ds[0]["scene"], ds[1]["scene"]]
    for r, i in zip(rec["rooms"], range(2)):
        assert r["camera_span"] == pytest.approx(float(camera_span(ds[i]["context"]["viewmats"])))
        for source in ("depth", "rendered"):
            assert r[source]["abs_rel"] > 0 and r[source]["median_ratio"] > 0
    assert rec["summary"]["depth"]["all"]["rooms"] == 2
    assert rec["summary"]["rendered"]["all"]["rooms"] == 2
    assert "median pred / true" in (out / "depth_by_room.md").read_text()
    capsys.readouterr()
    for bad, word in ((["--span", "0"], "--span"), (["--contexts", "5"], "--contexts"),
                      (["--scenes", "-1"], "--scenes")):
        with pytest.raises(SystemExit) as e:
            tool.main(["--checkpoint", fresh_checkpoint, "--out", str(tmp_path / "x"), *bad])
        assert e.value.code == 2 and word in capsys.readouterr().err
