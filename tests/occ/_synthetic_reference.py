"""A slow, obviously-correct reference shared by the synthetic world's tests."""

from __future__ import annotations

import numpy as np

from hcp.occ.synthetic import Scene


def add_facing_surfaces(scene: Scene, eye: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Occupied voxels with a face towards eye that borders a seen free voxel, one by one."""
    out = seen.copy()
    for idx in zip(*np.nonzero(scene.labels), strict=True):
        for axis in range(3):
            for direction in (-1, 1):
                nb = list(idx)
                nb[axis] += direction
                if not 0 <= nb[axis] < scene.grid_shape[axis]:
                    continue
                nb = tuple(nb)
                face = scene.origin[axis] + (idx[axis] + (direction > 0)) * scene.voxel_size
                if scene.labels[nb] == 0 and seen[nb] and (eye[axis] - face) * direction > 0:
                    out[idx] = True
    return out
