"""Rendering one validation scene for :mod:`hcp.demo.scenes`: the task its worker processes run.

Kept apart from :mod:`hcp.demo.scenes` so that a spawned worker imports numpy and the
synthetic world only, not torch (about 2 s less start-up per worker).
"""

from __future__ import annotations

import numpy as np

__all__ = ["render_scene"]


def render_scene(task: tuple[int, float, float]) -> dict:
    """The arrays of scene ``seed`` at ``(voxel_size, downscale)`` (``task``) that the cache
    keeps: image, true depth, semantics, evaluation labels, camera visibility."""
    from hcp.occ.synthetic import make_frame

    seed, voxel_size, downscale = task
    # error_model only decides d̂, which family_frames redraws per family
    frame = make_frame(int(seed), voxel_size=voxel_size, downscale=downscale)
    # C order: the renderer's image is a transposed view, and torch's convolutions may pick
    # another kernel (other rounding) for another memory layout than the cached copy's
    return {"image": np.ascontiguousarray(frame.image, dtype=np.float32),
            "depth": np.asarray(frame.depth, dtype=np.float64),
            "semantic": np.asarray(frame.semantic, dtype=np.uint8),
            "labels": np.asarray(frame.labels_eval, dtype=np.uint8),
            "visible": np.asarray(frame.camera_seen, dtype=bool)}
