"""Speed of the probabilistic voxel grid (PGC, Eq. 1) on a KITTI-size frame.

Compares, in the same run and on the same frame:

* ``probabilistic_voxel_grid`` (our traversal, no gradient),
* the floor: one ``torch.special.ndtr`` over the N ray-voxel crossings PGC evaluates plus one
  ``index_add_`` of N values into the grid at PGC's own voxel indices (the work no
  implementation of Eq. 1 can avoid),
* the same floor with ``torch.erfc`` in place of ``ndtr`` (PGC evaluates Φ through ``erfc``,
  which is vectorized on CPU; ``ndtr`` is not and is several times slower),
* ``binary_voxel_grid`` (the VoxFormer-style baseline).

Run ``python benchmarks/bench_pgc.py`` (add ``--quick`` for a 1/4-size frame, ``--json PATH``
to write the measured numbers). ``report(result)`` turns the ``--json`` dict into the markdown
section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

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
    functions: dict[str, Callable[[], object]], repeats: int, sync: Callable[[], None]
) -> dict[str, float]:
    """Median wall and CPU (this thread) time of each function, as ``name`` / ``name_cpu``.

    Calls alternate between the functions so that changes in machine load hit all alike;
    the CPU time is steadier than the wall time on a shared machine.
    """
    wall: dict[str, list[float]] = {name: [] for name in functions}
    cpu: dict[str, list[float]] = {name: [] for name in functions}
    for function in functions.values():  # warm-up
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


def run(device: torch.device, quick: bool, repeats: int) -> dict[str, float]:
    """Medians of PGC, its two floors and the binary grid on one frame, plus its sizes."""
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

    def floor_ndtr() -> None:
        grid.index_add_(0, index, torch.special.ndtr(values))

    def floor_erfc() -> None:
        grid.index_add_(0, index, torch.erfc(values), alpha=0.5)

    timings = interleaved_medians(
        {
            "pgc": lambda: probabilistic_voxel_grid(mean, sigma, *arguments),
            "floor": floor_ndtr,
            "floor_erfc": floor_erfc,
            "binary": lambda: binary_voxel_grid(mean, *arguments),
        },
        repeats,
        sync,
    )
    result = probabilistic_voxel_grid(mean, sigma, *arguments)
    timings.update(
        pixels=height * width,
        crossings=n_crossings,
        occupied=float((result > 0.5).sum()),
        nonzero=float((result > 0).sum()),
    )
    return timings


def _rows(result: dict) -> list[tuple[str, dict[str, float]]]:
    """(clock label, timings with plain keys) per device and clock, CPU time first on CPU."""
    rows = []
    for device, t in result["devices"].items():
        clocks = ["_cpu", ""] if device == "cpu" else [""]
        for clock in clocks:
            label = {"_cpu": f"{device}, CPU time of the thread", "": f"{device}, wall"}[clock]
            rows.append((label, {name: t[name + clock]
                                 for name in ("pgc", "floor", "floor_erfc", "binary")}))
    return rows


def report(result: dict) -> str:
    """The markdown section of RESULTS.md for one ``bench_pgc`` result dict.

    Examples
    --------
    >>> t = {"pgc": 0.3, "floor": 0.1, "floor_erfc": 0.05, "binary": 0.03, "pixels": 4,
    ...      "crossings": 10, "occupied": 1.0, "nonzero": 2.0}
    >>> t.update({f"{k}_cpu": v for k, v in list(t.items())[:4]})
    >>> result = {"args": {"quick": False, "repeats": 5, "threads": 1}, "devices": {"cpu": t},
    ...           "grid_shape": [256, 256, 32], "voxel_size": 0.2, "frame": [376, 1241]}
    >>> "PGC / floor **3.00×**" in report(result)
    True
    """
    args = result["args"]
    height, width = result["frame"]
    grid = " × ".join(str(n) for n in result["grid_shape"])
    first = next(iter(result["devices"].values()))
    table = []
    for label, t in _rows(result):
        table.append([label, f"{1e3 * t['pgc']:.1f}", f"{1e3 * t['floor']:.1f}",
                      f"{t['pgc'] / t['floor']:.2f}", f"{1e3 * t['floor_erfc']:.1f}",
                      f"{t['pgc'] / t['floor_erfc']:.2f}", f"{1e3 * t['binary']:.1f}",
                      f"{t['pgc'] / t['binary']:.1f}"])
    lines = [
        "### PGC vs binary voxelization (`bench_pgc.py`)",
        "",
        f"A {width} × {height} depth frame (KITTI seq-08 intrinsics"
        f"{', halved: --quick' if args['quick'] else ''}) into a {grid} grid at "
        f"{result['voxel_size']} m, σ̂ 0.05–2 m: {int(first['crossings']):,} ray–voxel "
        f"crossings. {args['threads']} torch CPU thread(s); medians of {args['repeats']} "
        f"interleaved repeats after a warm-up. The floor is one `ndtr` over the crossings plus "
        f"one `index_add_`; the erfc floor uses `erfc` instead of `ndtr`.",
        "",
        markdown_table(["device / clock", "PGC ms", "floor ms", "PGC / floor", "erfc floor ms",
                        "PGC / erfc floor", "binary ms", "PGC / binary"], table),
        "",
    ]
    for label, t in _rows(result):
        ratio = t["pgc"] / t["floor"]
        lines.append(f"* {label}: PGC / floor **{ratio:.2f}×** (target ≤ 3: "
                     f"{'met' if ratio <= 3 else '**not met**'}), PGC / binary "
                     f"{t['pgc'] / t['binary']:.1f}×")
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
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--json", help="also write the measured results to this JSON file")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)

    devices = [torch.device("cpu")]
    if torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    header = (
        f"{'device':<9}{'pixels':>7}{'crossings N':>13}{'PGC ms':>9}{'floor ms':>10}"
        f"{'PGC/floor':>11}{'erfc floor ms':>15}{'PGC/erfc':>10}{'binary ms':>11}"
        f"{'PGC/binary':>12}"
    )
    print(f"grid {GRID_SHAPE} at {VOXEL_SIZE} m, {args.threads} CPU thread(s), "
          f"median of {args.repeats}; 'cpu/thr': CPU time of this thread, else wall time")
    print(header)
    measured: dict[str, dict[str, float]] = {}
    for device in devices:
        t = run(device, args.quick, args.repeats)
        measured[device.type] = t
        clocks = ["", "_cpu"] if device.type == "cpu" else [""]
        for clock in clocks:
            pgc, floor = t["pgc" + clock], t["floor" + clock]
            erfc_floor, binary = t["floor_erfc" + clock], t["binary" + clock]
            print(
                f"{device.type + ('/thr' if clock else ''):<9}{int(t['pixels']):>7}"
                f"{int(t['crossings']):>13}{1e3 * pgc:>9.1f}{1e3 * floor:>10.1f}"
                f"{pgc / floor:>11.2f}{1e3 * erfc_floor:>15.1f}{pgc / erfc_floor:>10.2f}"
                f"{1e3 * binary:>11.1f}{pgc / binary:>12.1f}"
            )
    print(f"voxels with M_p > 0: {int(t['nonzero'])}, with M_p > 0.5: {int(t['occupied'])}")
    if args.json:
        height, width = KITTI_SIZE
        frame = [height // 2, width // 2] if args.quick else [height, width]
        write_json(args.json, {
            "benchmark": "pgc",
            "args": {"quick": args.quick, "repeats": args.repeats, "threads": args.threads},
            "frame": frame, "grid_shape": list(GRID_SHAPE), "voxel_size": VOXEL_SIZE,
            "devices": measured,
        })


if __name__ == "__main__":
    main()
