"""The kernel families. Each public op takes ``backend="auto" | "opencl" | "torch"``."""
from .cost_volume import (CostVolumeStats, inverse_depth_candidates, plane_sweep_cost_volume,
                          plane_sweep_cost_volume_reference, soft_argmax_depth)
from .voxel import VoxelGrid, voxel_scatter_mean, voxel_scatter_mean_reference

__all__ = ["CostVolumeStats", "VoxelGrid", "inverse_depth_candidates", "plane_sweep_cost_volume",
           "plane_sweep_cost_volume_reference", "soft_argmax_depth", "voxel_scatter_mean",
           "voxel_scatter_mean_reference"]
