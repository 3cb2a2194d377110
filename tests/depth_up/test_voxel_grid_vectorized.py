"""The vectorized PGC against the column-loop implementation it replaced (values, gradients).

``depth_up/_loop_pgc.py`` is the previous implementation, kept verbatim as the reference: the
vectorized traversal evaluates the same segments with the same arithmetic, so the grids and
gradients must agree to rounding (float64, ``atol = 1e-12``) and have the same support. The
scenes cover the edge cases of the traversal: rays parallel to axes and lying on voxel
planes, pixels without an estimate, rays that leave (or never meet) the grid, batches with a
camera per frame, tiny sigmas, and chunks of every size.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from depth_up import _loop_pgc as loop
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils._python_dispatch import TorchDispatchMode

from hcp.depth_up import probabilistic_voxel_grid


def random_camera(rng, height, width, target):
    """Random intrinsics and a random pose looking at ``target`` from about 2.5 m."""
    intrinsics = (rng.uniform(2, 8), rng.uniform(2, 8), rng.uniform(0, width),
                  rng.uniform(0, height))
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = target - rotation @ np.array([0.0, 0.0, 2.5]) + rng.normal(size=3) * 0.3
    return intrinsics, pose


def scene(seed, height=9, width=11, batch=None, sigma_range=(0.02, 1.5)):
    """Random maps with every kind of pixel: usable, no estimate, far beyond the grid."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(4, 10, 3))
    frames = 1 if batch is None else batch
    voxel_size = float(rng.uniform(0.4, 0.8))
    origin = rng.normal(size=3)
    centre = origin + np.array(shape) * voxel_size / 2
    cameras = [random_camera(rng, height, width, centre) for _ in range(frames)]
    mean = rng.uniform(0.3, 5.0, (frames, height, width))
    sigma = rng.uniform(*sigma_range, (frames, height, width))
    bad = rng.random((frames, height, width))
    mean[bad < 0.04] = 0.0
    mean[(bad >= 0.04) & (bad < 0.06)] = -1.0
    mean[(bad >= 0.06) & (bad < 0.08)] = np.nan
    sigma[(bad >= 0.08) & (bad < 0.10)] = 0.0
    sigma[(bad >= 0.10) & (bad < 0.12)] = np.inf
    mean[(bad >= 0.12) & (bad < 0.15)] = 40.0  # beyond the grid
    intrinsics = torch.tensor([c[0] for c in cameras])
    poses = torch.tensor(np.stack([c[1] for c in cameras]))
    if batch is None:
        mean, sigma, intrinsics, poses = mean[0], sigma[0], intrinsics[0], poses[0]
    return (torch.tensor(mean), torch.tensor(sigma)), (intrinsics, poses, tuple(origin),
                                                       voxel_size, shape)


def both(maps, camera, **kwargs):
    new = probabilistic_voxel_grid(*maps, *camera, **kwargs)
    old_kwargs = {key: value for key, value in kwargs.items() if key != "crossing_chunk"}
    old = loop.probabilistic_voxel_grid(*maps, *camera, **old_kwargs)
    return new, old


def assert_same_grid(new, old, atol=1e-12):
    assert new.shape == old.shape and new.dtype == old.dtype
    torch.testing.assert_close(new, old, rtol=0, atol=atol)
    assert torch.equal(new > 0, old > 0)  # the same support


def gradients(function, maps, camera, weights, **kwargs):
    mean, sigma = (m.clone().requires_grad_(True) for m in maps)
    (function(mean, sigma, *camera, **kwargs) * weights).sum().backward()
    return mean.grad, sigma.grad


# ----------------------------------------------------------------------------- values
@pytest.mark.parametrize("seed", range(6))
def test_grid_equals_the_loop_implementation(seed):
    maps, camera = scene(seed)
    new, old = both(maps, camera)
    assert float(old.sum()) > 1.0
    assert_same_grid(new, old)


def test_batch_with_a_camera_per_frame_equals_the_loop_implementation():
    maps, camera = scene(40, batch=3)
    new, old = both(maps, camera)
    assert new.shape[0] == 3 and all(float(frame.sum()) > 0.5 for frame in old)
    assert_same_grid(new, old)


def test_axis_parallel_rays_on_voxel_planes_equal_the_loop_implementation():
    # identity pose, integer principal point, camera on a voxel corner: whole rows and
    # columns of rays have b_x = 0 or b_y = 0 and run on the planes between voxels
    rng = np.random.default_rng(3)
    mean = torch.tensor(rng.uniform(0.5, 4.0, (7, 9)))
    sigma = torch.tensor(rng.uniform(0.01, 1.0, (7, 9)))
    camera = ((3.0, 3.0, 4.0, 3.0), torch.eye(4, dtype=torch.float64), (-1.0, -0.75, 0.0),
              0.25, (8, 6, 20))
    new, old = both((mean, sigma), camera)
    assert float(old.sum()) > 5.0
    assert_same_grid(new, old)


def test_camera_outside_the_grid_and_rays_that_miss_it():
    # the grid lies off to the side: some rays enter and leave it through its sides, most
    # never meet it
    rng = np.random.default_rng(5)
    mean = torch.tensor(rng.uniform(1.0, 12.0, (10, 12)))
    sigma = torch.tensor(rng.uniform(0.1, 3.0, (10, 12)))
    camera = ((4.0, 4.0, 6.0, 5.0), torch.eye(4, dtype=torch.float64), (0.5, -1.0, 3.0), 0.3,
              (6, 7, 12))
    new, old = both((mean, sigma), camera)
    assert 0.5 < float(old.sum())
    assert_same_grid(new, old)


def test_tiny_sigma_equals_the_loop_implementation_and_the_binary_grid():
    maps, camera = scene(8, sigma_range=(1e-9, 1e-8))
    new, old = both(maps, camera)
    assert_same_grid(new, old)
    mean = maps[0]
    binary = loop.binary_voxel_grid(mean, *camera)
    assert float(binary.sum()) > 5
    # a point within 1e-7 of a plane may land on either side; elsewhere the grids agree
    assert float((new - binary).abs().sum()) <= 2.0


@pytest.mark.parametrize("ray_chunk, crossing_chunk", [(11, 7), (23, 1), (200, 64)])
def test_chunks_of_every_size_equal_the_loop_implementation(ray_chunk, crossing_chunk):
    maps, camera = scene(9, batch=2)
    new = probabilistic_voxel_grid(*maps, *camera, ray_chunk=ray_chunk,
                                   crossing_chunk=crossing_chunk)
    old = loop.probabilistic_voxel_grid(*maps, *camera)
    assert_same_grid(new, old)


def test_float32_equals_the_loop_implementation_in_float32():
    maps, camera = scene(10)
    maps = tuple(m.float() for m in maps)
    new, old = both(maps, camera)
    assert new.dtype == torch.float32
    torch.testing.assert_close(new, old, rtol=0, atol=1e-6)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), truncate=st.floats(0.5, 5.0),
       crossing_chunk=st.integers(1, 300))
def test_equals_the_loop_implementation_for_any_scene(seed, truncate, crossing_chunk):
    maps, camera = scene(seed, height=4, width=5)
    new = probabilistic_voxel_grid(*maps, *camera, truncate=truncate,
                                   crossing_chunk=crossing_chunk)
    old = loop.probabilistic_voxel_grid(*maps, *camera, truncate=truncate)
    assert_same_grid(new, old)


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("seed, truncate", [(0, 4.0), (1, 1.5), (2, 0.7)])
def test_gradients_equal_the_loop_implementation(seed, truncate):
    # random weights on the voxels: every voxel's gradient path is checked, not only the sum;
    # small truncations make the window ends d ± kσ cut many voxels
    maps, camera = scene(seed + 20, batch=2, sigma_range=(0.05, 1.0))
    weights = torch.tensor(np.random.default_rng(seed).normal(size=(2, *camera[4])))
    new = gradients(probabilistic_voxel_grid, maps, camera, weights, truncate=truncate,
                    crossing_chunk=50)
    old = gradients(loop.probabilistic_voxel_grid, maps, camera, weights, truncate=truncate)
    for got, expected in zip(new, old, strict=True):
        assert float(expected.abs().sum()) > 0
        torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)
        assert torch.isfinite(got).all()


# ----------------------------------------------------------------------------- launches
class _Counter(TorchDispatchMode):
    """Counts ATen operations and reads of tensor data by the host (on any device)."""

    _FREE = {"empty", "empty_strided", "view", "_unsafe_view", "as_strided", "expand",
             "slice", "select", "unbind", "split", "split_with_sizes", "t", "transpose",
             "unsqueeze", "squeeze", "permute", "detach", "alias", "reshape", "lift_fresh"}

    def __init__(self):
        super().__init__()
        self.ops = 0
        self.reads = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        if name == "_local_scalar_dense":
            self.reads += 1
        elif name not in self._FREE:
            self.ops += 1
        return func(*args, **(kwargs or {}))


def _count(maps, camera, backward=False, backend="auto"):
    counter = _Counter()
    original = torch.Tensor.tolist
    reads = []

    def tolist(self):  # not dispatched on the CPU: count it here
        reads.append(1)
        return original(self)

    mean, sigma = (m.clone().requires_grad_(backward) for m in maps)
    torch.Tensor.tolist = tolist
    try:
        with counter:
            grid = probabilistic_voxel_grid(mean, sigma, *camera, backend=backend)
            if backward:
                grid.sum().backward()
    finally:
        torch.Tensor.tolist = original
    return counter.ops, counter.reads + len(reads)


@pytest.mark.parametrize("backend", ["eager", "fused"])
def test_number_of_operations_does_not_grow_with_the_image(backend):
    # the operations per call depend on the number of chunks, not on rays or crossings
    maps, camera = scene(11, height=6, width=8)
    bigger_maps, bigger_camera = scene(11, height=24, width=32)
    small, big = (_count(maps, camera, backend=backend),
                  _count(bigger_maps, bigger_camera, backend=backend))
    assert small == big
    ops, reads = small
    assert ops <= 250 and reads == 1  # one read: the number of pieces (with the checks)
    backward_ops, backward_reads = _count(maps, camera, backward=True, backend=backend)
    assert backward_ops - ops <= 300 and backward_reads == 2


@pytest.mark.parametrize("backend", ["eager", "fused"])
def test_a_batch_costs_no_more_operations_than_one_frame(backend):
    single, camera = scene(12, height=6, width=8)
    batch, batch_camera = scene(12, height=6, width=8, batch=6)
    (batch_ops, batch_reads), (single_ops, single_reads) = (
        _count(batch, batch_camera, backend=backend), _count(single, camera, backend=backend))
    assert batch_reads == single_reads == 1
    assert batch_ops <= single_ops + 10  # per-frame cameras: a few more small operations
    assert math.isfinite(float(probabilistic_voxel_grid(*batch, *batch_camera).sum()))
