"""The kernel families. Each public op takes ``backend="auto" | "opencl" | "torch"``."""
from .voxel import VoxelGrid, voxel_scatter_mean, voxel_scatter_mean_reference

__all__ = ["VoxelGrid", "voxel_scatter_mean", "voxel_scatter_mean_reference"]
