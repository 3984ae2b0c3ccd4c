"""The kernel families. Each public op takes ``backend="auto" | "opencl" | "torch"``."""
from .rasterize import rasterization, rasterization_reference, rasterization_torch
from .voxel import VoxelGrid, voxel_scatter_mean, voxel_scatter_mean_reference

__all__ = ["VoxelGrid", "rasterization", "rasterization_reference", "rasterization_torch",
           "voxel_scatter_mean", "voxel_scatter_mean_reference"]
