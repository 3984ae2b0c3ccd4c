"""The kernel families. Each public op takes ``backend="auto" | "opencl" | "torch"``."""
from .cost_volume import (CostVolumeStats, inverse_depth_candidates, plane_sweep_cost_volume,
                          plane_sweep_cost_volume_reference, soft_argmax_depth)
from .rasterize import rasterization, rasterization_reference, rasterization_torch
from .sparse_conv import (KernelMap, build_kernel_map, build_kernel_map_reference,
                          kernel_map_cache, sparse_conv3d, sparse_conv3d_reference)
from .voxel import VoxelGrid, voxel_scatter_mean, voxel_scatter_mean_reference

__all__ = ["CostVolumeStats", "KernelMap", "VoxelGrid", "build_kernel_map",
           "build_kernel_map_reference", "inverse_depth_candidates", "kernel_map_cache",
           "plane_sweep_cost_volume", "plane_sweep_cost_volume_reference", "rasterization",
           "rasterization_reference", "rasterization_torch", "soft_argmax_depth",
           "sparse_conv3d", "sparse_conv3d_reference", "voxel_scatter_mean",
           "voxel_scatter_mean_reference"]
