"""Exact calibration on a 2-worker Dask LocalCluster vs one process, on the same scan files.

Writes ``--scans`` occupancy-like scans (20 × 256 × 256 × 32 float16 probabilities, uint8
labels with 40 % unobserved voxels = 255, the scans of ``bench_stream.py``) into ``--folder``,
then times, as medians of ``--repeats`` runs in this one process:

1. **in memory**: ``fit`` on all calibration rows already in RAM (loading them is not timed);
2. **one process, streaming**: :func:`hcp.occ.fit_stream` over the files (memory-mapped);
3. **Dask**: :func:`hcp.occ.distributed.fit_dask` on a ``LocalCluster`` of ``--workers``
   single-threaded worker processes, the workers reading the files
   (:func:`hcp.occ.distributed.scan_arrays`); the cluster start is timed separately.

for HCP (KL gate, person + bicyclist rare) and CCCP, and checks that all three give the same
fitted model (``to_json`` equality). Also reports each worker's peak RSS.

Run: ``.venv/bin/python benchmarks/bench_dask.py [--scans 8] [--repeats 3] [--json PATH]``
(``--quick``: 2 runs on 2 scans, a smoke test).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import agreement, markdown_table, median_time, write_json  # noqa: E402

K = 20
RARE = [6, 7]  # person, bicyclist in SemanticKITTI's 20 classes


def _models():
    import hcp

    return {
        "HCP (KL)": lambda: hcp.HierarchicalConformalClassifier(
            alpha=0.1, rare_classes=RARE, occupied_alpha=0.05),
        "CCCP": lambda: hcp.ClassConditionalConformalClassifier(alpha=0.1),
    }


class _Loader:
    """Reads scan ``i`` of the folder (memory-mapped probabilities)."""

    def __init__(self, folder: Path):
        self.folder = folder

    def __call__(self, i: int):
        return (np.load(self.folder / f"{i:06d}.npy", mmap_mode="r"),
                np.load(self.folder / f"{i:06d}_labels.npy"))


def _worker_peak_rss_mib() -> float:
    # Defined in the benchmark script, so cloudpickle ships it by value to the workers.
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def write_scans(folder: Path, n_scans: int) -> float:
    """Write the scans missing from ``folder``; returns the seconds it took."""
    import bench_stream

    start = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n_scans):
        probs_path, label_path = folder / f"{i:06d}.npy", folder / f"{i:06d}_labels.npy"
        if probs_path.exists() and label_path.exists():
            continue
        probs, labels = bench_stream.make_scan(i)
        np.save(probs_path, probs)
        np.save(label_path, labels)
    return time.perf_counter() - start


def run(folder: Path, n_scans: int, repeats: int, workers: int, quick: bool) -> dict:
    import dask
    import distributed

    from hcp.occ import LazyScans, fit_stream, grid_to_rows
    from hcp.occ.distributed import fit_dask as dask_fit
    from hcp.occ.distributed import scan_arrays

    write_seconds = write_scans(folder, n_scans)
    load = _Loader(folder)
    scans = LazyScans(range(n_scans), load)
    parts = [grid_to_rows(*load(i)) for i in range(n_scans)]
    rows = np.concatenate([part.rows for part in parts])
    labels = np.concatenate([part.labels for part in parts]).astype(np.int64)
    del parts
    start = time.perf_counter()
    cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1,
                                       processes=True, dashboard_address=None)
    client = distributed.Client(cluster, set_as_default=False)
    cluster_seconds = time.perf_counter() - start
    arrays = scan_arrays(range(n_scans), load)
    results: dict = {}
    try:
        # The first computation imports hcp, numpy and the loader on every worker: timed apart.
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            dask_fit(_models()["CCCP"](), *arrays[:3], client=client)
        warm_up_seconds = time.perf_counter() - start
        for name, make in _models().items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # unattainable-class notes
                memory_s, memory_model, memory_runs = median_time(
                    lambda make=make: make().fit(rows, labels), repeats)
                stream_s, stream_model, stream_runs = median_time(
                    lambda make=make: fit_stream(make(), scans), repeats)
                dask_s, dask_model, dask_runs = median_time(
                    lambda make=make: dask_fit(make(), *arrays[:3], client=client), repeats)
            reference = memory_model.to_json()
            results[name] = {
                "in_memory_seconds": memory_s, "stream_seconds": stream_s,
                "dask_seconds": dask_s, "in_memory_runs": memory_runs,
                "stream_runs": stream_runs, "dask_runs": dask_runs,
                "reference": reference,
                "stream_identical": stream_model.to_json() == reference,
                "dask_identical": dask_model.to_json() == reference,
            }
        # Peak memory of reading and scoring (before the persisted rows add their own bytes).
        worker_rss = sorted(client.run(_worker_peak_rss_mib).values())
        # The same rows read once into the workers' memory: the passes then only score. Done
        # last: persisted arrays keep their keys, so a later fit of `arrays` would reuse them.
        start = time.perf_counter()
        persisted = client.persist([arrays.probs, arrays.labels])
        dask.compute(persisted[0][:, 0].max(), persisted[1].max(), scheduler=client)
        persist_seconds = time.perf_counter() - start
        for name, make in _models().items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                seconds, model, runs = median_time(
                    lambda make=make: dask_fit(make(), *persisted, client=client), repeats)
            entry = results[name]
            entry.update(dask_persisted_seconds=seconds, dask_persisted_runs=runs)
            entry["dask_identical"] &= model.to_json() == entry.pop("reference")
    finally:
        client.close()
        cluster.close()
    return {
        "args": {"scans": n_scans, "repeats": repeats, "workers": workers, "quick": quick,
                 "classes": K, "grid": list(load(0)[1].shape)},
        "n_calibration": int(labels.shape[0]),
        "bytes": int(sum((folder / f"{i:06d}.npy").stat().st_size for i in range(n_scans))),
        "write_seconds": write_seconds, "cluster_start_seconds": cluster_seconds,
        "warm_up_seconds": warm_up_seconds, "persist_seconds": persist_seconds,
        "worker_peak_rss_mib": worker_rss, "methods": results,
    }


def report(result: dict) -> str:
    """The markdown section of RESULTS.md for one ``bench_dask`` result dict.

    Examples
    --------
    >>> method = {"in_memory_seconds": 1.0, "stream_seconds": 4.0, "dask_seconds": 2.5,
    ...           "dask_persisted_seconds": 1.5,
    ...           "stream_identical": True, "dask_identical": True}
    >>> result = {"args": {"scans": 2, "repeats": 3, "workers": 2, "classes": 20,
    ...                    "grid": [256, 256, 32]}, "n_calibration": 10, "bytes": 2**30,
    ...           "write_seconds": 1.0, "cluster_start_seconds": 2.0, "warm_up_seconds": 1.0,
    ...           "persist_seconds": 1.0,
    ...           "worker_peak_rss_mib": [300.0, 310.0], "methods": {"CCCP": method}}
    >>> "streaming / Dask: **1.60×**" in report(result)
    True
    """
    args = result["args"]
    grid = " × ".join(str(n) for n in [args["classes"], *args["grid"]])
    gib = result["bytes"] / 2**30
    table = []
    for name, m in result["methods"].items():
        table.append([name, f"{m['in_memory_seconds']:.2f}", f"{m['stream_seconds']:.2f}",
                      f"{m['dask_seconds']:.2f}", f"{m['dask_persisted_seconds']:.2f}",
                      f"{m['stream_seconds'] / m['dask_seconds']:.2f}",
                      f"{m['dask_seconds'] / m['in_memory_seconds']:.2f}",
                      agreement(m["stream_identical"] and m["dask_identical"])])
    lines = [
        "### Dask: exact `fit_dask` on a LocalCluster vs one process (`bench_dask.py`)",
        "",
        f"{args['scans']} scans of {grid} float16 ({gib:.2f} GiB on disk, page-cached), "
        f"{result['n_calibration']:,} calibration voxels. LocalCluster of {args['workers']} "
        f"single-threaded worker processes on the same machine, the workers reading the files. "
        f"Median of {args['repeats']} runs of each, in one run of the benchmark; starting the "
        f"cluster took {result['cluster_start_seconds']:.1f} s and a first CCCP fit that "
        f"imports hcp on the workers {result['warm_up_seconds']:.1f} s (neither included). "
        f"\"Rows persisted\": the scans' rows read once into the workers' memory "
        f"(`client.persist`, {result['persist_seconds']:.1f} s, not included), so the passes "
        f"only score.",
        "",
        markdown_table(["method", "in memory `fit` (s)", "one process `fit_stream` (s)",
                        f"Dask, {args['workers']} workers (s)", "Dask, rows persisted (s)",
                        "stream / Dask",
                        "Dask / in memory", "fitted models"], table),
        "",
    ]
    for name, m in result["methods"].items():
        speedup = m["stream_seconds"] / m["dask_seconds"]
        persisted = m["stream_seconds"] / m["dask_persisted_seconds"]
        lines.append(f"* {name}: streaming / Dask: **{speedup:.2f}×** (the speed-up of the "
                     f"cluster over one process reading the same files); with the rows "
                     f"persisted: {persisted:.2f}×")
    lines += [
        "* peak RSS per worker: " + ", ".join(f"{v:.0f}" for v in result["worker_peak_rss_mib"])
        + " MiB before persisting (one scan block, its float64 scores and the digit "
        "histogram, on top of the worker process itself)",
        "* `fitted models` compares `to_json()` of the streamed and the Dask fit with the "
        "in-memory fit: every threshold and fitted attribute, bit for bit",
        "* the in-memory column starts from rows already in RAM; the other two read the scans "
        "(2–4 passes per calibration stage)",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=None, help="default 8 (--quick: 2)")
    parser.add_argument("--repeats", type=int, default=None, help="default 3 (--quick: 2)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--folder", type=Path, default=Path("bench_out/dask"))
    parser.add_argument("--keep", action="store_true", help="keep the generated files")
    parser.add_argument("--quick", action="store_true", help="2 scans, 2 runs: a smoke test")
    parser.add_argument("--json", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    n_scans = args.scans or (2 if args.quick else 8)
    repeats = args.repeats or (2 if args.quick else 3)
    folder = args.folder / ("quick" if args.quick else "full")
    try:
        result = run(folder, n_scans, repeats, args.workers, args.quick)
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    print(report(result))
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
