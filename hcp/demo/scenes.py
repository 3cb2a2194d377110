"""The demo's validation scenes: generated once in parallel, cached on disk, shared by families.

The network families differ in their frozen depth model only (``depth_error_scale``), and
``make_frame`` draws d̂ last, from its own generator ``default_rng([seed, 0xD])``. So a scene
is rendered once (image, true depth, first-hit class, labels) and each family's d̂ and true σ
are drawn from it afterwards by :func:`family_frames`, bit for bit what ``make_frame`` with
that family's error model gives.

Rendered scenes are cached one file per scene under :func:`default_cache_dir`, in a folder
named by the world's fingerprint (the SHA-256 of ``hcp/occ/synthetic``'s source) and the grid
and camera settings, so a changed world never reads an old scene. Every file is written
atomically and checked on reading (its key, seed, array names and shapes); a file that fails
any check is regenerated, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hcp.demo._render import render_scene as _render
from hcp.demo.data import FrameSet, depth_error_model, progress_bar

__all__ = ["SceneSet", "default_cache_dir", "cache_key", "load_scenes", "family_frames",
           "CACHE_VERSION"]

#: Bumped whenever the cached arrays change meaning (then every old file is ignored).
CACHE_VERSION = 1

_ARRAYS = ("image", "depth", "semantic", "labels", "visible")


@dataclass
class SceneSet:
    """Rendered scenes without a depth estimate (one entry per scene).

    Attributes
    ----------
    seeds : (N,) int64 scene seeds
    images : (N, 3, H, W) float32
    depth : (N, H, W) float64 true depth (inf where the ray leaves the grid)
    semantic : (N, H, W) uint8 class of each pixel's first hit (the depth model's regions)
    labels : (N, X, Y, Z) uint8 evaluation labels (255: never observed along the drive)
    visible : (N, X, Y, Z) bool voxels the input camera sees
    cached : int
        How many of the scenes were read from the cache (the rest were generated).
    """

    seeds: np.ndarray
    images: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    labels: np.ndarray
    visible: np.ndarray
    cached: int = 0

    def __len__(self) -> int:
        return int(self.seeds.shape[0])


def default_cache_dir() -> Path:
    """``$HCP_CACHE/demo`` if ``HCP_CACHE`` is set, else ``$XDG_CACHE_HOME/hcp/demo``
    (``~/.cache/hcp/demo``)."""
    root = os.environ.get("HCP_CACHE")
    if root:
        return Path(root).expanduser() / "demo"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg).expanduser() / "hcp" / "demo"


def cache_key(voxel_size: float, downscale: float, world: str | None = None) -> str:
    """The cache folder's name: a hash of the world's fingerprint and the grid and camera.

    Examples
    --------
    >>> cache_key(0.8, 8.0, world="a") == cache_key(0.8, 8.0, world="a")
    True
    >>> cache_key(0.8, 8.0, world="a") == cache_key(0.4, 8.0, world="a")
    False
    """
    if world is None:
        from hcp.demo.training import world_fingerprint

        world = world_fingerprint()
    text = json.dumps({"version": CACHE_VERSION, "world": world,
                       "voxel_size": float(voxel_size), "downscale": float(downscale)},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _read(path: Path, key: str, seed: int, shapes: dict | None) -> dict | None:
    """The arrays of one cached scene, or None when the file is missing, unreadable, of
    another key or seed, or shaped unlike the other scenes."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            if str(stored["key"]) != key or int(stored["seed"]) != seed:
                return None
            arrays = {name: stored[name] for name in _ARRAYS}
    except (OSError, ValueError, KeyError, EOFError, TypeError):
        return None
    except Exception:  # zipfile.BadZipFile and other decoding errors of a damaged file
        return None
    if shapes is not None and any(arrays[n].shape != shapes[n] for n in _ARRAYS):
        return None
    if arrays["semantic"].dtype != np.uint8 or arrays["depth"].dtype != np.float64:
        return None
    return arrays


def _write(path: Path, key: str, seed: int, arrays: dict) -> None:
    """Write one scene atomically (a temporary file in the same folder, then a rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez_compressed(stream, key=np.array(key), seed=np.array(seed), **arrays)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def load_scenes(seeds, voxel_size: float, downscale: float, *, workers: int = 1,
                cache: bool = True, cache_dir=None, progress: bool = False) -> SceneSet:
    """Render (or read from the cache) the scenes of ``seeds`` at one grid and camera.

    Parameters
    ----------
    seeds : sequence of int
        Scene seeds (``hcp.demo.data.frame_seeds``).
    voxel_size, downscale : float
        Grid resolution and camera downscale (a ``TrainConfig``'s).
    workers : int
        Processes rendering the scenes that are not cached (the scenes do not depend on it).
    cache : bool
        Read and write the cache; ``False`` renders every scene and leaves the cache alone.
    cache_dir : path, optional
        The cache's root (default :func:`default_cache_dir`).
    progress : bool
        A progress bar over the scenes rendered.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     first = load_scenes([1], 0.8, 16.0, cache_dir=folder)
    ...     again = load_scenes([1], 0.8, 16.0, cache_dir=folder)
    >>> first.cached, again.cached, bool((first.labels == again.labels).all())
    (0, 1, True)
    """
    seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
    if seeds.size == 0:
        raise ValueError("seeds: expected at least one scene seed, got none")
    key = cache_key(voxel_size, downscale)
    folder = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) / key
    found: dict[int, dict] = {}
    shapes = None
    if cache:
        for seed in seeds.tolist():
            arrays = _read(folder / f"{seed}.npz", key, seed, shapes)
            if arrays is not None:
                found[seed] = arrays
                shapes = shapes or {n: arrays[n].shape for n in _ARRAYS}
    missing = [s for s in dict.fromkeys(seeds.tolist()) if s not in found]
    tasks = [(s, float(voxel_size), float(downscale)) for s in missing]
    if workers > 1 and len(tasks) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
            rendered = list(progress_bar(pool.imap(_render, tasks), progress,
                                         desc="validation scenes", unit="scene",
                                         total=len(tasks)))
    else:
        rendered = [_render(t) for t in progress_bar(tasks, progress, desc="validation scenes",
                                                     unit="scene")]
    for seed, arrays in zip(missing, rendered, strict=True):
        if shapes is not None and any(arrays[n].shape != shapes[n] for n in _ARRAYS):
            raise RuntimeError(f"scene {seed}: rendered shapes differ from the cached scenes'")
        found[seed] = arrays
        if cache:
            _write(folder / f"{seed}.npz", key, seed, arrays)
    ordered = [found[s] for s in seeds.tolist()]  # np.stack below: C-ordered arrays
    return SceneSet(seeds=seeds, cached=len(seeds) - len(missing),
                    **{f"{n}s" if n == "image" else n: np.stack([a[n] for a in ordered])
                       for n in _ARRAYS})


def family_frames(scenes: SceneSet, depth_error_scale: float) -> FrameSet:
    """The scenes with one family's d̂ and true σ: for each scene,
    ``depth_error_model(depth_error_scale).sample(depth, semantic, default_rng([seed, 0xD]))``,
    the same draw as ``make_frame(seed, error_model=depth_error_model(depth_error_scale))``.

    Examples
    --------
    >>> scenes = load_scenes([1], 0.8, 16.0, cache=False)
    >>> frames = family_frames(scenes, 12.0)
    >>> tuple(frames.depth_hat.shape) == scenes.depth.shape
    True
    """
    model = depth_error_model(depth_error_scale)
    drawn = [model.sample(depth, semantic, np.random.default_rng([int(seed), 0xD]))
             for seed, depth, semantic in zip(scenes.seeds, scenes.depth, scenes.semantic,
                                               strict=True)]
    return FrameSet(
        seeds=scenes.seeds,
        images=torch.from_numpy(scenes.images),
        depth=torch.from_numpy(scenes.depth.astype(np.float32)),
        depth_hat=torch.from_numpy(np.stack([d for d, _ in drawn]).astype(np.float32)),
        sigma_true=torch.from_numpy(np.stack([s for _, s in drawn]).astype(np.float32)),
        labels=scenes.labels,
        visible=scenes.visible,
    )
