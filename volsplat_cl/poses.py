"""Camera intrinsics and poses from the images alone, and depth samples of a posed scene.

Two views go through a two-view path of OpenCV (already a dependency): SIFT matches, the focal
length from the fundamental matrix where the views' rotation makes it observable (else the
usual prior of 1.2 x the longer image side, as COLMAP uses), the essential matrix (MAGSAC) and
its pose, refined by a small bundle adjustment. Three or more views go through pycolmap's
incremental SfM (the optional extra ``volsplat-cl[poses]``): its mapper needs an initial pair
with enough triangulation angle, which a 2-view pure-translation rig does not give.

Conventions are the package's (DESIGN.md): OpenCV camera axes, world-to-camera viewmats,
pixel centres at (j + 0.5, i + 0.5). COLMAP uses the same pixel convention; OpenCV's keypoints
put the first pixel's centre at (0, 0), so they are shifted by +0.5 here. The result's scale is
arbitrary (two views: unit baseline); :mod:`volsplat_cl.units` turns it into the model's units.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

FOCAL_PRIOR = 1.2  # focal length in units of the longer image side when unobservable (COLMAP's)


class PoseEstimationError(ValueError):
    """Images that give no poses (too few matches, unregistered views): a user error."""


@dataclasses.dataclass
class EstimatedCameras:
    names: List[str]              # the image paths, in input order
    Ks: torch.Tensor              # [V,3,3] float64 pixels, at the images' own size
    viewmats: torch.Tensor        # [V,4,4] float64 world-to-camera (the first view is the origin)
    points: torch.Tensor          # [N,3] float64 triangulated scene points (world)
    reprojection_error: float     # mean over all observations, pixels
    method: str
    focal_source: str             # "estimated", "prior (unobservable)" or "given"
    width: int
    height: int


# ------------------------------------------------------------------------------ features

def _gray(path: str) -> np.ndarray:
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"image {path} does not exist")
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"image {path} could not be decoded")
    return img


def sift_matches(img1: np.ndarray, img2: np.ndarray, ratio: float = 0.8
                 ) -> Tuple[np.ndarray, np.ndarray]:
    """Mutual nearest-neighbour SIFT matches passing Lowe's ratio test -> (x1 [M,2], x2 [M,2])
    float64 in the package's pixel convention."""
    import cv2

    # a low contrast threshold: small images and soft textures give few features otherwise
    sift = cv2.SIFT_create(nfeatures=8000, contrastThreshold=0.01)
    kp1, d1 = sift.detectAndCompute(img1, None)
    kp2, d2 = sift.detectAndCompute(img2, None)
    if d1 is None or d2 is None or len(kp1) < 2 or len(kp2) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    fwd = matcher.knnMatch(d1, d2, k=2)
    back = {m.queryIdx: m.trainIdx for m in matcher.match(d2, d1)}
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in fwd if len(p) == 2)
             if m.distance < ratio * n.distance and back.get(m.trainIdx) == m.queryIdx]
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 2))
    i1, i2 = np.array(pairs).T
    x1 = np.array([kp1[i].pt for i in i1], dtype=np.float64) + 0.5
    x2 = np.array([kp2[i].pt for i in i2], dtype=np.float64) + 0.5
    return x1, x2


# ------------------------------------------------------------------------------ geometry

def intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """A pinhole K with the principal point at the image centre (what an unknown camera gets)."""
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def focal_from_fundamental(F: np.ndarray, width: int, height: int) -> Optional[float]:
    """The focal length (pixels, shared by both views, principal point at the centre) that
    makes ``K^T F K`` closest to an essential matrix (two equal singular values: Mendonça &
    Cipolla's criterion), searched on a log grid of fields of view from 20 to 120 degrees.
    None where the criterion is flat, as it is for a pure translation (``K^T [e]x K`` is an
    essential matrix for every focal length)."""
    side = max(width, height)
    focals = side / 2 / np.tan(np.radians(np.geomspace(120.0, 20.0, 81)) / 2)
    costs = []
    for f in focals:
        K = intrinsics(f, width, height)
        s = np.linalg.svd(K.T @ F @ K, compute_uv=False)
        costs.append((s[0] - s[1]) / (s[0] + s[1]))
    costs = np.array(costs)
    best = int(np.argmin(costs))
    # Observable only where the best focal lies inside the grid, clearly below both ends.
    if best in (0, len(focals) - 1) or min(costs[0], costs[-1]) - costs[best] < 0.005:
        return None
    return float(focals[best])


def triangulate_midpoint(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray
                         ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The midpoints of closest approach of rays c1 + a d1 and c2 + b d2 (d [N,3], centres [3])
    -> (points [N,3], a [N], b [N]). Linear in the centres, so scaling the cameras' positions
    scales the points exactly (up to rounding), as the unit normalisation needs."""
    base = c2 - c1
    d11 = (d1 * d1).sum(1)
    d22 = (d2 * d2).sum(1)
    d12 = (d1 * d2).sum(1)
    denom = d11 * d22 - d12 ** 2
    denom = np.where(np.abs(denom) < 1e-12, np.nan, denom)  # parallel rays: no point
    e1 = d1 @ base
    e2 = d2 @ base
    a = (e1 * d22 - e2 * d12) / denom
    b = (e1 * d12 - e2 * d11) / denom
    points = 0.5 * ((c1 + a[:, None] * d1) + (c2 + b[:, None] * d2))
    return points, a, b


def _project(K: np.ndarray, viewmat: np.ndarray, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    cam = points @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ K.T)[:, :2] / z[:, None]
    return uv, z


def triangulate_pair(K1, vm1, x1, K2, vm2, x2, max_error: float = 4.0) -> np.ndarray:
    """Points [N,3] from matched pixels x1, x2 [M,2] of two posed views (midpoint method), kept
    where they lie in front of both cameras and reproject within ``max_error`` pixels."""
    def rays(K, vm, x):
        cam_dirs = np.c_[x, np.ones(len(x))] @ np.linalg.inv(K).T
        return cam_dirs @ vm[:3, :3], -vm[:3, :3].T @ vm[:3, 3]  # world directions, centre

    d1, c1 = rays(K1, vm1, x1)
    d2, c2 = rays(K2, vm2, x2)
    points, a, b = triangulate_midpoint(c1, d1, c2, d2)
    uv1, z1 = _project(K1, vm1, points)
    uv2, z2 = _project(K2, vm2, points)
    err = np.maximum(np.linalg.norm(uv1 - x1, axis=1), np.linalg.norm(uv2 - x2, axis=1))
    keep = (a > 0) & (b > 0) & (z1 > 0) & (z2 > 0) & (err < max_error)
    return points[keep]


# ------------------------------------------------------------------------------ two views

def _refine_two_view(K: np.ndarray, R: np.ndarray, t: np.ndarray, x1: np.ndarray,
                     x2: np.ndarray, refine_focal: bool, iterations: int = 100):
    """Bundle adjustment of a two-view rig (view 1 at the origin, unit baseline): rotation,
    baseline direction, inverse depths along view 1's rays and (optionally) the shared focal,
    minimising a Huber reprojection loss (torch LBFGS, float64). The points stay on view 1's
    rays, so their residual there is zero and view 2's carries the fit (a common reduced
    parametrisation: one unknown per point instead of three)."""
    x1t = torch.from_numpy(x1)
    x2t = torch.from_numpy(x2)
    c = torch.tensor(K[:2, 2])
    f0 = float(K[0, 0])
    rays1 = torch.cat([(x1t - c) / f0, torch.ones(len(x1), 1, dtype=torch.float64)], 1)
    # initial inverse depths from the linear triangulation
    pts = triangulate_midpoint(np.zeros(3), rays1.numpy(), -R.T @ t, (np.c_[(x2 - K[:2, 2]) / f0,
                               np.ones(len(x2))]) @ R)[0]
    inv_depth = torch.from_numpy(1.0 / np.clip(pts[:, 2], 1e-3, None))
    log_f = torch.tensor(math.log(f0), dtype=torch.float64, requires_grad=refine_focal)
    omega = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    t_par = torch.from_numpy(t / np.linalg.norm(t)).clone().requires_grad_(True)
    inv_depth.requires_grad_(True)
    R0 = torch.from_numpy(R)
    params = [omega, t_par, inv_depth] + ([log_f] if refine_focal else [])
    opt = torch.optim.LBFGS(params, max_iter=iterations, line_search_fn="strong_wolfe")

    def rotation():
        from torch.linalg import matrix_exp
        w = omega
        W = torch.stack([torch.stack([0 * w[0], -w[2], w[1]]), torch.stack([w[2], 0 * w[0], -w[0]]),
                         torch.stack([-w[1], w[0], 0 * w[0]])])
        return matrix_exp(W) @ R0

    def residuals():
        f = torch.exp(log_f)
        r1 = torch.cat([(x1t - c) / f, torch.ones(len(x1), 1, dtype=torch.float64)], 1)
        X = r1 / inv_depth.clamp_min(1e-6)[:, None]
        tt = t_par / t_par.norm()
        Y = X @ rotation().T + tt
        uv2 = f * Y[:, :2] / Y[:, 2:].clamp_min(1e-9) + c
        uv1 = f * X[:, :2] / X[:, 2:] + c
        return torch.cat([uv1 - x1t, uv2 - x2t], 1)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.huber_loss(residuals(), torch.zeros(len(x1), 4,
                                              dtype=torch.float64), delta=1.0, reduction="sum")
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        Rr = rotation().numpy()
        tr = (t_par / t_par.norm()).numpy()
        f = float(torch.exp(log_f))
        res = residuals().numpy()
        X = (torch.cat([(x1t - c) / f, torch.ones(len(x1), 1, dtype=torch.float64)], 1)
             / inv_depth.clamp_min(1e-6)[:, None]).numpy()
    err = np.r_[np.linalg.norm(res[:, :2], axis=1), np.linalg.norm(res[:, 2:], axis=1)]
    return Rr, tr, f, X, err


def estimate_two_view(paths: Sequence[str], focal: Optional[float] = None) -> EstimatedCameras:
    """Intrinsics (shared) and the relative pose of two images; see the module docstring."""
    import cv2

    imgs = [_gray(p) for p in paths]
    h, w = imgs[0].shape
    if imgs[1].shape != (h, w):
        raise ValueError(f"--images: two-view pose estimation needs images of one size, got "
                         f"{w}x{h} and {imgs[1].shape[1]}x{imgs[1].shape[0]}")
    x1, x2 = sift_matches(*imgs)
    names = ", ".join(os.path.basename(p) for p in paths)
    if len(x1) < 15:
        raise PoseEstimationError(f"--images: could not register {names}: only {len(x1)} "
                                  "feature matches between them (need overlapping, textured views)")
    source = "given"
    if focal is None:
        F, _ = cv2.findFundamentalMat(x1, x2, cv2.USAC_MAGSAC, 1.0, 0.9999, 10000)
        focal = None if F is None or F.shape != (3, 3) else focal_from_fundamental(F, w, h)
        source = "estimated" if focal is not None else "prior (unobservable)"
        if focal is None:
            focal = FOCAL_PRIOR * max(w, h)
    K = intrinsics(focal, w, h)
    E, mask = cv2.findEssentialMat(x1, x2, K, cv2.USAC_MAGSAC, 0.9999, 1.0)
    if E is None or E.shape != (3, 3):
        raise PoseEstimationError(f"--images: could not register {names}: no essential matrix "
                                  f"fits their {len(x1)} matches")
    _, R, t, pose_mask = cv2.recoverPose(E, x1, x2, K, mask=mask.copy())
    inliers = pose_mask.ravel() > 0
    if inliers.sum() < 15:
        raise PoseEstimationError(f"--images: could not register {names}: only "
                                  f"{int(inliers.sum())} matches agree on a relative pose")
    R, t, focal, points, err = _refine_two_view(K, R, t.ravel(), x1[inliers], x2[inliers],
                                                refine_focal=source == "estimated")
    err1, err2 = err[:len(points)], err[len(points):]
    good = (err1 < 4.0) & (err2 < 4.0)  # outliers that RANSAC let through
    vm2 = np.eye(4)
    vm2[:3, :3], vm2[:3, 3] = R, t
    K = intrinsics(focal, w, h)
    return EstimatedCameras(
        names=list(paths), Ks=torch.from_numpy(np.stack([K, K])),
        viewmats=torch.from_numpy(np.stack([np.eye(4), vm2])),
        points=torch.from_numpy(points[good]),
        reprojection_error=float(np.r_[err1[good], err2[good]].mean()),
        method="two-view essential matrix (OpenCV)", focal_source=source, width=w, height=h)


# ------------------------------------------------------------------------------ SfM

def _import_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise PoseEstimationError(
            "--images: estimating the poses of 3 or more images needs pycolmap: "
            "pip install 'volsplat-cl[poses]' (or pass --cameras)") from None
    return pycolmap


# Horizontal-or-vertical fields of view (of the longer side) tried as fixed focal lengths when
# the focal length is estimated. COLMAP refines the focal length from one prior (1.2 x the
# longer side, i.e. 45 deg); with few views its bundle adjustment stops in whichever minimum is
# nearest: on a 5-view orbit of a synthetic room (tests/test_poses.py) the refined focal length
# is 5 % off, the translation directions 4.8 deg, while priors from 40 to 100 deg give 0.2 to
# 16 deg. So the mapper runs once per prior with the focal length fixed, each reconstruction
# gets a final bundle adjustment with the focal length free, and the one with the lowest mean
# reprojection error among those that register every image (and keep most observations) wins.
FOCAL_SWEEP_FOV_DEG = tuple(float(f) for f in range(40, 101, 5))
# a reconstruction that keeps fewer observations than this share of the best one's is not a
# candidate: dropping hard observations lowers the mean error without fitting better
MIN_OBSERVATION_SHARE = 0.8


def estimate_sfm(paths: Sequence[str], focal: Optional[float] = None) -> EstimatedCameras:
    """pycolmap incremental SfM: SIFT, exhaustive matching, one shared SIMPLE_PINHOLE camera
    (principal point at the centre) where the images share a size, else one per image. The
    focal length is ``focal`` (pixels) when given, else chosen over :data:`FOCAL_SWEEP_FOV_DEG`
    and refined."""
    pycolmap = _import_pycolmap()
    imgs = [_gray(p) for p in paths]  # a missing or undecodable file says so first
    base = [os.path.basename(p) for p in paths]
    if len(set(base)) != len(base):
        raise ValueError(f"--images: file names must be distinct for pose estimation, got {base}")
    sizes = {im.shape for im in imgs}
    pycolmap.logging.minloglevel = 2  # warnings and errors only
    with tempfile.TemporaryDirectory(prefix="volsplat-sfm-") as tmp:
        image_dir = os.path.join(tmp, "images")
        os.makedirs(image_dir)
        for p, b in zip(paths, base):
            os.symlink(os.path.abspath(p), os.path.join(image_dir, b))
        db = os.path.join(tmp, "database.db")
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_PINHOLE"
        mode = pycolmap.CameraMode.SINGLE if len(sizes) == 1 else pycolmap.CameraMode.PER_IMAGE
        # One thread each: the same images give the same poses. A low peak threshold, as on
        # the two-view path: small images and soft textures give few features otherwise.
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = 1
        extraction.sift.peak_threshold = 0.002
        pycolmap.extract_features(db, image_dir, image_names=base, camera_mode=mode,
                                  reader_options=reader, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        fovs = [None] if focal is not None else FOCAL_SWEEP_FOV_DEG
        runs = [_map_with_focal(pycolmap, db, image_dir, tmp, i, focal, fov)
                for i, fov in enumerate(fovs)]
    complete = [r for r in runs if r is not None and _registered(r, base) == len(base)]
    if not complete:
        best = max((r for r in runs if r is not None), key=lambda r: _registered(r, base),
                   default=None)
        by_name = _posed_images(best) if best is not None else {}
        missing = [b for b in base if b not in by_name]
        raise PoseEstimationError(f"--images: could not register {', '.join(missing)} "
                                  f"({len(base) - len(missing)} of {len(base)} registered; "
                                  "they need more overlap with the others)")
    most = max(r.compute_num_observations() for r in complete)
    rec = min((r for r in complete
               if r.compute_num_observations() >= MIN_OBSERVATION_SHARE * most),
              key=lambda r: r.compute_mean_reprojection_error())
    by_name = _posed_images(rec)
    Ks, viewmats = [], []
    for b in base:
        im = by_name[b]
        vm = np.eye(4)
        vm[:3, :4] = im.cam_from_world().matrix()
        viewmats.append(vm)
        Ks.append(np.asarray(im.camera.calibration_matrix(), dtype=np.float64))
    viewmats = np.stack(viewmats)
    # the first view becomes the world origin, as on the two-view path
    first = viewmats[0].copy()
    viewmats = viewmats @ np.linalg.inv(first)
    points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    points = points @ first[:3, :3].T + first[:3, 3]
    h, w = imgs[0].shape
    method = "pycolmap incremental SfM"
    if focal is None:
        method += (f", focal length chosen over {len(fovs)} field-of-view priors "
                   f"({len(complete)} registered every image)")
    return EstimatedCameras(
        names=list(paths), Ks=torch.from_numpy(np.stack(Ks)), viewmats=torch.from_numpy(viewmats),
        points=torch.from_numpy(points), reprojection_error=float(rec.compute_mean_reprojection_error()),
        method=method, focal_source="given" if focal else "estimated", width=w, height=h)


def _map_with_focal(pycolmap, db: str, image_dir: str, tmp: str, run: int,
                    focal: Optional[float], fov_deg: Optional[float]):
    """The largest reconstruction of the incremental mapper with every camera's focal length
    fixed (``focal`` pixels, or the field of view ``fov_deg`` of its longer side), then (for a
    field of view) one global bundle adjustment with the focal lengths free; None if nothing
    reconstructs."""
    run_db = os.path.join(tmp, f"run{run}.db")
    shutil.copyfile(db, run_db)
    database = pycolmap.Database.open(run_db)
    try:
        for cam in database.read_all_cameras():
            params = cam.params.copy()
            params[0] = (focal if focal is not None else
                         max(cam.width, cam.height) / 2 / math.tan(math.radians(fov_deg) / 2))
            cam.params = params
            cam.has_prior_focal_length = True
            database.update_camera(cam)
    finally:
        database.close()
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.random_seed = 0
    options.num_threads = 1
    maps = pycolmap.incremental_mapping(run_db, image_dir, os.path.join(tmp, f"sparse{run}"),
                                        options)
    if not maps:
        return None
    rec = max(maps.values(), key=lambda r: r.num_reg_images())
    if fov_deg is not None:
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length = True
        ba.print_summary = False
        pycolmap.bundle_adjustment(rec, ba)
    return rec


def _posed_images(rec) -> dict:
    return {im.name: im for im in rec.images.values() if im.has_pose}


def _registered(rec, names: Sequence[str]) -> int:
    posed = _posed_images(rec)
    return sum(n in posed for n in names)


def estimate_cameras(paths: Sequence[str], focal: Optional[float] = None) -> EstimatedCameras:
    """Intrinsics and poses of ``paths`` (two: the OpenCV two-view path; more: pycolmap SfM);
    ``focal`` (pixels) fixes the focal length instead of estimating it."""
    if len(paths) < 2:
        raise ValueError(f"--images: pose estimation needs at least 2 images, got {len(paths)}")
    if focal is not None and not focal > 0:
        raise ValueError(f"--focal must be > 0 pixels, got {focal}")
    return estimate_two_view(paths, focal) if len(paths) == 2 else estimate_sfm(paths, focal)


# ------------------------------------------------------------------------------ posed views

def scene_depths(points: np.ndarray, Ks: np.ndarray, viewmats: np.ndarray, width: int,
                 height: int) -> np.ndarray:
    """The z-depths of ``points`` [N,3] in every view [V] that sees them (in front, inside the
    image) -> a flat array."""
    out = []
    for K, vm in zip(Ks, viewmats):
        uv, z = _project(K, vm, points)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= width) & (uv[:, 1] >= 0) & (uv[:, 1] <= height)
        out.append(z[inside])
    return np.concatenate(out) if out else np.zeros(0)


def triangulate_posed_views(images: torch.Tensor, Ks: torch.Tensor, viewmats: torch.Tensor
                            ) -> np.ndarray:
    """Scene points [N,3] of views whose cameras are known: SIFT matches of each view with its
    nearest view (by camera centre), triangulated with the given cameras."""
    v = images.shape[0]
    gray = [(im.permute(1, 2, 0).mul(255).round().clamp(0, 255).to(torch.uint8).numpy()
             @ np.array([0.299, 0.587, 0.114])).round().astype(np.uint8) for im in images]
    Ks_np = Ks.double().numpy()
    vms = viewmats.double().numpy()
    centres = np.stack([-vm[:3, :3].T @ vm[:3, 3] for vm in vms])
    pairs = set()
    for i in range(v):
        dist = np.linalg.norm(centres - centres[i], axis=1)
        dist[i] = np.inf
        j = int(np.argmin(dist))
        pairs.add((min(i, j), max(i, j)))
    points = [np.zeros((0, 3))]
    for i, j in sorted(pairs):
        x1, x2 = sift_matches(gray[i], gray[j])
        if len(x1):
            points.append(triangulate_pair(Ks_np[i], vms[i], x1, Ks_np[j], vms[j], x2))
    return np.concatenate(points)
