"""Scene units: one scale that carries a scene, in whatever units its cameras use (metres, or a
structure-from-motion reconstruction's arbitrary ones), into the units the model was trained in.

The policy: the model runs on the scene divided by ``scale = median depth / reference depth``,
where the median is taken over the z-depths of triangulated scene points in the views that see
them and the reference depth is what that statistic gives on the training data, expressed
through the checkpoint's trained depth range: ``MEDIAN_DEPTH_PER_RANGE_CENTRE * sqrt(near *
far)``. Measured 2026-12-15 on 9 rooms of the synthetic training data (seeds 7-9, two views 16
frames apart at 128 px, SIFT matches triangulated with the true cameras): geometric mean of the
medians 3.22 m, against the range centre sqrt(0.5 * 10) = 2.24 m, so 1.44. (The range centre
alone shrank such a room 1.9x and cost 3 dB PSNR on the test scene of tests/test_poses.py.) In
those units it gets the checkpoint's own voxel size and a depth range that holds both the
trained one and the scene's (1st..99th percentile depths, with a margin); the Gaussians it
returns are multiplied back by ``scale``. Why this rather than a voxel size from the pixel
footprint alone: every length the model sees (voxel size, offsets of r = 3 voxels, depth
candidates, the rasterizer's absolute near plane) then has the magnitude it had in training, and
the whole reconstruction is exactly scale-equivariant: the median is a selection, the midpoint
triangulation is linear in the camera positions, so scaling the cameras by s scales ``scale`` by
s and leaves the model's input unchanged up to rounding.

Without depth samples (too few features) ``--near``/``--far`` fix the scale by the same
reference; without those, the cameras' baseline does, coarsely: the largest distance between two
of the cameras times ``MEDIAN_DEPTH_PER_BASELINE`` stands in for the median depth. Measured
2026-12-15 on the 128 training rooms (seeds 7 and 9; 512 context pairs drawn 8-28 frames apart as
in training, median true depth over both views / distance between them): median 3.64, 10th-90th
percentile 1.7-23.8, so a scale from the baseline alone is good to a factor of about 2-6 (a pan
has almost no baseline). Only a scene whose cameras all coincide is taken to be in the
checkpoint's units (metres), and the caller says so."""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np
import torch

MIN_DEPTH_SAMPLES = 20
MEDIAN_DEPTH_PER_RANGE_CENTRE = 1.44  # training rooms' median feature depth / sqrt(near * far)
DEPTH_MARGIN = 1.25  # the data's depth range is widened by this factor on either side
MEDIAN_DEPTH_PER_BASELINE = 3.64  # training rooms' median depth / outer context baseline


@dataclasses.dataclass
class SceneUnits:
    scale: float                    # world units per model unit
    near: float                     # depth range and voxel edge, in world units
    far: float
    voxel_size: float
    median_depth: Optional[float]   # world units; None without depth samples
    source: str                     # where the scale came from, for the user
    voxel_size_given: bool = False  # the user's edge (--voxel-size): used as it is, no cap

    def describe(self) -> str:
        return (f"scale: 1 model unit = {self.scale:.4g} scene units ({self.source}); voxel "
                f"{self.voxel_size:.4g}, depth {self.near:.4g}..{self.far:.4g} scene units")


def choose_units(depths: np.ndarray, trained_near: float, trained_far: float,
                 trained_voxel_size: float, near: Optional[float] = None,
                 far: Optional[float] = None, voxel_size: Optional[float] = None,
                 baseline: Optional[float] = None) -> SceneUnits:
    """The units of a scene from its depth samples (world units, any count), else from
    ``near``/``far``, else from ``baseline`` (the largest distance between two of its cameras,
    world units); ``near``, ``far`` and ``voxel_size`` (world units) override what the data
    gives."""
    for name, value in (("--near", near), ("--far", far), ("--voxel-size", voxel_size)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value}")
    reference = MEDIAN_DEPTH_PER_RANGE_CENTRE * math.sqrt(trained_near * trained_far)
    depths = np.asarray(depths, dtype=np.float64)
    depths = depths[np.isfinite(depths) & (depths > 0)]
    median = None
    if depths.size >= MIN_DEPTH_SAMPLES:
        median = float(np.median(depths))
        scale = median / reference
        lo, hi = np.percentile(depths, [1.0, 99.0])
        data_near = min(trained_near * scale, float(lo) / DEPTH_MARGIN)
        data_far = max(trained_far * scale, float(hi) * DEPTH_MARGIN)
        source = f"median depth {median:.4g} of {depths.size} triangulated feature depths"
    elif near is not None and far is not None:
        scale = math.sqrt(near * far) / reference
        data_near, data_far = near, far
        source = "from --near/--far"
    elif baseline is not None and math.isfinite(baseline) and baseline > 1e-9:
        scale = MEDIAN_DEPTH_PER_BASELINE * baseline / reference
        data_near, data_far = trained_near * scale, trained_far * scale
        source = (f"only {depths.size} triangulated features: from the cameras' baseline "
                  f"{baseline:.4g} (coarse; --near/--far set it exactly)")
    else:
        scale = 1.0
        data_near, data_far = trained_near, trained_far
        source = (f"only {depths.size} triangulated features: assuming the checkpoint's units; "
                  "pass --near/--far to set them")
    near = data_near if near is None else near
    far = data_far if far is None else far
    if not far > near:
        raise ValueError(f"--near/--far: need near < far, got near={near:.4g} far={far:.4g}")
    given = voxel_size is not None
    voxel_size = voxel_size if given else trained_voxel_size * scale
    return SceneUnits(scale=scale, near=near, far=far, voxel_size=voxel_size,
                      median_depth=median, source=source, voxel_size_given=given)


def scale_viewmats(viewmats: torch.Tensor, factor: float) -> torch.Tensor:
    """World-to-camera transforms of the world scaled by ``factor`` about its origin."""
    out = viewmats.clone()
    out[..., :3, 3] = out[..., :3, 3] * factor
    return out


def scale_gaussians(gaussians, factor: float):
    """Gaussians of the world scaled by ``factor`` about its origin (means, extents)."""
    from .model.gaussians import Gaussians

    g = gaussians
    return Gaussians(means=g.means * factor, opacities=g.opacities, sh=g.sh,
                     batch_index=g.batch_index,
                     covars=None if g.covars is None else g.covars * factor ** 2,
                     scales=None if g.scales is None else g.scales * factor, quats=g.quats,
                     batch_size=g.batch_size)
