"""Streaming HCP calibration over a folder of SemanticKITTI-size float16 volumes.

Writes ``--scans`` scans of 20 × 256 × 256 × 32 float16 probabilities (84 MB each; 50 scans ≈
4.2 GB) plus uint8 label volumes into ``--folder``, then, each in a fresh subprocess so peak
memory is measured per job:

1. reads every probability file once, whole (the baseline: bytes off the page cache / disk),
2. calibrates HCP with :func:`hcp.occ.fit_stream` (exact multi-pass selection),

and prints wall times, the ratio, the number of passes and each job's peak RSS. Target: peak
RSS of the calibration <= 1 GiB however many scans there are.

Run: ``.venv/bin/python benchmarks/bench_stream.py [--scans 50] [--folder bench_out/stream]``
(``--keep`` leaves the files for a rerun; they are made again if missing).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

K = 20
GRID = (256, 256, 32)


def make_scan(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """An occupancy-like scan: labels from the synthetic world, softmax rows favouring them."""
    from hcp.occ.synthetic import make_scene

    labels = make_scene(seed, voxel_size=0.2).labels
    rng = np.random.default_rng(seed)
    flat = labels.reshape(-1)
    probs = np.empty((K, flat.size), dtype=np.float16)
    step = 1 << 18
    for start in range(0, flat.size, step):
        y = flat[start : start + step]
        logits = rng.normal(size=(K, y.size)).astype(np.float32)
        boost = np.where(y == 0, 6.0, 2.5).astype(np.float32)
        logits[y, np.arange(y.size)] += boost * rng.uniform(0.3, 1.3, size=y.size).astype(
            np.float32)
        logits -= logits.max(axis=0)
        np.exp(logits, out=logits)
        logits /= logits.sum(axis=0)
        probs[:, start : start + step] = logits
    unseen = rng.random(flat.size) < 0.4  # like SemanticKITTI's unobserved voxels
    labels = np.where(unseen, 255, flat).astype(np.uint8).reshape(GRID)
    return probs.reshape(K, *GRID), labels


def write_folder(folder: Path, n_scans: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    for i in tqdm(range(n_scans), desc="writing scans", unit="scan"):
        probs_path, label_path = folder / f"{i:06d}.npy", folder / f"{i:06d}_labels.npy"
        if probs_path.exists() and label_path.exists():
            continue
        probs, labels = make_scan(i)
        np.save(probs_path, probs)
        np.save(label_path, labels)


def job_read(folder: Path, n_scans: int) -> dict:
    start = time.perf_counter()
    total = 0
    for i in range(n_scans):
        total += np.load(folder / f"{i:06d}.npy").nbytes
    return {"seconds": time.perf_counter() - start, "bytes": total,
            "peak_rss_mib": _peak_rss_mib()}


def job_calibrate(folder: Path, n_scans: int) -> dict:
    import warnings

    import hcp
    from hcp.occ import LazyScans, fit_stream

    def load(i):
        return (np.load(folder / f"{i:06d}.npy", mmap_mode="r"),
                np.load(folder / f"{i:06d}_labels.npy"))

    scans = LazyScans(range(n_scans), load)
    reads = {"n": 0}
    original = scans.load

    def counting(i):
        reads["n"] += 1
        return original(i)

    scans.load = counting
    model = hcp.HierarchicalConformalClassifier(alpha=0.1, rare_classes=[6, 7],
                                                occupied_alpha=0.05)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fit_stream(model, scans, progress=False)
    return {"seconds": time.perf_counter() - start, "scan_reads": reads["n"],
            "passes": reads["n"] / n_scans, "n_calibration": model.n_calibration_,
            "occupied_thresholds": model.occupied_thresholds_[[6, 7]].tolist(),
            "peak_rss_mib": _peak_rss_mib()}


def run_job(name: str, folder: Path, n_scans: int) -> dict:
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import bench_stream as b; from pathlib import Path; "
            f"print(json.dumps(b.job_{name}(Path({str(folder)!r}), {n_scans})))")
    output = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                            text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def _peak_rss_mib() -> float:
    """This process's peak resident set size. /proc's VmHWM belongs to this program image;
    getrusage's ru_maxrss would be inherited from the parent across exec on Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=50)
    parser.add_argument("--folder", type=Path, default=Path("bench_out/stream"))
    parser.add_argument("--keep", action="store_true", help="keep the generated files")
    args = parser.parse_args()
    write_folder(args.folder, args.scans)
    read = run_job("read", args.folder, args.scans)
    calibrate = run_job("calibrate", args.folder, args.scans)
    gib = read["bytes"] / 2**30
    print(f"\n{args.scans} scans of {K}x{GRID[0]}x{GRID[1]}x{GRID[2]} float16 = {gib:.2f} GiB, "
          f"{calibrate['n_calibration']:,} calibration voxels")
    print(f"{'job':<34}{'seconds':>10}{'GiB/s':>8}{'peak RSS MiB':>14}")
    print(f"{'read every file once (baseline)':<34}{read['seconds']:>10.1f}"
          f"{gib / read['seconds']:>8.2f}{read['peak_rss_mib']:>14.0f}")
    print(f"{'HCP fit_stream (exact)':<34}{calibrate['seconds']:>10.1f}"
          f"{gib / calibrate['seconds']:>8.2f}{calibrate['peak_rss_mib']:>14.0f}")
    print(f"\ncalibration / read: {calibrate['seconds'] / read['seconds']:.1f}x, "
          f"{calibrate['passes']:.0f} passes over the scans "
          f"({calibrate['seconds'] / calibrate['scan_reads']:.2f} s per scan read); "
          f"peak RSS {'<=' if calibrate['peak_rss_mib'] <= 1024 else '>'} 1 GiB")
    if not args.keep:
        for path in args.folder.glob("*.npy"):
            path.unlink()


if __name__ == "__main__":
    main()
