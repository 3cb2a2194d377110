"""Streaming SCP, CCCP and HCP calibration over a folder of SemanticKITTI-size float16 volumes.

Writes ``--scans`` scans of 20 × 256 × 256 × 32 float16 probabilities (84 MB each; 50 scans ≈
4.2 GB) plus uint8 label volumes into ``--folder``, then, each in a fresh subprocess so peak
memory is measured per job:

1. reads every probability file once, whole (the baseline: bytes off the page cache / disk),
2. calibrates SCP, CCCP and HCP with :func:`hcp.occ.fit_stream` (exact selection), counting
   how often each scan is read,

and prints wall times, each calibration's time relative to one read, the reads per scan and
each job's peak RSS. Targets: calibration <= 4x one read, peak RSS <= 1 GiB however many
scans there are. ``--repeats R`` runs the jobs R times, alternating, and reports medians. A
last job checks on the first ``--check-scans`` scans that ``fit_stream`` gives the in-memory
``fit``'s models bit for bit.

Run: ``.venv/bin/python benchmarks/bench_stream.py [--scans 50] [--repeats 1]
[--folder bench_out/stream] [--json PATH]`` (``--keep`` leaves the files for a rerun; they are
made again if missing; ``--quick``: 4 scans). ``report(result)`` turns the ``--json`` dict into
the markdown section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from _common import agreement, markdown_table, peak_rss_mib, write_json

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
    """Write the scans that are not in ``folder`` yet."""
    folder.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    for i in tqdm(range(n_scans), desc="writing scans", unit="scan"):
        probs_path, label_path = folder / f"{i:06d}.npy", folder / f"{i:06d}_labels.npy"
        if probs_path.exists() and label_path.exists():
            continue
        probs, labels = make_scan(i)
        np.save(probs_path, probs)
        np.save(label_path, labels)


def _loader(folder: Path):
    def load(i):
        return (np.load(folder / f"{i:06d}.npy", mmap_mode="r"),
                np.load(folder / f"{i:06d}_labels.npy"))

    return load


def _models() -> dict:
    """The estimators calibrated, by the name the report gives them."""
    import hcp

    return {
        "SCP": lambda: hcp.SplitConformalClassifier(alpha=0.1),
        "CCCP": lambda: hcp.ClassConditionalConformalClassifier(alpha=0.1),
        "HCP": lambda: hcp.HierarchicalConformalClassifier(alpha=0.1, rare_classes=[6, 7],
                                                           occupied_alpha=0.05),
    }


def _hcp_model():
    return _models()["HCP"]()


METHODS = ("SCP", "CCCP", "HCP")


def job_read(folder: Path, n_scans: int) -> dict:
    """The baseline: read every probability file once, whole."""
    start = time.perf_counter()
    total = 0
    for i in range(n_scans):
        total += np.load(folder / f"{i:06d}.npy").nbytes
    return {"seconds": time.perf_counter() - start, "bytes": total,
            "peak_rss_mib": peak_rss_mib()}


def job_calibrate(folder: Path, n_scans: int, method: str = "HCP") -> dict:
    """Exact calibration of ``method`` with fit_stream, counting the scan reads."""
    from hcp.occ import LazyScans, fit_stream

    scans = LazyScans(range(n_scans), _loader(folder))
    reads = {"n": 0}
    original = scans.load

    def counting(i):
        reads["n"] += 1
        return original(i)

    scans.load = counting
    model = _models()[method]()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fit_stream(model, scans, progress=False)
    result = {"seconds": time.perf_counter() - start, "scan_reads": reads["n"],
              "passes": reads["n"] / n_scans, "n_calibration": model.n_calibration_,
              "peak_rss_mib": peak_rss_mib()}
    if method == "HCP":
        result["occupied_thresholds"] = model.occupied_thresholds_[[6, 7]].tolist()
    return result


def job_agree(folder: Path, n_scans: int) -> dict:
    """fit_stream over the first ``n_scans`` scans vs ``fit`` on their rows held in memory,
    for every method (the whole fitted model, as JSON)."""
    from hcp.occ import LazyScans, fit_stream, grid_to_rows

    load = _loader(folder)
    rows = [grid_to_rows(*load(i)) for i in range(n_scans)]
    P = np.concatenate([r.rows for r in rows])
    y = np.concatenate([r.labels for r in rows])
    del rows
    same = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for method, make in _models().items():
            streamed = fit_stream(make(), LazyScans(range(n_scans), load))
            same[method] = streamed.to_json() == make().fit(P, y).to_json()
    return {"scans": n_scans, "n_calibration": int(y.shape[0]), "identical": same,
            "all_identical": all(same.values())}


def run_job(name: str, folder: Path, n_scans: int, *args: str) -> dict:
    """Run ``job_<name>`` in a fresh Python process (so its peak RSS is its own)."""
    extra = "".join(f", {a!r}" for a in args)
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import bench_stream as b; from pathlib import Path; "
            f"print(json.dumps(b.job_{name}(Path({str(folder)!r}), {n_scans}{extra})))")
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if completed.returncode != 0:
        sys.stderr.write(completed.stderr)
        raise RuntimeError(f"job {name} on {n_scans} scans failed "
                           f"(exit status {completed.returncode})")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def measure(folder: Path, n_scans: int, repeats: int, check_scans: int) -> dict[str, Any]:
    """Run the read and calibration jobs ``repeats`` times each (alternating, each in a fresh
    process) and the agreement check once; return the ``--json`` dict."""
    if repeats < 1:
        raise ValueError(f"repeats: expected a positive integer, got {repeats}")
    start = time.perf_counter()
    write_folder(folder, n_scans)
    write_seconds = time.perf_counter() - start
    reads: list = []
    calibrations: dict[str, list] = {method: [] for method in METHODS}
    for _ in range(repeats):
        reads.append(run_job("read", folder, n_scans))
        for method in METHODS:
            calibrations[method].append(run_job("calibrate", folder, n_scans, method))
    check = run_job("agree", folder, min(check_scans, n_scans)) if check_scans > 0 else None
    last = calibrations["HCP"][-1]
    return {
        "benchmark": "stream",
        "args": {"scans": n_scans, "repeats": repeats, "check_scans": check_scans,
                 "classes": K, "grid": list(GRID)},
        "bytes": reads[-1]["bytes"],
        "n_calibration": last["n_calibration"],
        "occupied_thresholds": last["occupied_thresholds"],
        "write_seconds": write_seconds,
        "read_seconds": [r["seconds"] for r in reads],
        "read_peak_rss_mib": [r["peak_rss_mib"] for r in reads],
        "methods": {method: {"scan_reads": runs[-1]["scan_reads"],
                             "passes": runs[-1]["passes"],
                             "calibrate_seconds": [c["seconds"] for c in runs],
                             "calibrate_peak_rss_mib": [c["peak_rss_mib"] for c in runs]}
                    for method, runs in calibrations.items()},
        "agreement": check,
    }


def _summary(result: dict) -> dict[str, Any]:
    """Medians of the times, largest peak RSS over the runs, GiB read per pass."""
    return {"gib": result["bytes"] / 2**30,
            "read": statistics.median(result["read_seconds"]),
            "read_rss": max(result["read_peak_rss_mib"]),
            "methods": {method: {"seconds": statistics.median(m["calibrate_seconds"]),
                                 "rss": max(m["calibrate_peak_rss_mib"]),
                                 "reads": m["passes"]}
                        for method, m in result["methods"].items()}}


#: Reads per float16 scan each method is to make (issue 13: SCP and CCCP once, HCP twice).
READ_GOALS = {"SCP": 1, "CCCP": 1, "HCP": 2}


def _targets(t: dict) -> list[str]:
    """Each method's goals with its measured value and whether it is met (from ``_summary``).

    Examples
    --------
    >>> line = _targets({"read": 2.0, "methods": {"HCP": {"seconds": 9.0, "rss": 400.0,
    ...                                                   "reads": 2.0}}})[0]
    >>> for part in line.split("; "):
    ...     print(part)
    HCP: calibration ≤ 4× one read: **not met** (4.5×)
    reads per scan ≤ 2: met (2)
    peak RSS ≤ 1 GiB: met (400 MiB)
    """

    def verdict(met: bool) -> str:
        return "met" if met else "**not met**"

    out = []
    for method, m in t["methods"].items():
        ratio = m["seconds"] / t["read"]
        parts = [f"calibration ≤ 4× one read: {verdict(ratio <= 4)} ({ratio:.1f}×)"]
        if method in READ_GOALS:
            goal = READ_GOALS[method]
            parts.append(f"reads per scan ≤ {goal}: {verdict(m['reads'] <= goal)} "
                         f"({m['reads']:g})")
        parts.append(f"peak RSS ≤ 1 GiB: {verdict(m['rss'] <= 1024)} ({m['rss']:.0f} MiB)")
        out.append(f"{method}: " + "; ".join(parts))
    return out


_LABELS = {"SCP": "SCP `fit_stream` (LAC)", "CCCP": "CCCP `fit_stream` (LAC)",
           "HCP": "HCP `fit_stream` (KL, person + bicyclist)"}


def report(result: dict) -> str:
    """The markdown section of RESULTS.md for one ``bench_stream`` result dict.

    Examples
    --------
    >>> method = {"scan_reads": 4, "passes": 2.0, "calibrate_seconds": [5.0],
    ...           "calibrate_peak_rss_mib": [400.0]}
    >>> result = {"args": {"scans": 2, "repeats": 1, "check_scans": 0, "classes": 20,
    ...                    "grid": [256, 256, 32]}, "bytes": 2**31, "n_calibration": 10,
    ...           "write_seconds": 1.0, "read_seconds": [1.0], "read_peak_rss_mib": [100.0],
    ...           "methods": {"HCP": method}, "agreement": None}
    >>> "| HCP `fit_stream` (KL, person + bicyclist) | 5.0 | 0.40 | **5.0×** | 2 |" in report(
    ...     result)
    True
    """
    args, t = result["args"], _summary(result)
    repeats = args["repeats"]
    how = (f"median of {repeats} runs of each job, alternating" if repeats > 1 else
           "**one run** of each job (each reads the whole folder)")
    grid = " × ".join(str(n) for n in [args["classes"], *args["grid"]])
    rows = [["read every probability file once (baseline)", f"{t['read']:.1f}",
             f"{t['gib'] / t['read']:.2f}", "1.0×", "1", f"{t['read_rss']:.0f}"]]
    for method, m in t["methods"].items():
        rows.append([_LABELS.get(method, method), f"{m['seconds']:.1f}",
                     f"{t['gib'] / m['seconds']:.2f}", f"**{m['seconds'] / t['read']:.1f}×**",
                     f"{m['reads']:g}", f"{m['rss']:.0f}"])
    lines = [
        "### Streaming: exact `fit_stream` vs reading the files (`bench_stream.py`)",
        "",
        f"{args['scans']} scans of {grid} float16 probabilities ({t['gib']:.2f} GiB) and "
        f"their label volumes, {result['n_calibration']:,} calibration voxels. Each job runs "
        f"in a fresh process; peak RSS is the process's `VmHWM` (the largest over the runs); "
        f"{how}. Writing the files took {result['write_seconds']:.0f} s (not part of any "
        f"job).",
        "",
        markdown_table(["job", "seconds", "GiB/s", "× one read", "reads per scan",
                        "peak RSS (MiB)"], rows),
        "",
    ]
    lines.extend(f"* {line}" for line in _targets(t))
    if repeats > 1:
        lines.append("* every run (s): read " + ", ".join(
            f"{v:.1f}" for v in result["read_seconds"]) + "; " + "; ".join(
            f"{method} " + ", ".join(f"{v:.1f}" for v in m["calibrate_seconds"])
            for method, m in result["methods"].items()))
    check = result.get("agreement")
    if check:
        lines.append(f"* fitted models (`to_json()`) of `fit_stream` vs in-memory `fit` on the "
                     f"first {check['scans']} scans ({check['n_calibration']:,} voxels): "
                     f"{agreement(check['all_identical'])}")
    else:
        lines.append("* thresholds of `fit_stream` vs in-memory `fit`: not compared in this run")
    lines.append("* the files sit in the page cache, so the baseline is a memory read; from a "
                 "cold disk both would be slower and the ratio smaller")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Parse the arguments, run the jobs, print the table and optionally write ``--json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=None, help="default 50 (--quick: 4)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs of each job; the medians are reported")
    parser.add_argument("--check-scans", type=int, default=3,
                        help="scans for the fit_stream == fit check (0: skip)")
    parser.add_argument("--folder", type=Path, default=Path("bench_out/stream"))
    parser.add_argument("--keep", action="store_true", help="keep the generated files")
    parser.add_argument("--quick", action="store_true", help="4 scans")
    parser.add_argument("--json", help="also write the measured results to this JSON file")
    args = parser.parse_args(argv)
    n_scans = args.scans or (4 if args.quick else 50)
    try:
        result = measure(args.folder, n_scans, args.repeats, args.check_scans)
    finally:
        if not args.keep:
            for path in args.folder.glob("*.npy"):
                path.unlink()
    result["args"]["quick"] = args.quick
    t = _summary(result)
    print(f"\n{n_scans} scans of {K}x{GRID[0]}x{GRID[1]}x{GRID[2]} float16 = {t['gib']:.2f} "
          f"GiB, {result['n_calibration']:,} calibration voxels, median of {args.repeats}")
    print(f"{'job':<34}{'seconds':>10}{'x read':>8}{'reads/scan':>12}{'peak RSS MiB':>14}")
    print(f"{'read every file once (baseline)':<34}{t['read']:>10.1f}{1:>8.1f}{1:>12}"
          f"{t['read_rss']:>14.0f}")
    for method, m in t["methods"].items():
        print(f"{method + ' fit_stream (exact)':<34}{m['seconds']:>10.1f}"
              f"{m['seconds'] / t['read']:>8.1f}{m['reads']:>12g}{m['rss']:>14.0f}")
    for line in _targets(t):
        print("target " + line.replace("**", ""))
    if result["agreement"]:
        check = result["agreement"]
        print(f"fit_stream vs fit on {check['scans']} scans: identical models "
              f"{check['identical']}")
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
