"""Depth-UP: propagate depth uncertainty into occupancy networks (torch)."""

from hcp.depth_up.voxel_grid import (
    RayVoxelCrossings,
    binary_voxel_grid,
    probabilistic_voxel_grid,
    ray_voxel_crossings,
    truncation_error_bound,
)
