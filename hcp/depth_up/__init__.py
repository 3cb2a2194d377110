"""Depth-UP: propagate depth uncertainty into occupancy networks (needs torch).

* Direct modeling: :class:`DepthStdHead`, :class:`UncertainDepthModel`, :func:`fit_std_head`,
  :func:`gaussian_kl_loss`.
* Propagation on geometry (PGC): :func:`probabilistic_voxel_grid` (Eq. 1) and the binary
  baseline :func:`binary_voxel_grid`.
* Propagation on semantics (PSS): :class:`DepthFeatureEncoder`, :func:`fuse_depth_features`.

See ``docs/depth_up.md``.
"""

from hcp.depth_up.features import DepthFeatureEncoder, fuse_depth_features, parameter_count
from hcp.depth_up.heads import DepthStdHead, UncertainDepthModel, fit_std_head
from hcp.depth_up.loss import gaussian_kl_loss
from hcp.depth_up.voxel_grid import (
    RayVoxelCrossings,
    binary_voxel_grid,
    probabilistic_voxel_grid,
    ray_voxel_crossings,
    truncation_error_bound,
)

__all__ = [
    "DepthFeatureEncoder",
    "DepthStdHead",
    "RayVoxelCrossings",
    "UncertainDepthModel",
    "binary_voxel_grid",
    "fit_std_head",
    "fuse_depth_features",
    "gaussian_kl_loss",
    "parameter_count",
    "probabilistic_voxel_grid",
    "ray_voxel_crossings",
    "truncation_error_bound",
]
