"""Pose estimation and scene units against known answers: frames of a synthetic room (known
cameras) through pycolmap SfM, the real Middlebury motorcycle pair (known calibration) through
the OpenCV two-view path, reconstructions from estimated against true poses, and a scene scaled
by 7.3. Tests that need pycolmap skip without it (CI installs the extra ``poses``)."""
import math

import numpy as np
import pytest
import torch

from volsplat_cl import poses
from volsplat_cl.cli import main
from volsplat_cl.inference import (choose_scene_units, image_metrics, load_model,
                                   reconstruct_in_units, render_views, resize_views)
from volsplat_cl.io import read_cameras_json, save_image
from volsplat_cl.units import (MEDIAN_DEPTH_PER_BASELINE, MEDIAN_DEPTH_PER_RANGE_CENTRE,
                               choose_units, scale_viewmats)

try:
    import pycolmap  # noqa: F401
    HAVE_PYCOLMAP = True
except ImportError:
    HAVE_PYCOLMAP = False
requires_pycolmap = pytest.mark.skipif(not HAVE_PYCOLMAP,
                                       reason="pycolmap missing: pip install 'volsplat-cl[poses]'")

# Scene 0 of seed 1: an orbit through a textured room (photos on the walls), 32 frames; five
# of them at 256 px (SIFT finds too few features for accurate poses at 128 px).
FRAMES = (0, 6, 12, 18, 24)
CONTEXT, TARGETS = (0, 4), (1, 2, 3)  # indices into FRAMES: the model's 2 views, the held-out


def _angle(cos):
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def _relative_errors(true_vms, est_vms):
    """Worst rotation error and translation-direction error (degrees) over all view pairs:
    the relative poses are what a similarity leaves unchanged (scale aside)."""
    worst_rot = worst_dir = 0.0
    for i in range(len(true_vms)):
        for j in range(i + 1, len(true_vms)):
            rel = []
            for vm in (true_vms, est_vms):
                R = vm[j, :3, :3] @ vm[i, :3, :3].T
                rel.append((R, vm[j, :3, 3] - R @ vm[i, :3, 3]))
            (Rt, tt), (Re, te) = rel
            worst_rot = max(worst_rot, _angle((np.trace(Rt.T @ Re) - 1) / 2))
            worst_dir = max(worst_dir, _angle(tt @ te / np.linalg.norm(tt) / np.linalg.norm(te)))
    return worst_rot, worst_dir


@pytest.fixture(scope="module")
def synthetic_views(tmp_path_factory):
    from volsplat_cl.data.synthetic import SyntheticConfig, build_scene, render_view, single_threaded

    scene = build_scene(1, 0, SyntheticConfig(frames=32, height=256, width=256))
    out = tmp_path_factory.mktemp("synthetic")
    paths, images = [], []
    with single_threaded():
        for f in FRAMES:
            img, _ = render_view(scene, scene.cameras[f], supersample=2)
            paths.append(str(out / f"frame_{f:02d}.png"))
            save_image(paths[-1], img)
            images.append(img.permute(2, 0, 1))
    from volsplat_cl.io import read_image
    return {"paths": paths, "images": torch.stack([read_image(p) for p in paths]),
            "Ks": torch.stack([scene.cameras[f].K for f in FRAMES]).double(),
            "viewmats": torch.stack([scene.cameras[f].viewmat for f in FRAMES]).double()}


@pytest.fixture(scope="module")
def sfm_estimate(synthetic_views):
    if not HAVE_PYCOLMAP:
        pytest.skip("pycolmap missing: pip install 'volsplat-cl[poses]'")
    return poses.estimate_cameras(synthetic_views["paths"])


@requires_pycolmap
def test_sfm_poses_match_the_synthetic_truth(synthetic_views, sfm_estimate):
    """The poses match the truth up to a similarity: rotation error < 1 deg, translation
    direction < 2 deg, with the focal length estimated (measured 2026-12-15: focal length 1.5 %
    short, worst pair 0.59 deg / 1.61 deg; COLMAP's own refinement from its one prior gave 5 %,
    1.8 deg, 4.8 deg) and with the true one given (--focal: 0.14 deg / 1.60 deg)."""
    true_vms = synthetic_views["viewmats"].numpy()
    true_f = float(synthetic_views["Ks"][0, 0, 0])
    est = sfm_estimate
    assert abs(float(est.Ks[0, 0, 0]) / true_f - 1) < 0.03
    rot, direction = _relative_errors(true_vms, est.viewmats.numpy())
    assert rot < 1.0 and direction < 2.0, (rot, direction)
    assert est.reprojection_error < 1.0 and est.points.shape[0] > 100
    assert est.focal_source == "estimated" and "field-of-view priors" in est.method
    given = poses.estimate_cameras(synthetic_views["paths"], focal=true_f)
    rot, direction = _relative_errors(true_vms, given.viewmats.numpy())
    assert rot < 1.0 and direction < 2.0, (rot, direction)
    assert given.focal_source == "given" and float(given.Ks[0, 0, 0]) == pytest.approx(true_f)


def _reconstruct(loaded, images, Ks, viewmats):
    """What `reconstruct` does: units from the views, the model at its training size."""
    small, Ks_small = resize_views(images, Ks.float(), loaded.image_size)
    units = choose_scene_units(loaded, images, Ks, viewmats, model_size=small.shape[-2:])
    return reconstruct_in_units(loaded.model, small, Ks_small, viewmats, units,
                                backend="torch"), units


@pytest.fixture(scope="module")
def shipped():
    return load_model(None)


@pytest.fixture(scope="module")
def true_pose_targets(synthetic_views, shipped):
    """The shipped checkpoint on 2 context views with their true cameras: (the held-out
    targets rendered in their true cameras, the units chosen)."""
    v, ctx, tgt = synthetic_views, list(CONTEXT), list(TARGETS)
    g, units = _reconstruct(shipped, v["images"][ctx], v["Ks"][ctx], v["viewmats"][ctx])
    return _render_targets(shipped, g, v["Ks"][tgt], v["viewmats"][tgt]), units


def _render_targets(loaded, g, Ks, viewmats):
    scale = torch.tensor([loaded.image_size[1] / 256, loaded.image_size[0] / 256, 1.0])
    return render_views(g, viewmats.float(), Ks.float() * scale[:, None], *loaded.image_size,
                        backend="torch")


@requires_pycolmap
def test_reconstruction_from_estimated_poses_scores_as_from_true_ones(
        synthetic_views, sfm_estimate, shipped, true_pose_targets):
    """2 context views, 3 held-out targets: with estimated cameras the targets are rendered
    in the estimated cameras (the same SfM), with true ones in the true."""
    v, ctx, tgt = synthetic_views, list(CONTEXT), list(TARGETS)
    est = sfm_estimate
    # units from the context views alone, as for the true cameras (the SfM's points also
    # come from the targets)
    g, _ = _reconstruct(shipped, v["images"][ctx], est.Ks[ctx], est.viewmats[ctx])
    gt = resize_views(v["images"][tgt], v["Ks"][tgt].float(), shipped.image_size)[0]
    gt = gt.permute(0, 2, 3, 1)
    scores = {"true": image_metrics(true_pose_targets[0], gt)["psnr"],
              "estimated": image_metrics(_render_targets(shipped, g, est.Ks[tgt],
                                                         est.viewmats[tgt]), gt)["psnr"]}
    # The goal is 1 dB. Measured 2026-12-15 with the focal length chosen over priors (1.5 %
    # short): the shipped default (five stages) true 21.05 dB, estimated 20.26 (0.79 dB); the
    # four-stage one of release d8b9e21 21.68 / 20.90 (0.77); its third-stage
    # checkpoint 21.98 / 20.92 (1.05), the 0.03-voxel one of release 780cb42 21.88 / 21.01
    # (0.87; 20.63 with COLMAP's own 5 %-off focal length).
    assert abs(scores["estimated"] - scores["true"]) < 1.0, scores
    assert scores["true"] > 12.0, scores


def test_a_scene_scaled_by_7_3_gives_the_same_images(synthetic_views, shipped,
                                                      true_pose_targets):
    """Cameras in metres and the same cameras in units 7.3 times smaller (positions x 7.3):
    the same renders of the held-out views. Float32 rounding of point / voxel_size differs
    between the two units, so a point within an ulp of a voxel boundary can land in the
    neighbouring voxel in one of them: the renders then differ at a few pixels, by less than one
    8-bit level (1/255), and agree to 1e-5 on average."""
    v, ctx, tgt = synthetic_views, list(CONTEXT), list(TARGETS)
    vms = scale_viewmats(v["viewmats"], 7.3)
    g, units = _reconstruct(shipped, v["images"][ctx], v["Ks"][ctx], vms[ctx])
    renders, metric_units = _render_targets(shipped, g, v["Ks"][tgt], vms[tgt]), true_pose_targets[1]
    assert units.scale == pytest.approx(7.3 * metric_units.scale, rel=1e-9)
    assert units.voxel_size == pytest.approx(7.3 * metric_units.voxel_size, rel=1e-9)
    assert metric_units.median_depth is not None and metric_units.median_depth > 1.0  # metres
    diff = (renders - true_pose_targets[0]).abs()
    assert diff.max().item() < 1 / 255, diff.max().item()
    assert diff.mean().item() < 1e-5, diff.mean().item()


def _motorcycle(tmp_path, scale=0.5):
    import cv2
    import skimage.data

    left, right, _ = skimage.data.stereo_motorcycle()
    paths = []
    for name, img in (("left.png", left), ("right.png", right)):
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        paths.append(str(tmp_path / name))
        cv2.imwrite(paths[-1], np.ascontiguousarray(img[..., ::-1]))
    return paths


def test_two_view_path_on_the_motorcycle_pair(tmp_path):
    """Middlebury's calibrated pair (scikit-image, half size): a pure translation of 0.193 m
    along x. The two-view path finds the identity rotation and the x direction; the focal
    length is unobservable for a pure translation, so it is the prior."""
    paths = _motorcycle(tmp_path)
    est = poses.estimate_cameras(paths)
    R = est.viewmats[1, :3, :3].numpy()
    t = est.viewmats[1, :3, 3].numpy()
    assert _angle((np.trace(R) - 1) / 2) < 1.0
    assert _angle(-t[0] / np.linalg.norm(t)) < 2.0
    assert est.focal_source == "prior (unobservable)"
    assert est.reprojection_error < 1.0 and est.points.shape[0] > 100


@pytest.mark.parametrize("index", [0, 2])
def test_two_view_path_on_a_synthetic_stereo_rig(tmp_path, index):
    """Rooms 0 and 2 of seed 1 seen by a rig: view 0 of the room's path and a copy 0.3 m to
    its right (known answer: no rotation, a baseline along x). Measured 2026-12-15: 0.03 and
    0.04 deg rotation, 0.4 and 1.1 deg direction (with the focal prior, 61 % / 70 % long:
    a pure translation does not need it). Room 1 fails (5 deg, 49 deg: few matches on a
    nearly planar view), so it is not a case here."""
    from volsplat_cl.data.synthetic import (Camera, SyntheticConfig, build_scene, render_view,
                                            single_threaded)

    scene = build_scene(1, index, SyntheticConfig(frames=32, height=256, width=256))
    left = scene.cameras[0]
    right_vm = left.viewmat.clone()
    right_vm[0, 3] -= 0.3
    paths = []
    with single_threaded():
        for i, cam in enumerate((left, Camera(left.K, right_vm))):
            paths.append(str(tmp_path / f"view_{i}.png"))
            save_image(paths[-1], render_view(scene, cam, supersample=2)[0])
    est = poses.estimate_cameras(paths)
    R = est.viewmats[1, :3, :3].numpy()
    t = est.viewmats[1, :3, 3].numpy()
    assert _angle((np.trace(R) - 1) / 2) < 1.0
    assert _angle(-t[0] / np.linalg.norm(t)) < 2.0


def test_focal_from_the_fundamental_matrix():
    """Noise-free correspondences: with a rotation the focal length is recovered; a pure
    translation leaves it unobservable (None)."""
    rng = np.random.default_rng(0)
    w, h, f = 320, 240, 300.0
    K = poses.intrinsics(f, w, h)
    X = rng.uniform([-2, -2, 3], [2, 2, 8], (200, 3))
    import cv2

    def pixels(R, t):
        cam = X @ R.T + t
        return (cam @ K.T)[:, :2] / cam[:, 2:]

    x1 = pixels(np.eye(3), np.zeros(3))
    R = cv2.Rodrigues(np.array([0.05, 0.3, 0.02]))[0]
    F, _ = cv2.findFundamentalMat(x1, pixels(R, np.array([-0.5, 0.05, 0.1])), cv2.FM_8POINT)
    assert poses.focal_from_fundamental(F, w, h) == pytest.approx(f, rel=0.05)
    F, _ = cv2.findFundamentalMat(x1, pixels(np.eye(3), np.array([-0.5, 0.0, 0.0])),
                                  cv2.FM_8POINT)
    assert poses.focal_from_fundamental(F, w, h) is None


def test_midpoint_triangulation_is_exact_and_scale_equivariant():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 3)) + [0, 0, 5]
    c1, c2 = np.zeros(3), np.array([0.7, 0.1, -0.2])
    pts, a, b = poses.triangulate_midpoint(c1, X - c1, c2, X - c2)
    np.testing.assert_allclose(pts, X, atol=1e-12)
    pts2, _, _ = poses.triangulate_midpoint(7.3 * c1, X * 7.3 - 7.3 * c1, 7.3 * c2,
                                            X * 7.3 - 7.3 * c2)
    np.testing.assert_allclose(pts2, 7.3 * X, rtol=1e-10, atol=1e-12)


def test_reconstruct_without_cameras_then_render(tmp_path, capsys):
    """The two-view path end to end through the CLI: PLY and cameras.json, then `render`."""
    paths = _motorcycle(tmp_path, scale=0.25)
    ply = tmp_path / "out" / "scene.ply"
    rc = main(["reconstruct", "--images", *paths, "--out", str(ply), "--backend", "torch"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "2 of 2 cameras registered" in out and "reprojection error" in out and "scale:" in out
    cams = read_cameras_json(str(tmp_path / "out" / "cameras.json"))
    assert [c["image"] for c in cams] == ["left.png", "right.png"]
    assert cams[0]["width"] == 185 and cams[0]["height"] == 125
    rc = main(["render", str(ply), "--cameras", str(tmp_path / "out" / "cameras.json"),
               "--out", str(tmp_path / "renders"), "--size", "32x48", "--quiet"])
    assert rc == 0
    assert sorted(p.name for p in (tmp_path / "renders").glob("*.png")) == ["left.png",
                                                                           "right.png"]


def test_unregistrable_images_are_one_line_errors(tmp_path, capsys, monkeypatch):
    rng = np.random.default_rng(0)
    paths = []
    for i in range(2):
        paths.append(str(tmp_path / f"noise_{i}.png"))
        save_image(paths[-1], torch.from_numpy(rng.random((48, 48, 3)).astype(np.float32)))
    out = tmp_path / "out" / "scene.ply"
    rc = main(["reconstruct", "--images", *paths, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "could not register noise_0.png, noise_1.png" in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    # three or more images without pycolmap: a clear message naming the extra
    monkeypatch.setitem(__import__("sys").modules, "pycolmap", None)
    rc = main(["reconstruct", "--images", *paths, paths[0], "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "volsplat-cl[poses]" in err


@requires_pycolmap
def test_an_image_sfm_cannot_register_is_named(synthetic_views, tmp_path, capsys):
    noise = tmp_path / "noise.png"
    save_image(str(noise), torch.from_numpy(np.random.default_rng(0).random((256, 256, 3))
                                            .astype(np.float32)))
    out = tmp_path / "out" / "scene.ply"
    rc = main(["reconstruct", "--images", *synthetic_views["paths"][:3], str(noise),
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "could not register noise.png (3 of 4 registered" in err
    assert not out.exists() and not (tmp_path / "out" / "cameras.json").exists()


def test_units_policy_and_overrides():
    rng = np.random.default_rng(0)
    depths = rng.uniform(10.0, 30.0, 500)  # a scene about 20 units deep
    u = choose_units(depths, 0.5, 10.0, 0.1)
    ref = MEDIAN_DEPTH_PER_RANGE_CENTRE * math.sqrt(0.5 * 10.0)
    assert u.scale == pytest.approx(np.median(depths) / ref)
    assert u.voxel_size == pytest.approx(0.1 * u.scale)
    assert u.near == pytest.approx(0.5 * u.scale) and u.far > np.percentile(depths, 99)
    o = choose_units(depths, 0.5, 10.0, 0.1, near=2.0, far=50.0, voxel_size=0.3)
    assert (o.near, o.far, o.voxel_size, o.scale) == (2.0, 50.0, 0.3, u.scale)
    # no depth samples: --near/--far set the scale; without them the checkpoint's units
    n = choose_units(depths[:5], 0.5, 10.0, 0.1, near=5.0, far=100.0)
    assert n.scale == pytest.approx(math.sqrt(500.0) / ref) and n.median_depth is None
    # no depth samples, no --near/--far: the cameras' baseline, scaled as the training pairs'
    b = choose_units(depths[:5], 0.5, 10.0, 0.1, baseline=4.0)
    assert b.scale == pytest.approx(MEDIAN_DEPTH_PER_BASELINE * 4.0 / ref)
    assert b.near == pytest.approx(0.5 * b.scale) and "baseline" in b.describe()
    b7 = choose_units(depths[:5], 0.5, 10.0, 0.1, baseline=4.0 * 7.3)
    assert b7.scale == pytest.approx(7.3 * b.scale)  # scale-equivariant like the depth path
    # --near/--far win over the baseline; coinciding cameras give the checkpoint's units
    assert choose_units(depths[:5], 0.5, 10.0, 0.1, near=5.0, far=100.0,
                        baseline=4.0).scale == pytest.approx(n.scale)
    for baseline in (None, 0.0):
        d = choose_units(np.zeros(0), 0.5, 10.0, 0.1, baseline=baseline)
        assert (d.scale, d.near, d.far, d.voxel_size) == (1.0, 0.5, 10.0, 0.1)
        assert "assuming the checkpoint's units" in d.describe()
    for bad in ({"near": -1.0}, {"voxel_size": float("nan")}, {"near": 20.0, "far": 10.0}):
        with pytest.raises(ValueError, match="--near|--voxel-size"):
            choose_units(depths, 0.5, 10.0, 0.1, **bad)
