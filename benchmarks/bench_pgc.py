"""Speed of the probabilistic voxel grid (PGC, Eq. 1) on a KITTI-size frame.

Compares, in the same run and on the same frame:

* ``probabilistic_voxel_grid`` (our traversal, no gradient) with its default
  ``backend="auto"`` (on a CPU with a C compiler: the fused C kernel) and with
  ``backend="eager"`` (torch operations only, what a GPU runs),
* the floor: one ``torch.special.ndtr`` over the N ray-voxel crossings PGC evaluates plus one
  ``index_add_`` of N values into the grid at PGC's own voxel indices (the work no
  implementation of Eq. 1 can avoid),
* the same floor with ``torch.erfc`` in place of ``ndtr`` (PGC evaluates Φ through ``erfc``,
  which is vectorized on CPU; ``ndtr`` is not and is several times slower),
* ``binary_voxel_grid`` (the VoxFormer-style baseline),

at torch's default number of CPU threads and at one thread; then PGC at both thread counts
while one busy process (a Python busy loop) shares the cores (the *loaded* row), a batch of 6
frames against 6 single frames, and the forward and backward kernel-launching operations and
host-device synchronizations of one call (see :func:`count_operations`).

Run ``python benchmarks/bench_pgc.py`` (add ``--quick`` for a 1/4-size frame, ``--json PATH``
to write the measured numbers, ``--device cuda`` to time a GPU only). ``report(result)`` turns
the ``--json`` dict into the markdown section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from _common import markdown_table, write_json

# torch is imported where it is used, so that importing this module for report() (the
# benchmark runner and its test) stays cheap.
if TYPE_CHECKING:
    import torch

#: KITTI odometry sequence 08, camera 2 (P2).
KITTI_INTRINSICS = (707.0912, 707.0912, 601.8873, 183.1104)
KITTI_SIZE = (376, 1241)  # (H, W)
GRID_SHAPE = (256, 256, 32)
VOXEL_SIZE = 0.2
GRID_ORIGIN = (0.0, -25.6, -2.0)


def camera_to_velodyne() -> torch.Tensor:
    """Camera (x right, y down, z forward) to velodyne (x forward, y left, z up), KITTI-like.

    The camera sits 0.27 m ahead of and 0.08 m below the sensor, i.e. about 1.65 m above the
    ground, which is near z = -1.73 m in the grid (velodyne) frame.
    """
    import torch

    transform = torch.eye(4, dtype=torch.float64)
    transform[:3, :3] = torch.tensor(
        [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64
    )
    transform[:3, 3] = torch.tensor([0.27, 0.0, -0.08], dtype=torch.float64)
    return transform


def synthetic_frame(
    height: int, width: int, intrinsics: tuple[float, float, float, float], seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A road scene's depth map: ground below the horizon, facades above, depths in 2-50 m.

    sigma grows with depth from 0.05 m (at 2 m) to 2 m (at 50 m), times a random factor in
    [0.75, 1.25], then clipped to [0.05, 2].
    """
    import torch

    fx, fy, cx, cy = intrinsics
    generator = torch.Generator().manual_seed(seed)
    rows = torch.arange(height, dtype=torch.float64)[:, None]
    columns = torch.arange(width, dtype=torch.float64)[None, :]
    camera_height = 1.65
    below = rows - cy
    ground = torch.where(below > 0, camera_height * fy / below.clamp_min(1e-9), math.inf)
    wave = torch.sin(columns / 97.0 + 0.3 * torch.cos(columns / 23.0))
    facade = 12.0 + 30.0 * (0.5 + 0.5 * wave)
    lateral = (columns - cx).abs() / fx  # facades come closer towards the image sides
    facade = facade / (1.0 + 1.5 * lateral)
    depth = torch.minimum(ground, facade.expand(height, width))
    depth = depth + 0.3 * torch.rand(height, width, generator=generator, dtype=torch.float64)
    depth = depth.clamp(2.0, 50.0)
    spread = 0.05 + (2.0 - 0.05) * (depth - 2.0) / 48.0
    jitter = torch.rand(height, width, generator=generator, dtype=torch.float64)
    spread = spread * (0.75 + 0.5 * jitter)
    return depth.float(), spread.clamp(0.05, 2.0).float()


def interleaved_medians(
    functions: dict[str, Callable[[], object]], repeats: int, sync: Callable[[], None],
    warm_up: bool = True,
) -> dict[str, float]:
    """Median wall and CPU (this thread) time of each function, as ``name`` / ``name_cpu``.

    Calls alternate between the functions so that changes in machine load hit all alike;
    the CPU time is steadier than the wall time on a shared machine. ``warm_up=False`` skips
    the untimed first call (for functions that earlier rows have already run).
    """
    wall: dict[str, list[float]] = {name: [] for name in functions}
    cpu: dict[str, list[float]] = {name: [] for name in functions}
    if warm_up:
        for function in functions.values():
            function()
    sync()
    for _ in range(repeats):
        for name, function in functions.items():
            start, start_cpu = time.perf_counter(), time.thread_time()
            function()
            sync()
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.thread_time() - start_cpu)
    medians = {name: statistics.median(values) for name, values in wall.items()}
    medians.update({f"{name}_cpu": statistics.median(values) for name, values in cpu.items()})
    return medians


#: ATen operations that launch no kernel: views and other metadata changes, allocations
#: without a fill, ``lift_fresh`` (a tensor made from Python data; counted as a copy) and
#: ``_local_scalar_dense`` (a read of one value; counted as a synchronization).
NO_KERNEL = frozenset({
    "_local_scalar_dense", "alias", "as_strided", "detach", "empty", "empty_like",
    "empty_strided", "expand",
    "lift_fresh", "new_empty", "new_empty_strided", "permute", "reshape", "select", "slice",
    "split", "split_with_sizes", "squeeze", "t", "transpose", "unbind", "unfold", "unsqueeze",
    "view", "view_as", "_reshape_alias", "_unsafe_view", "resize_",
})

#: Operations that make the host wait for the device: reads of device data and outputs whose
#: size depends on device data.
READS = frozenset({"_local_scalar_dense", "nonzero", "masked_select", "_unique", "_unique2",
                   "unique_consecutive", "unique_dim", "bincount"})


def count_operations(function: Callable[[], object]) -> dict[str, Any]:
    """Kernel-launching ATen operations and host-device synchronizations of ``function()``.

    Counted with a ``TorchDispatchMode``, so only what reaches the dispatcher: every ATen
    operation except those in :data:`NO_KERNEL` counts as one launch (an in-place or ``out=``
    operation too), and so does each call of the fused PGC kernel (``by_operation``:
    ``"fused_kernel"``), which is not an ATen operation. Synchronizations: each operation in
    :data:`READS` (``.item()``, ``bool(tensor)`` and ``int(tensor)`` dispatch
    ``_local_scalar_dense``), ``repeat_interleave``
    without ``output_size``, each ``Tensor.tolist()`` (patched for the call: on the CPU it
    does not dispatch), each copy from the host to another device that is not
    ``non_blocking`` and each copy from a device to the host, and each ``lift_fresh`` (a
    tensor built from Python data, which on a GPU is a blocking host-to-device copy) on a
    CPU run. Run it at one thread: the count does not depend on the thread count, but
    nothing else runs in parallel then.

    Examples
    --------
    >>> import torch
    >>> x = torch.arange(6.0)
    >>> counts = count_operations(lambda: float((x * 2).sum()))
    >>> counts["operations"], counts["synchronizations"]
    (2, 1)
    """
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    counts: dict[str, Any] = {"operations": 0, "synchronizations": 0, "by_operation": {}}

    def read() -> None:
        counts["synchronizations"] += 1

    class Counter(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001
            kwargs = kwargs or {}
            name = func.__name__.split(".")[0]
            result = func(*args, **kwargs)
            if name not in NO_KERNEL:
                counts["operations"] += 1
                counts["by_operation"][name] = counts["by_operation"].get(name, 0) + 1
            if name in READS or (name == "repeat_interleave"
                                 and kwargs.get("output_size") is None):
                read()
            elif name == "lift_fresh" and result.device.type == "cpu":
                read()
            elif name in ("_to_copy", "copy_"):
                source = args[1] if name == "copy_" else args[0]
                target = args[0] if name == "copy_" else result
                blocking = not (kwargs.get("non_blocking") or (name == "copy_"
                                                              and len(args) > 2 and args[2]))
                if isinstance(source, torch.Tensor) and source.device != target.device and (
                        target.device.type == "cpu" or blocking):
                    read()
            return result

    original = torch.Tensor.tolist

    def tolist(self):  # noqa: ANN001, ANN202
        if self.device.type == "cpu":  # a GPU tensor dispatches its copy to the host
            read()
        return original(self)

    # the fused kernel's calls (ctypes, not ATen) count as launches too
    from hcp.depth_up import _fused

    methods = {name: getattr(_fused.Kernel, name) for name in ("traverse", "pieces")}

    def launch(method):  # noqa: ANN001, ANN202
        def counted(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            counts["operations"] += 1
            counts["by_operation"]["fused_kernel"] = (
                counts["by_operation"].get("fused_kernel", 0) + 1)
            return method(*args, **kwargs)
        return counted

    torch.Tensor.tolist = tolist
    for name, method in methods.items():
        setattr(_fused.Kernel, name, launch(method))
    try:
        with Counter():
            function()
    finally:
        torch.Tensor.tolist = original
        for name, method in methods.items():
            setattr(_fused.Kernel, name, method)
    return counts


def cuda_synchronizations(function: Callable[[], object]) -> int:
    """Synchronizations CUDA's sync debug mode reports during ``function()``."""
    import warnings

    import torch

    torch.cuda.synchronize()
    previous = torch.cuda.get_sync_debug_mode()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            function()
        finally:
            torch.cuda.set_sync_debug_mode(previous)
    return sum("synchroniz" in str(warning.message) for warning in caught)


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run the block at ``threads`` torch CPU threads (the benchmark's, not the library's)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@contextlib.contextmanager
def busy_process() -> Iterator[int]:
    """One co-running busy process (a Python busy loop) for the block; yields its pid."""
    process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it start spinning
        yield process.pid
    finally:
        process.kill()
        process.wait()


def _default_backend(maps: torch.Tensor) -> str:
    """What ``backend="auto"`` runs on these maps: ``"fused"`` or ``"eager"``."""
    from hcp.depth_up import voxel_grid

    return "eager" if voxel_grid._fused_kernel("auto", maps, 1) is None else "fused"


def run(device: torch.device, quick: bool, repeats: int, threads: list[int]
        ) -> dict[str, Any]:
    """PGC, its floors and the binary grid on one frame, per thread count, and the extra rows.

    Returns ``{"threads": {n: timings}, "loaded": ..., "batch": ..., "counts": ...}`` plus the
    frame's sizes; on CUDA ``threads`` holds one entry, keyed ``"gpu"``, and there is no
    loaded row.
    """
    import torch

    from hcp.depth_up import binary_voxel_grid, probabilistic_voxel_grid, ray_voxel_crossings

    height, width = KITTI_SIZE
    fx, fy, cx, cy = KITTI_INTRINSICS
    if quick:
        height, width = height // 2, width // 2
        fx, fy, cx, cy = fx / 2, fy / 2, cx / 2, cy / 2
    intrinsics = (fx, fy, cx, cy)
    mean, sigma = synthetic_frame(height, width, intrinsics)
    mean, sigma = mean.to(device), sigma.to(device)
    transform = camera_to_velodyne().to(device)
    arguments = (intrinsics, transform, GRID_ORIGIN, VOXEL_SIZE, GRID_SHAPE)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    crossings = ray_voxel_crossings(mean, sigma, *arguments)
    n_crossings = crossings.voxel.numel()
    # The floor works on PGC's own voxel indices and standardized segment ends.
    ray = crossings.ray
    values = (crossings.z_end - mean.reshape(-1)[ray]) / sigma.reshape(-1)[ray]
    index = crossings.voxel
    grid = torch.zeros(math.prod(GRID_SHAPE), dtype=mean.dtype, device=device)
    del crossings, ray

    def floor_ndtr() -> None:
        grid.index_add_(0, index, torch.special.ndtr(values))

    def floor_erfc() -> None:
        grid.index_add_(0, index, torch.erfc(values), alpha=0.5)

    def pgc() -> object:
        return probabilistic_voxel_grid(mean, sigma, *arguments)

    def pgc_eager() -> object:
        return probabilistic_voxel_grid(mean, sigma, *arguments, backend="eager")

    functions = {"pgc": pgc, "pgc_eager": pgc_eager, "floor": floor_ndtr,
                 "floor_erfc": floor_erfc, "binary": lambda: binary_voxel_grid(mean, *arguments)}
    measured: dict[str, Any] = {"threads": {}, "backend": _default_backend(mean)}
    if device.type == "cuda":
        measured["threads"]["gpu"] = interleaved_medians(functions, repeats, sync)
    else:
        for count in threads:
            with torch_threads(count):
                measured["threads"][str(count)] = interleaved_medians(functions, repeats, sync)

    few = max(1, min(repeats, 3))
    if device.type == "cpu" and threads[0] > 1:
        with busy_process():
            loaded = {}
            for count in threads:
                with torch_threads(count):
                    loaded[str(count)] = interleaved_medians(
                        {"pgc": pgc, "pgc_eager": pgc_eager}, few, sync, warm_up=False)
        measured["loaded"] = loaded

    frames = [synthetic_frame(height, width, intrinsics, seed) for seed in range(6)]
    batch_mean = torch.stack([frame[0] for frame in frames]).to(device)
    batch_sigma = torch.stack([frame[1] for frame in frames]).to(device)
    with torch_threads(threads[0]):
        # The batch has not run before (its buffers are new): it gets a warm-up of its own,
        # and as many repeats as the idle rows, since its goal (no worse per frame) is a ratio
        # near 1 that 3 noisy repeats cannot settle.
        probabilistic_voxel_grid(batch_mean, batch_sigma, *arguments)
        batch = interleaved_medians(
            {"batch": lambda: probabilistic_voxel_grid(batch_mean, batch_sigma, *arguments),
             "single": pgc}, repeats, sync, warm_up=False)
    batch["frames"] = 6
    measured["batch"] = batch

    def backward() -> None:
        output.sum().backward()

    with torch_threads(1):
        forward = count_operations(pgc)
        forward_eager = count_operations(pgc_eager)
        grad_mean, grad_sigma = mean.clone().requires_grad_(), sigma.clone().requires_grad_()
        output = probabilistic_voxel_grid(grad_mean, grad_sigma, *arguments)
        backward_counts = count_operations(backward)
        batched = count_operations(
            lambda: probabilistic_voxel_grid(batch_mean, batch_sigma, *arguments))
    counts = {
        "forward_operations": forward["operations"],
        "forward_synchronizations": forward["synchronizations"],
        "backward_operations": backward_counts["operations"],
        "backward_synchronizations": backward_counts["synchronizations"],
        "batch_operations_per_frame": batched["operations"] / 6,
        "batch_synchronizations_per_frame": batched["synchronizations"] / 6,
        "forward_operations_eager": forward_eager["operations"],
        "forward_synchronizations_eager": forward_eager["synchronizations"],
        "forward_fused_kernel_calls": forward["by_operation"].get("fused_kernel", 0),
    }
    if device.type == "cuda":
        counts["cuda_sync_debug_forward"] = cuda_synchronizations(pgc)
    measured["counts"] = counts

    result = pgc()
    measured.update(
        pixels=height * width,
        crossings=n_crossings,
        occupied=float((result > 0.5).sum()),
        nonzero=float((result > 0).sum()),
    )
    return measured


TIMED = ("pgc", "floor", "floor_erfc", "binary")
#: Timed in newer runs only (``report`` reads older JSON without them).
OPTIONAL = ("pgc_eager",)


def _met(ok: bool) -> str:
    return "met" if ok else "**not met**"


def _rows(result: dict) -> list[tuple[str, dict[str, float]]]:
    """(label, timings with plain keys) per device, thread count and clock."""
    rows = []
    for device, measured in result["devices"].items():
        for threads, t in measured["threads"].items():
            clocks = ["", "_cpu"] if device == "cpu" else [""]
            for clock in clocks:
                where = f"{device}, {threads} thread{'s' if threads != '1' else ''}"
                if device != "cpu":
                    where = device
                label = where + (", CPU time of the thread" if clock else ", wall")
                timings = {name: t[name + clock] for name in TIMED}
                timings.update({name: t[name + clock] for name in OPTIONAL
                                if name + clock in t})
                rows.append((label, timings))
    return rows


def report(result: dict) -> str:
    """The markdown section of RESULTS.md for one ``bench_pgc`` result dict.

    Examples
    --------
    >>> t = {"pgc": 0.3, "floor": 0.1, "floor_erfc": 0.05, "binary": 0.03}
    >>> t.update({f"{k}_cpu": v for k, v in t.items()})
    >>> cpu = {"threads": {"2": t, "1": t}, "pixels": 4, "crossings": 10, "occupied": 1.0,
    ...        "nonzero": 2.0, "loaded": {"2": {"pgc": 0.5}, "1": {"pgc": 0.4}},
    ...        "batch": {"batch": 1.5, "single": 0.3, "frames": 6},
    ...        "counts": {"forward_operations": 200, "forward_synchronizations": 1,
    ...                   "backward_operations": 300, "backward_synchronizations": 1,
    ...                   "batch_operations_per_frame": 60.0,
    ...                   "batch_synchronizations_per_frame": 1.0}}
    >>> result = {"args": {"quick": False, "repeats": 5, "threads": [2, 1]},
    ...           "devices": {"cpu": cpu}, "grid_shape": [256, 256, 32], "voxel_size": 0.2,
    ...           "frame": [376, 1241]}
    >>> text = report(result)
    >>> "cpu, 2 threads, wall: PGC / floor **3.00×** (target ≤ 3 at the default" in text
    True
    >>> "2 threads / 1 thread **1.25×** (target ≤ 2: met)" in text
    True
    """
    args = result["args"]
    height, width = result["frame"]
    grid = " × ".join(str(n) for n in result["grid_shape"])
    first = next(iter(result["devices"].values()))
    backend = first.get("backend", "eager")
    eager_rows = all("pgc_eager" in t for _, t in _rows(result))
    table = []
    for label, t in _rows(result):
        row = [label, f"{1e3 * t['pgc']:.1f}", f"{1e3 * t['floor']:.1f}",
               f"{t['pgc'] / t['floor']:.2f}"]
        if eager_rows:
            row += [f"{1e3 * t['pgc_eager']:.1f}", f"{t['pgc_eager'] / t['floor']:.2f}"]
        row += [f"{1e3 * t['floor_erfc']:.1f}", f"{t['pgc'] / t['floor_erfc']:.2f}",
                f"{1e3 * t['binary']:.1f}", f"{t['pgc'] / t['binary']:.1f}"]
        table.append(row)
    header = ["device / clock", "PGC ms", "floor ms", "PGC / floor"]
    if eager_rows:
        header += ["PGC eager ms", "eager / floor"]
    header += ["erfc floor ms", "PGC / erfc floor", "binary ms", "PGC / binary"]
    threads = args["threads"]
    lines = [
        "### PGC vs binary voxelization (`bench_pgc.py`)",
        "",
        f"A {width} × {height} depth frame (KITTI seq-08 intrinsics"
        f"{', halved: --quick' if args['quick'] else ''}) into a {grid} grid at "
        f"{result['voxel_size']} m, σ̂ 0.05–2 m: {int(first['crossings']):,} ray–voxel "
        f"crossings. Torch CPU threads: {threads[0]} (torch's default here) and 1; medians of "
        f"{args['repeats']} interleaved repeats after a warm-up (the loaded row: "
        f"at most 3, without a warm-up of its own). The floor is one `ndtr` over the "
        f"crossings plus one `index_add_`; the erfc floor uses `erfc` instead of `ndtr`. "
        f"PGC: the default options (`backend='auto'`, which ran the **{backend}** "
        f"traversal on the CPU here)"
        + ("; PGC eager: `backend='eager'` (torch operations only, what a GPU runs)."
           if eager_rows else "."),
        "",
        markdown_table(header, table),
        "",
    ]
    default = str(threads[0])
    for label, t in _rows(result):
        ratio = t["pgc"] / t["floor"]
        target = (f" (target ≤ 3 at the default thread count: "
                  f"{'met' if ratio <= 3 else '**not met**'})"
                  if label.startswith(f"cpu, {default} thread") or not label.startswith("cpu")
                  else "")
        eager = (f"; backend='eager': {t['pgc_eager'] / t['floor']:.2f}×"
                 if "pgc_eager" in t else "")
        lines.append(f"* {label}: PGC / floor **{ratio:.2f}×**{target}, PGC / binary "
                     f"{t['pgc'] / t['binary']:.1f}×{eager}")
    for device, measured in result["devices"].items():
        loaded = measured.get("loaded")
        if loaded and len(loaded) > 1:
            many, one = loaded[default]["pgc"], loaded["1"]["pgc"]
            idle = measured["threads"]["1"]["pgc"]
            lines.append(
                f"* {device}, one busy process beside it (loaded): PGC {1e3 * many:.1f} ms at "
                f"{default} threads, {1e3 * one:.1f} ms at 1 thread: {default} threads / 1 "
                f"thread **{many / one:.2f}×** (target ≤ 2: {_met(many / one <= 2)}); "
                f"against one thread without it ({1e3 * idle:.1f} ms) "
                f"{many / idle:.2f}× at {default} threads, {one / idle:.2f}× at 1 thread"
                + (f"; backend='eager': {1e3 * loaded[default]['pgc_eager']:.1f} ms / "
                   f"{1e3 * loaded['1']['pgc_eager']:.1f} ms = "
                   f"{loaded[default]['pgc_eager'] / loaded['1']['pgc_eager']:.2f}×"
                   if "pgc_eager" in loaded["1"] else ""))
        batch = measured["batch"]
        per_frame = batch["batch"] / batch["frames"]
        ratio = per_frame / batch["single"]
        lines.append(
            f"* {device}, a batch of {batch['frames']} frames: {1e3 * per_frame:.1f} ms per "
            f"frame against {1e3 * batch['single']:.1f} ms for one frame alone "
            f"(**{ratio:.2f}×**, target ≤ 1, no worse per frame: {_met(ratio <= 1)})"
            + (f"; CPU time of the calling thread {1e3 * batch['batch_cpu'] / batch['frames']:.1f}"
               f" ms against {1e3 * batch['single_cpu']:.1f} ms "
               f"({batch['batch_cpu'] / batch['frames'] / batch['single_cpu']:.2f}×)"
               if "batch_cpu" in batch else ""))
        c = measured["counts"]
        batch_no_worse = (c["batch_operations_per_frame"] <= c["forward_operations"]
                          and c["batch_synchronizations_per_frame"]
                          <= c["forward_synchronizations"])
        lines.append(
            f"* {device}, one forward call: **{c['forward_operations']}** kernel-launching "
            f"operations (target ≤ 300: {_met(c['forward_operations'] <= 300)}) and "
            f"**{c['forward_synchronizations']}** host-device synchronizations (target ≤ 2: "
            f"{_met(c['forward_synchronizations'] <= 2)}); backward "
            f"**{c['backward_operations']}** operations (target ≤ 600: "
            f"{_met(c['backward_operations'] <= 600)}), "
            f"{c['backward_synchronizations']} synchronizations; a batch of 6: "
            f"{c['batch_operations_per_frame']:.1f} operations and "
            f"{c['batch_synchronizations_per_frame']:.2f} synchronizations per frame "
            f"(target: no more than one frame alone: "
            f"{_met(batch_no_worse)})"
            + (f"; of the forward operations {c['forward_fused_kernel_calls']} are calls of the "
               f"fused kernel; backend='eager': {c['forward_operations_eager']} operations, "
               f"{c['forward_synchronizations_eager']} synchronizations"
               if "forward_operations_eager" in c else "")
            + (f"; CUDA sync debug mode: {c['cuda_sync_debug_forward']} synchronizations"
               if "cuda_sync_debug_forward" in c else ""))
    lines.append(f"* voxels with M_p > 0: {int(first['nonzero']):,}, with M_p > 0.5: "
                 f"{int(first['occupied']):,} (PGC and the binary grid compute different "
                 f"things, so there are no sets to compare)")
    if "cuda" not in result["devices"]:
        lines.append("* no CUDA device in this run")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Parse the arguments, time each device, print the table and optionally write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="half-resolution frame")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads of the default rows (default: torch's default)")
    parser.add_argument("--device", choices=["all", "cpu", "cuda"], default="all",
                        help="'all': the CPU, and CUDA when available")
    parser.add_argument("--json", help="also write the measured results to this JSON file")
    args = parser.parse_args(argv)
    import torch

    default_threads = args.threads or torch.get_num_threads()
    threads = [default_threads, 1] if default_threads > 1 else [1]
    devices = []
    if args.device in ("all", "cpu"):
        devices.append(torch.device("cpu"))
    if args.device == "cuda" or (args.device == "all" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            parser.error("--device cuda: torch.cuda.is_available() is False")
        devices.append(torch.device("cuda"))
    print(f"grid {GRID_SHAPE} at {VOXEL_SIZE} m, CPU threads {threads}, median of "
          f"{args.repeats}; 'thr': CPU time of this thread, else wall time")
    print(f"{'device':<16}{'pixels':>7}{'crossings N':>13}{'PGC ms':>9}{'floor ms':>10}"
          f"{'PGC/floor':>11}{'erfc floor ms':>15}{'PGC/erfc':>10}{'binary ms':>11}"
          f"{'PGC/binary':>12}{'eager ms':>10}{'eager/floor':>13}")
    measured: dict[str, dict[str, Any]] = {}
    for device in devices:
        t = run(device, args.quick, args.repeats, threads)
        measured[device.type] = t
        for count, timings in t["threads"].items():
            clocks = ["", "_cpu"] if device.type == "cpu" else [""]
            for clock in clocks:
                pgc, floor = timings["pgc" + clock], timings["floor" + clock]
                erfc_floor, binary = timings["floor_erfc" + clock], timings["binary" + clock]
                label = f"{device.type}/{count}{'/thr' if clock else ''}"
                print(f"{label:<16}{int(t['pixels']):>7}{int(t['crossings']):>13}"
                      f"{1e3 * pgc:>9.1f}{1e3 * floor:>10.1f}{pgc / floor:>11.2f}"
                      f"{1e3 * erfc_floor:>15.1f}{pgc / erfc_floor:>10.2f}"
                      f"{1e3 * binary:>11.1f}{pgc / binary:>12.1f}"
                      f"{1e3 * timings['pgc_eager' + clock]:>10.1f}"
                      f"{timings['pgc_eager' + clock] / floor:>13.2f}")
        if "loaded" in t:
            loaded = ", ".join(f"{n} threads {1e3 * v['pgc']:.1f} ms (eager "
                               f"{1e3 * v['pgc_eager']:.1f} ms)"
                               for n, v in t["loaded"].items())
            print(f"{device.type}: one busy process beside it: PGC {loaded}")
        print(f"{device.type}: PGC ms: backend='auto' (it ran the {t['backend']} traversal); "
              f"eager ms: backend='eager'")
        batch = t["batch"]
        print(f"{device.type}: batch of 6: {1e3 * batch['batch'] / 6:.1f} ms per frame, one "
              f"frame {1e3 * batch['single']:.1f} ms")
        print(f"{device.type}: counts {t['counts']}")
    print(f"voxels with M_p > 0: {int(t['nonzero'])}, with M_p > 0.5: {int(t['occupied'])}")
    if args.json:
        height, width = KITTI_SIZE
        frame = [height // 2, width // 2] if args.quick else [height, width]
        write_json(args.json, {
            "benchmark": "pgc",
            "args": {"quick": args.quick, "repeats": args.repeats, "threads": threads,
                     "device": args.device},
            "frame": frame, "grid_shape": list(GRID_SHAPE), "voxel_size": VOXEL_SIZE,
            "devices": measured,
        })


if __name__ == "__main__":
    main()
