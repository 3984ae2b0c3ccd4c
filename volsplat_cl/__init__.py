"""volsplat-cl: feed-forward voxel-aligned 3D Gaussian splatting with OpenCL kernels."""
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
