"""volsplat-cl: feed-forward voxel-aligned 3D Gaussian splatting with OpenCL kernels."""
from .runtime import (BACKENDS, DeviceFeatureError, OpenCLUnavailable, get_runtime,
                      list_devices, opencl_available, use_backend)
from .ops import VoxelGrid, rasterization, voxel_scatter_mean

__version__ = "0.1.0"

__all__ = ["BACKENDS", "DeviceFeatureError", "OpenCLUnavailable", "VoxelGrid", "get_runtime",
           "list_devices", "opencl_available", "rasterization", "use_backend", "voxel_scatter_mean",
           "__version__"]
