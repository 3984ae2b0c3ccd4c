"""volsplat-cl: feed-forward voxel-aligned 3D Gaussian splatting with OpenCL kernels."""
import os as _os
import sys as _sys

# torch's OpenMP workers (GNU libgomp) spin after every parallel op, by default 300,000 rounds:
# several milliseconds on AMD Zen, whose `pause` is slow, on the very cores a CPU OpenCL
# driver's threads need for the kernel that follows (voxel scatter-mean fwd+bwd at 24k points
# 9.8 -> 6.4 ms, the torch reference unchanged; PASSIVE would slow torch's own small ops).
# libgomp reads this once, when torch loads it: set only before torch is imported and never
# over the user's own value.
if "torch" not in _sys.modules:
    _os.environ.setdefault("GOMP_SPINCOUNT", "10000")

from .runtime import (BACKENDS, DeviceFeatureError, OpenCLUnavailable, get_runtime,
                      list_devices, opencl_available, use_backend)
from .ops import (VoxelGrid, plane_sweep_cost_volume, rasterization, sparse_conv3d,
                  voxel_scatter_mean)
from .model.volsplat import VolSplat, VolSplatConfig

__version__ = "0.1.0"

__all__ = ["BACKENDS", "DeviceFeatureError", "OpenCLUnavailable", "VoxelGrid", "get_runtime",
           "list_devices", "opencl_available", "plane_sweep_cost_volume", "rasterization",
           "sparse_conv3d", "use_backend", "VolSplat", "VolSplatConfig", "voxel_scatter_mean",
           "__version__"]
