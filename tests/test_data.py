"""RealEstate10K-format data: chunk round trip, cameras, resize/crop, view sampling, datasets, the
synthetic renderer (photometric consistency through its depth) and the packaged test split."""
import json

import pytest
import torch
from torch.utils.data import DataLoader

from volsplat_cl.data import (ChunkError, DatasetConfig, NotEnoughFrames, Re10kDataset, Re10kEvalDataset,
                              ViewSampler, ViewSamplerConfig, cameras_to_pixel, encode_depth, encode_image,
                              load_re10k_chunk, load_scene_frames, pixel_to_cameras, read_raw_chunk, read_evaluation_index, read_index,
                              resize_and_crop, packaged_test_split, write_index, write_re10k_chunk)
from volsplat_cl.data import synthetic as syn

from conftest import load_tool


def random_pose(gen):
    q = torch.randn(4, generator=gen, dtype=torch.float64)
    q = q / q.norm()
    w, x, y, z = q
    r = torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = torch.eye(4, dtype=torch.float64)
    m[:3, :3] = r
    m[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64)
    return m.float()


def make_raw_scene(key, frames, h, w, gen, fmt="png"):
    images = (torch.rand(frames, h, w, 3, generator=gen) * 255).to(torch.uint8)
    ks = torch.tensor([[0.9 * w, 0, 0.5 * w], [0, 0.8 * h, 0.45 * h], [0, 0, 1]]).repeat(frames, 1, 1)
    viewmats = torch.stack([random_pose(gen) for _ in range(frames)])
    depths = torch.rand(frames, h, w, generator=gen) * 10
    raw = {"key": key, "url": f"https://example.com/{key}", "timestamps": torch.arange(frames) * 33_333,
           "cameras": pixel_to_cameras(ks, viewmats, h, w),
           "images": [encode_image(im.numpy(), fmt) for im in images],
           "depths": [encode_depth(d, 1000.0) for d in depths], "depth_scale": 1000.0}
    return raw, images, ks, viewmats, depths


# ----------------------------------------------------------------------------- chunks

def test_chunk_round_trip(tmp_path):
    gen = torch.Generator().manual_seed(0)
    raws, truth = [], []
    for i, (t, h, w) in enumerate([(5, 24, 32), (3, 17, 9)]):
        raw, images, ks, viewmats, depths = make_raw_scene(f"scene{i}", t, h, w, gen)
        raws.append(raw)
        truth.append((images, ks, viewmats, depths))
    path = write_re10k_chunk(tmp_path / "000000.torch", raws)
    write_index(tmp_path, {path.name: [r["key"] for r in raws]})
    scenes = load_re10k_chunk(path)
    assert [s.key for s in scenes] == ["scene0", "scene1"]
    for scene, raw, (images, ks, viewmats, depths) in zip(scenes, raws, truth):
        # PNG is lossless: decoded images equal the uint8 originals / 255 exactly.
        assert torch.equal(scene.images, images.permute(0, 3, 1, 2).float() / 255)
        assert scene.images.dtype == torch.float32 and scene.images.shape[1] == 3
        # Intrinsics go through normalised float32 and back: a few ulps.
        torch.testing.assert_close(scene.Ks, ks, rtol=1e-6, atol=1e-5)
        torch.testing.assert_close(scene.viewmats, viewmats, rtol=0, atol=0)
        torch.testing.assert_close(scene.depths, depths, rtol=0, atol=0.5e-3 + 1e-6)  # mm quantisation
        assert torch.equal(scene.timestamps, raw["timestamps"])
        assert scene.url == raw["url"]
    assert read_index(tmp_path) == {"scene0": path, "scene1": path}


def test_chunk_jpeg_decodes_close(tmp_path):
    gen = torch.Generator().manual_seed(1)
    h, w = 32, 48
    y, x = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    smooth = torch.stack([x, y, 0.5 * (x + y)], -1)  # smooth content: JPEG q95 is near lossless
    raw, *_ = make_raw_scene("jpeg", 2, h, w, gen)
    raw["images"] = [encode_image(smooth, "jpeg", 95)] * 2
    scenes = load_re10k_chunk(write_re10k_chunk(tmp_path / "c.torch", [raw]))
    assert (scenes[0].images[0].permute(1, 2, 0) - smooth).abs().mean() < 0.01


def test_cameras_conversion_known_values():
    cams = torch.zeros(1, 18)
    cams[0, :4] = torch.tensor([0.5, 0.75, 0.5, 0.25])
    cams[0, 6:] = torch.arange(12, dtype=torch.float32)
    ks, viewmats = cameras_to_pixel(cams, height=100, width=200)
    assert torch.equal(ks[0], torch.tensor([[100.0, 0, 100], [0, 75, 25], [0, 0, 1]]))
    assert torch.equal(viewmats[0, :3], torch.arange(12, dtype=torch.float32).reshape(3, 4))
    assert torch.equal(viewmats[0, 3], torch.tensor([0.0, 0, 0, 1]))
    with pytest.raises(ValueError, match=r"cameras must have shape \[T, 18\]"):
        cameras_to_pixel(torch.zeros(2, 17), 10, 10)


def test_corrupt_chunk_names_file(tmp_path):
    gen = torch.Generator().manual_seed(2)
    raw, *_ = make_raw_scene("good", 3, 8, 8, gen)
    path = write_re10k_chunk(tmp_path / "a.torch", [raw])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(ChunkError, match="a.torch"):
        load_re10k_chunk(path)
    (tmp_path / "b.torch").write_bytes(b"not a chunk at all")
    with pytest.raises(ChunkError, match="b.torch"):
        load_re10k_chunk(tmp_path / "b.torch")
    torch.save({"not": "a list"}, tmp_path / "c.torch")
    with pytest.raises(ChunkError, match="c.torch.*list"):
        load_re10k_chunk(tmp_path / "c.torch")


def test_corrupt_image_names_file_scene_and_frame(tmp_path):
    gen = torch.Generator().manual_seed(3)
    raw, *_ = make_raw_scene("broken_scene", 4, 8, 8, gen)
    raw["images"][2] = torch.tensor([1, 2, 3, 4], dtype=torch.uint8)
    path = write_re10k_chunk(tmp_path / "d.torch", [raw])
    with pytest.raises(ChunkError, match=r"d\.torch.*broken_scene.*frame 2"):
        load_re10k_chunk(path)
    raw2, *_ = make_raw_scene("mismatch", 4, 8, 8, gen)
    raw2["images"] = raw2["images"][:3]
    torch.save([raw2], tmp_path / "e.torch")
    with pytest.raises(ChunkError, match=r"e\.torch.*mismatch.*3 images but 4 cameras"):
        load_re10k_chunk(tmp_path / "e.torch")


# ----------------------------------------------------------------------------- resize / crop

@pytest.mark.parametrize("in_hw,out_hw", [((90, 160), (64, 64)), ((100, 80), (128, 128)),
                                          ((64, 64), (48, 32)), ((120, 90), (60, 45))])
def test_resize_crop_reprojects_point(in_hw, out_hw):
    """A blob drawn at the projection of a 3D point lands, after resize + centre crop, where the
    adjusted intrinsics project the same point (the blob's centroid, to 0.05 px)."""
    h, w = in_hw
    k = torch.tensor([[0.8 * w, 0, 0.52 * w], [0, 0.9 * w, 0.47 * h], [0, 0, 1]])
    points = torch.tensor([[0.05, -0.03, 2.0], [-0.1, 0.08, 3.0]])
    sigma = 0.04 * min(h, w) + 1.5  # wide enough to survive a 2.5x downscale unaliased
    yy, xx = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    for p in points:
        uv = k @ p
        u, v = uv[0] / uv[2], uv[1] / uv[2]
        blob = torch.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2))
        images = blob.expand(1, 3, h, w).contiguous()
        out, k2, _ = resize_and_crop(images, k[None], out_hw)
        assert out.shape == (1, 3, *out_hw)
        uv2 = k2[0] @ p
        u2, v2 = (uv2[0] / uv2[2]).item(), (uv2[1] / uv2[2]).item()
        oh, ow = out_hw
        oy, ox = torch.meshgrid(torch.arange(oh) + 0.5, torch.arange(ow) + 0.5, indexing="ij")
        wgt = out[0, 0]
        cu = float((wgt * ox).sum() / wgt.sum())
        cv = float((wgt * oy).sum() / wgt.sum())
        # The blob must sit well inside the crop (3 sigma) for its centroid to be unbiased.
        scale = max(oh / h, ow / w)
        assert 3 * sigma * scale < min(u2, ow - u2, v2, oh - v2), (u2, v2, sigma * scale)
        assert abs(cu - u2) < 0.05 and abs(cv - v2) < 0.05, (cu, u2, cv, v2)


def test_resize_crop_depth_and_errors():
    images = torch.rand(2, 3, 40, 60)
    depths = torch.arange(40 * 60, dtype=torch.float32).reshape(1, 40, 60).repeat(2, 1, 1)
    k = torch.eye(3).repeat(2, 1, 1)
    out, k2, d2 = resize_and_crop(images, k, (20, 20), depths)
    assert out.shape == (2, 3, 20, 20) and d2.shape == (2, 20, 20)
    assert set(d2.unique().tolist()) <= set(depths.unique().tolist())  # nearest: no mixed depths
    with pytest.raises(ValueError, match="size"):
        resize_and_crop(images, k, (0, 10))
    with pytest.raises(ValueError, match=r"images must have shape \[T, 3, H, W\]"):
        resize_and_crop(images[:, :2], k, (10, 10))


# ----------------------------------------------------------------------------- view sampling

def check_sample(context, target, num_views, cfg, gap_range):
    left, right = int(context[0]), int(context[-1])
    assert 0 <= left < right < num_views
    assert gap_range[0] <= right - left <= gap_range[1]
    assert len(context) == cfg.num_context_views
    inner = context[1:-1].tolist()
    assert len(set(inner)) == len(inner) and all(left < i < right for i in inner)
    m = cfg.min_distance_to_context_views
    assert len(target) == cfg.num_target_views
    assert bool(((target >= left + m) & (target <= right - m)).all())


@pytest.mark.parametrize("num_context", [2, 3, 6])
def test_view_sampler_ranges(num_context):
    cfg = ViewSamplerConfig(num_context_views=num_context, num_target_views=4,
                            min_distance_between_context_views=8, max_distance_between_context_views=20,
                            min_distance_to_context_views=2)
    sampler = ViewSampler(cfg)
    gen = torch.Generator().manual_seed(4)
    gaps = set()
    for num_views in (21, 30, 60):
        for _ in range(200):
            context, target = sampler.sample(num_views, gen)
            check_sample(context, target, num_views, cfg, (8, min(20, num_views - 1)))
            gaps.add(int(context[-1] - context[0]))
    assert gaps == set(range(8, 21))  # every allowed gap is drawn
    with pytest.raises(NotEnoughFrames, match="'short' has 8 frames"):
        sampler.sample(8, gen, scene="short")


def test_view_sampler_warm_up_and_test_stage():
    cfg = ViewSamplerConfig(num_context_views=2, num_target_views=3, min_distance_between_context_views=30,
                            max_distance_between_context_views=50, warm_up_steps=100,
                            initial_min_distance_between_context_views=5,
                            initial_max_distance_between_context_views=10)
    sampler = ViewSampler(cfg)
    gen = torch.Generator().manual_seed(5)
    for step, (lo, hi) in ((0, (5, 10)), (50, (17, 30)), (100, (30, 50)), (1000, (30, 50))):
        sampler.global_step = step
        assert sampler.gap_range(200) == (lo, hi)
        for _ in range(50):
            context, target = sampler.sample(200, gen)
            check_sample(context, target, 200, cfg, (lo, hi))
    test = ViewSampler(cfg, stage="test")
    context, target = test.sample(80, gen)
    assert context.tolist() == [0, 50] and torch.equal(target, torch.arange(0, 51))


def test_view_sampler_bad_config():
    with pytest.raises(ValueError, match="context gap range"):
        ViewSamplerConfig(min_distance_between_context_views=10, max_distance_between_context_views=5)
    with pytest.raises(ValueError, match="stage"):
        ViewSampler(ViewSamplerConfig(), stage="training")


def test_evaluation_index_reader(tmp_path):
    path = tmp_path / "eval.json"
    path.write_text(json.dumps({"a": {"context": [0, 10], "target": [3, 5]}, "b": None}))
    entries, skipped = read_evaluation_index(path)
    assert entries["a"].context == [0, 10] and entries["a"].target == [3, 5] and skipped == ["b"]
    path.write_text(json.dumps({"a": {"context": [0, -1], "target": [3]}}))
    with pytest.raises(ValueError, match=r"eval\.json.*'a'"):
        read_evaluation_index(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="eval.json: not valid JSON"):
        read_evaluation_index(path)


# ----------------------------------------------------------------------------- datasets

@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """Two chunks of random scenes (one too short for the sampler) + index.json."""
    root = tmp_path_factory.mktemp("re10k")
    gen = torch.Generator().manual_seed(6)
    chunk_keys = {}
    n = 0
    for c in range(2):
        raws = []
        for s in range(3):
            frames = 4 if (c, s) == (1, 2) else 12
            raws.append(make_raw_scene(f"c{c}s{s}", frames, 20, 28, gen)[0])
            n += 1
        write_re10k_chunk(root / f"{c:06d}.torch", raws)
        chunk_keys[f"{c:06d}.torch"] = [r["key"] for r in raws]
    write_index(root, chunk_keys)
    return root


def dataset_config(root, **kw):
    vs = ViewSamplerConfig(num_context_views=2, num_target_views=2, min_distance_between_context_views=5,
                           max_distance_between_context_views=8)
    return DatasetConfig(root=root, image_size=(16, 16), view_sampler=vs, **kw)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_iterable_dataset_with_workers(tiny_dataset, num_workers):
    ds = Re10kDataset(dataset_config(tiny_dataset))
    loader = DataLoader(ds, batch_size=2, num_workers=num_workers)
    keys, skipped = [], 0
    for batch in loader:
        keys += batch["scene"]
        skipped += int(batch["skipped"].sum())
        ctx = batch["context"]
        b = len(batch["scene"])
        assert ctx["images"].shape == (b, 2, 3, 16, 16) and ctx["Ks"].shape == (b, 2, 3, 3)
        assert ctx["viewmats"].shape == (b, 2, 4, 4) and ctx["depths"].shape == (b, 2, 16, 16)
        assert batch["target"]["images"].shape == (b, 2, 3, 16, 16)
        assert bool((ctx["near"] == 1).all()) and bool((ctx["far"] == 100).all())
    # Each usable scene exactly once per epoch across workers; the short one skipped and counted.
    assert sorted(keys) == sorted(f"c{c}s{s}" for c in range(2) for s in range(3) if (c, s) != (1, 2))
    assert skipped == 1
    if num_workers == 0:
        assert len(ds.skip_log) == 1 and "c1s2" in ds.skip_log[0]


def test_iterable_dataset_counts_skips_and_corrupt(tiny_dataset, tmp_path):
    for f in tiny_dataset.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    (tmp_path / "000002.torch").write_bytes(b"garbage")
    ds = Re10kDataset(dataset_config(tmp_path, shuffle=False))
    with pytest.raises(ChunkError, match="000002.torch"):
        list(ds)
    ds = Re10kDataset(dataset_config(tmp_path, shuffle=False, on_error="skip"))
    examples = list(ds)
    assert len(examples) == 5
    assert sum(e["skipped"] for e in examples) == 2  # the short scene and the garbage chunk
    assert len(ds.skip_log) == 2 and any("000002.torch" in s for s in ds.skip_log)


def test_eval_dataset_on_packaged_split():
    root = packaged_test_split()
    for n in (2, 6):
        cfg = DatasetConfig(root=root, image_size=None)
        ds = Re10kEvalDataset(cfg, root / f"evaluation_index_ctx{n}.json")
        assert len(ds) == len(read_index(root)) and not ds.skipped
        ex = ds[0]
        assert ex["context"]["images"].shape[0] == n and ex["context"]["depths"].shape[0] == n
        entries, _ = read_evaluation_index(root / f"evaluation_index_ctx{n}.json")
        assert ex["context"]["index"].tolist() == entries[ex["scene"]].context


def test_eval_dataset_skips_unknown_scene(tiny_dataset, tmp_path):
    path = tmp_path / "eval.json"
    path.write_text(json.dumps({"c0s0": {"context": [0, 6], "target": [3]}, "nowhere": {"context": [0, 1],
                                "target": [0]}, "c0s1": None, "c0s2": {"context": [0, 40], "target": [1]}}))
    ds = Re10kEvalDataset(dataset_config(tiny_dataset), path)
    assert len(ds) == 2 and sorted(k for k, _ in ds.skipped) == ["c0s1", "nowhere"]
    assert ds[0]["context"]["index"].tolist() == [0, 6]
    with pytest.raises(ChunkError, match=r"c0s2.*has 12 frames.*\[40\]"):
        ds[1]


# ----------------------------------------------------------------------------- synthetic scenes

def reprojection_error(img_a, depth_a, cam_a, img_b, depth_b, cam_b, visible=None):
    """Colour differences of the pixels of view a re-projected by depth_a into view b, on pixels that
    land inside b and are not occluded there (projected depth within 2% of b's depth)."""
    h, w = depth_a.shape
    i, j = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    pix = torch.stack([j, i, torch.ones_like(i)], -1).reshape(-1, 3).double()
    cam_pts = (pix @ torch.linalg.inv(cam_a.K.double()).T) * depth_a.reshape(-1, 1).double()
    world = (cam_pts - cam_a.viewmat[:3, 3].double()) @ cam_a.viewmat[:3, :3].double()
    in_b = world @ cam_b.viewmat[:3, :3].double().T + cam_b.viewmat[:3, 3].double()
    z = in_b[:, 2]
    uv = (in_b @ cam_b.K.double().T)[:, :2] / z[:, None]
    grid = torch.stack([uv[:, 0] / w * 2 - 1, uv[:, 1] / h * 2 - 1], -1).float().view(1, 1, -1, 2)
    sample = torch.nn.functional.grid_sample(img_b.permute(2, 0, 1)[None], grid, align_corners=False)[0, :, 0].T
    # The depth test reads b's depth at the nearest pixel; edges of objects (where the nearest and
    # bilinear neighbours straddle two surfaces) fail it and are excluded as occlusion boundaries.
    ui = uv[:, 0].floor().long().clamp(0, w - 1)
    vi = uv[:, 1].floor().long().clamp(0, h - 1)
    inside = (z > 0.1) & (uv[:, 0] > 1) & (uv[:, 0] < w - 1) & (uv[:, 1] > 1) & (uv[:, 1] < h - 1)
    if visible is None:
        visible = inside & ((depth_b[vi, ui].double() - z).abs() < 0.02 * z)
    err = (sample - img_a.reshape(-1, 3)).abs().mean(-1)
    return err[visible], visible


def test_synthetic_photometric_consistency():
    """Exact form: every pixel centre of view a, lifted by a's depth map and projected into view b,
    is hit by b's ray through that point at the same depth (where not occluded) and shows the same
    colour there (shading is view-independent)."""
    cfg = syn.SyntheticConfig(frames=12, height=48, width=64)
    kinds = set()
    for index in range(4):
        scene = syn.build_scene(11, index, cfg)
        kinds.add(scene.path_kind)
        cam_a, cam_b = scene.cameras[0], scene.cameras[7]
        h, w = cfg.height, cfg.width
        i, j = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        xy_a = torch.stack([j.reshape(-1), i.reshape(-1)], 1)
        with syn.single_threaded():
            colour_a, depth_a = syn.render_points(scene, cam_a, xy_a)
            _, depth_map = syn.render_view(scene, cam_a, 1)
        # render_view's depth is the same pixel-centre ray as render_points'.
        torch.testing.assert_close(depth_map.reshape(-1), depth_a, rtol=0, atol=0)

        def project(depth):
            cam_pts = torch.cat([xy_a, torch.ones(h * w, 1)], 1) @ torch.linalg.inv(cam_a.K).T * depth[:, None]
            world = (cam_pts - cam_a.viewmat[:3, 3]) @ cam_a.viewmat[:3, :3]
            in_b = world @ cam_b.viewmat[:3, :3].T + cam_b.viewmat[:3, 3]
            uv = in_b @ cam_b.K.T
            return uv[:, :2] / uv[:, 2:], in_b[:, 2]

        xy_b, z_b = project(depth_a)
        inside = (z_b > 0.05) & (xy_b[:, 0] > 0) & (xy_b[:, 0] < w) & (xy_b[:, 1] > 0) & (xy_b[:, 1] < h)
        with syn.single_threaded():
            colour_b, depth_b = syn.render_points(scene, cam_b, xy_b[inside])
        # fp32 ray casting through two camera transforms: depths agree to ~1e-5 relative; an
        # occluder in b's view shows as a much nearer hit.
        visible = (depth_b - z_b[inside]).abs() < 1e-3 * z_b[inside]
        occluded = depth_b < z_b[inside] * (1 - 1e-3)
        assert bool((visible | occluded).all()), "b's ray passed through the surface a's depth puts there"
        assert float(visible.float().mean()) > 0.6, (index, float(visible.float().mean()))
        diff = (colour_b[visible] - colour_a[inside][visible]).abs().max(-1).values
        # The same surface point, up to fp32 rounding of the hit point (~1e-4 texel times the
        # texture gradient): 99% within 2e-3; a few points on a face edge or a texture seam may
        # resolve to the neighbouring face/texel, so at most 0.5% differ by more than 0.02.
        assert float(torch.quantile(diff, 0.99)) < 2e-3, (index, torch.quantile(diff, 0.99))
        assert float((diff > 0.02).float().mean()) < 0.005, (index, float((diff > 0.02).float().mean()))
        # With wrong depths (x1.1) the re-projected pixels land on other surface points: the test
        # has teeth.
        xy_bad, _ = project(depth_a * 1.1)
        with syn.single_threaded():
            colour_bad, _ = syn.render_points(scene, cam_b, xy_bad[inside][visible])
        bad = (colour_bad - colour_a[inside][visible]).abs().max(-1).values
        assert float(torch.quantile(bad, 0.5)) > 10 * float(torch.quantile(diff, 0.5)) + 1e-3
    assert len(kinds) >= 2, kinds


def test_synthetic_images_resample_consistently():
    """Image form (what a model sees): supersampled images re-projected through the depth maps."""
    cfg = syn.SyntheticConfig(frames=12, height=64, width=64, supersample=2)
    scene = syn.build_scene(11, 0, cfg)
    cams = [scene.cameras[0], scene.cameras[6]]
    with syn.single_threaded():
        (img_a, dep_a), (img_b, dep_b) = (syn.render_view(scene, c, 2) for c in cams)
    err, visible = reprojection_error(img_a, dep_a, cams[0], img_b, dep_b, cams[1])
    assert float(visible.float().mean()) > 0.3
    # Resampling b bilinearly at non-integer positions differs from a's 2x2-averaged pixel by a
    # fraction of the local texture contrast: small on average, a tail at texture edges.
    assert float(err.median()) < 0.03 and float(err.mean()) < 0.05, (err.median(), err.mean())


def test_synthetic_reproducible_and_seeded():
    cfg = syn.SyntheticConfig(frames=3, height=24, width=32)
    a = syn.render_scene(syn.build_scene(3, 1, cfg), 1)
    b = syn.render_scene(syn.build_scene(3, 1, cfg), 1)
    c = syn.render_scene(syn.build_scene(4, 1, cfg), 1)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])
    assert a[0].shape == (3, 24, 32, 3) and a[1].shape == (3, 24, 32)
    assert float(a[0].min()) >= 0 and float(a[0].max()) <= 1 and bool((a[1] > 0).all())


def test_make_data_cli(tmp_path, capsys):
    out = tmp_path / "synth"
    assert syn.make_data_main(["--scenes", "3", "--frames", "12", "--size", "24x32", "--seed", "1",
                               "--out", str(out), "--scenes-per-chunk", "2", "--quiet"]) == 0
    index = read_index(out)
    assert len(index) == 3 and len({p.name for p in index.values()}) == 2
    scenes = load_re10k_chunk(out / "000000.torch")
    assert scenes[0].images.shape == (12, 3, 24, 32) and scenes[0].depths.shape == (12, 24, 32)
    for n in (2, 6):
        entries, skipped = read_evaluation_index(out / f"evaluation_index_ctx{n}.json")
        assert len(entries) == 3 and not skipped
        for e in entries.values():
            assert len(e.context) == n and not set(e.context) & set(e.target)
            assert min(e.context) < min(e.target) and max(e.target) < max(e.context)
    with pytest.raises(SystemExit):
        syn.make_data_main(["--size", "4", "--out", str(out)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:  # before rendering anything: one line, status 2
        syn.make_data_main(["--frames", "8", "--out", str(tmp_path / "none"), "--quiet"])
    assert exit_.value.code == 2 and not (tmp_path / "none").exists()
    assert "--frames 8 is too few" in capsys.readouterr().err


def test_packaged_split_is_small_and_consistent():
    root = packaged_test_split()
    total = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    assert total < 5 * 2 ** 20, f"the packaged split is {total / 2 ** 20:.1f} MiB"
    manifest = json.loads((root / "manifest.json").read_text())
    index = read_index(root)
    assert len(index) == manifest["scenes"]
    path = next(iter(index.values()))
    raw = read_raw_chunk(path)[0]
    t = manifest["config"]["frames"]
    assert len(raw["images"]) == t and raw["cameras"].shape == (t, 18)
    s = load_scene_frames(raw, path, frames=[0, t // 4])
    assert s.images.shape == (2, 3, manifest["config"]["height"], manifest["config"]["width"])
    # JPEG-decoded frames still re-project consistently through the stored (mm) depth.
    cams = [syn.Camera(s.Ks[i], s.viewmats[i]) for i in (0, 1)]
    err, visible = reprojection_error(s.images[0].permute(1, 2, 0), s.depths[0], cams[0],
                                      s.images[1].permute(1, 2, 0), s.depths[1], cams[1])
    assert float(visible.float().mean()) > 0.2 and float(err.median()) < 0.04


def test_merge_datasets_tool(tmp_path):
    """tools/merge_datasets.py: the training set of the shipped checkpoint is three make-data
    runs merged; the merged index reads back every scene of every source."""
    from volsplat_cl.data import load_re10k_chunk, make_data_main, read_index

    for seed in (1, 2):
        assert make_data_main(["--scenes", "2", "--frames", "8", "--size", "16", "--seed",
                               str(seed), "--out", str(tmp_path / f"s{seed}"),
                               "--scenes-per-chunk", "1", "--quiet", "--supersample", "1",
                               "--eval-contexts", "2"]) == 0
    tool = load_tool("merge_datasets")
    assert tool.main([str(tmp_path / "s1"), str(tmp_path / "s2"), "--out", str(tmp_path / "m")]) == 0
    merged = read_index(tmp_path / "m")
    want = {**read_index(tmp_path / "s1"), **read_index(tmp_path / "s2")}
    assert sorted(merged) == sorted(want) and len(merged) == 4
    for key, path in merged.items():
        scenes = {s.key: s for s in load_re10k_chunk(path)}
        assert key in scenes
    with pytest.raises(ValueError, match="already holds a dataset"):
        tool.merge(tmp_path / "m", [str(tmp_path / "s1")])
