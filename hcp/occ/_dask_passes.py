"""The passes of :func:`hcp.occ.distributed.fit_dask` as Dask computations.

A pass applies one :class:`hcp.selection.PassTask` to every block of the data where it lives
and merges the partial results; only the partials travel. Two kinds of block: a few
consecutive scans (:class:`ScanPasses`: the worker loads them and runs
:func:`hcp.occ.stream.run_scan_pass`, the pass :func:`hcp.occ.fit_stream` runs in one process)
or a row block of a Dask array (:class:`RowPasses`). On a ``distributed`` cluster the driver
merges the partials as their tasks finish, while the other tasks still run (a tree of merge
tasks on the workers first when there are more than :data:`DRIVER_PARTIALS`); Dask's local
schedulers merge them in a tree of tasks. Also the choice of scheduler and the check that the
workers run this hcp.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import threading
from collections.abc import Callable
from typing import Any

import dask
import dask.array as da
import numpy as np

from hcp.occ.grid import PlaneBuffer
from hcp.occ.stream import LazyScans, run_scan_pass
from hcp.selection import PassTask, merge_partials
from hcp.streaming import ReadLog

__all__ = ["DRIVER_PARTIALS", "FAN_IN", "INLINE_BYTES", "TASKS_PER_THREAD", "RowPasses",
           "ScanPasses", "block_rows", "check_workers", "row_blocks", "scans_per_task",
           "scheduler", "tree_sum"]

#: Partials merged per reduction task (a tree of this fan-in over the blocks).
FAN_IN = 8

#: On a distributed cluster, at most this many partials of a pass reach the driver, which
#: merges each as its task finishes; more are first merged on the workers (a tree of
#: :data:`FAN_IN`), so the driver's traffic stays bounded on a large cluster.
DRIVER_PARTIALS = 2 * FAN_IN

#: A pass's stage (and the scans' loader) travel inside each of its tasks when they pickle
#: to at most this many bytes: no task to compute them first and no transfer of its result
#: to the other workers before their first scan. A larger one is one task per pass.
INLINE_BYTES = 64 << 10

_HISTOGRAMS = ("histogram", "codes")


def _sparse(partial: dict) -> dict:
    """Ship a histogram as its non-zero bins: a dense one is n_groups x 65536 x 8 bytes.

    Bins and counts travel as 32-bit integers where they fit (a block's counts always do
    unless it holds 2^32 rows): half the bytes to send and to merge."""
    for key in _HISTOGRAMS:
        dense = partial.get(key)
        if dense is not None:
            bins = np.flatnonzero(dense != 0)  # a boolean mask: 3x faster than on int64
            counts = dense[bins]
            if bins.size and dense.size <= np.iinfo(np.int32).max:
                bins = bins.astype(np.int32)
            if counts.size and counts.max() <= np.iinfo(np.int32).max:
                counts = counts.astype(np.int32)
            partial[key] = (dense.size, bins, counts)
    return partial


def _dense(histogram: tuple) -> np.ndarray:
    size, bins, counts = histogram
    dense = np.zeros(size, dtype=np.int64)
    dense[bins] = counts
    return dense


def _merge_many(partials: list[dict]) -> dict:
    """Sum the partials of several blocks (runs on a worker)."""
    merged: dict | None = None
    for partial in partials:
        merged = _add_partial(merged, partial)
    assert merged is not None  # a merge task has at least one input
    return _sparse(merged)


def _add_partial(merged: dict | None, partial: dict) -> dict:
    """``merged`` plus one shipped partial (histograms sparse), histograms dense; ``None``
    starts a sum. The partial is left untouched: a scheduler may hold it for a retry, and an
    in-process worker shares it with the caller."""
    rest = {key: value for key, value in partial.items() if key not in _HISTOGRAMS}
    if merged is None:
        merged = {key: value.copy() if isinstance(value, np.ndarray) else value
                  for key, value in rest.items()}
        for key in _HISTOGRAMS:
            if key in partial:
                merged[key] = None if partial[key] is None else _dense(partial[key])
        return merged
    histograms = {key: merged.pop(key) for key in _HISTOGRAMS if key in merged}
    merged = merge_partials(merged, rest, in_place=True)
    for key, dense in histograms.items():
        shipped = partial[key]
        if shipped is not None:
            if dense is None:
                dense = _dense(shipped)
            else:
                _, bins, counts = shipped
                dense[bins] += counts  # bins are distinct within a partial
        merged[key] = dense
    return merged


def tree_sum(level: list, combine: Callable[[list], Any], compute: dict) -> Any:
    """Reduce per-block Delayed partials with ``combine`` in a tree of fan-in :data:`FAN_IN`
    and compute the root (``compute``: keyword arguments of ``dask.compute``)."""
    merge = dask.delayed(combine, pure=True)
    while len(level) > 1:
        level = [merge(level[i:i + FAN_IN]) for i in range(0, len(level), FAN_IN)]
    (result,) = dask.compute(level[0], **compute)
    return result


def _run_pass(level: list, bar: Any, compute: dict) -> dict:
    """Compute a pass's per-block Delayed partials and merge them (histograms dense)."""
    client = _distributed_client(compute)
    if client is None:
        result = _add_partial(None, tree_sum(level, _merge_many, compute))
    else:
        result = _merge_as_completed(client, level)
    if bar is not None:
        bar.update(1)
    return result


def _merge_as_completed(client: Any, level: list) -> dict:
    """Merge the partials on the driver as their tasks finish (the merging overlaps the
    workers' remaining tasks, and no merge task waits for the last partial), after a tree of
    merge tasks on the workers down to :data:`DRIVER_PARTIALS`. The sums are exact integers
    and concatenated candidates, so the order of arrival changes nothing."""
    from distributed import as_completed

    merge = dask.delayed(_merge_many, pure=True)
    while len(level) > DRIVER_PARTIALS:
        level = [merge(level[i:i + FAN_IN]) for i in range(0, len(level), FAN_IN)]
    futures = client.compute(level)
    merged: dict | None = None
    try:
        for _, partial in as_completed(futures, loop=client.loop, with_results=True):
            merged = _add_partial(merged, partial)
    except BaseException:
        client.cancel(futures)
        raise
    assert merged is not None  # a pass has at least one block
    return merged


def _distributed_client(compute: dict) -> Any:
    """The ``distributed.Client`` that ``dask.compute(**compute)`` would run on, or ``None``
    for Dask's local schedulers (threads, processes, synchronous)."""
    target = compute.get("scheduler")
    if target is None:
        get = dask.base.get_scheduler()
        target = getattr(get, "__self__", None)
    try:
        from distributed import Client
    except ImportError:  # pragma: no cover - distributed comes with the dask extra
        return None
    return target if isinstance(target, Client) else None


def _shipped(value: Any) -> Any:
    """``value`` as an argument of every task of a pass: itself when it pickles small
    (:data:`INLINE_BYTES`), else one Delayed that a pass computes once."""
    try:
        size = len(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
    except Exception:  # e.g. a lambda inside: cloudpickle's business, as one task
        size = INLINE_BYTES + 1
    return value if size <= INLINE_BYTES else dask.delayed(value, pure=False)


# -- scans: each worker loads its scans and runs fit_stream's pass on them ------------------
_WORKER = threading.local()


def _worker_buffer() -> PlaneBuffer:
    """This thread's memory for a scan's gathered rows, reused by the next scan it reads (a
    fresh buffer per scan costs page faults, a quarter of a gather)."""
    buffer = getattr(_WORKER, "buffer", None)
    if buffer is None:
        buffer = _WORKER.buffer = PlaneBuffer()
    return buffer


def _scan_partial(task: PassTask, scans: Any, start: int, stop: int,
                  groups: tuple[np.ndarray, np.ndarray] | None) -> dict:
    """The partial result of one pass over scans ``start..stop-1`` (runs on a worker), with
    the scans' fingerprints under ``"scan_prints"`` for the driver's :class:`ReadLog`."""
    some_scans = LazyScans([(i, scans.items[i]) for i in range(start, stop)], scans.load)
    prints: list = []
    flat_groups, group_values = (None, None) if groups is None else groups
    partial = run_scan_pass(task, some_scans, start=start, logits=scans.logits,
                            ignore_index=scans.ignore_index, buffer=_worker_buffer(),
                            groups=flat_groups, group_values=group_values, prints=prints)
    assert partial is not None  # at least one scan, one chunk each
    partial["scan_prints"] = prints  # merged as lists: concatenated
    return _sparse(partial)


#: Tasks per worker thread and pass: enough to even out slow scans and make a retry cheap,
#: few enough that partials (one per task) and tasks stay few on thousands of scans.
TASKS_PER_THREAD = 4


def scans_per_task(n_scans: int, compute: dict) -> int:
    """How many consecutive scans one task of a pass reads: about :data:`TASKS_PER_THREAD`
    tasks per worker thread of the scheduler in ``compute`` (a ``distributed.Client``), or
    per core for Dask's local schedulers."""
    client: Any = compute.get("scheduler") or _active_client()
    if hasattr(client, "nthreads"):
        threads = sum(client.nthreads().values())
    else:
        threads = os.cpu_count() or 1
    return max(1, n_scans // (TASKS_PER_THREAD * max(threads, 1)))


class ScanPasses:
    """Runs each pass as one Dask computation whose tasks each load a few consecutive scans
    and run :func:`hcp.occ.stream.run_scan_pass` on them (:func:`scans_per_task`).

    ``scans`` is a :class:`hcp.occ._dask_scans.ScanSource`: the scans' items, a checking
    loader that travels to the workers, and the options of :func:`hcp.occ.fit_stream`;
    ``groups`` the flat groups grid and the group values of a grouped fit.

    As in :func:`hcp.occ.fit_stream`, every pass must read the scans its first pass read: a
    pass's tasks may run on other workers than the last pass's, so the workers send each
    scan's fingerprint (of its bytes) with their partials and the driver compares them here
    (:class:`hcp.streaming.ReadLog`), naming the first scan that changed.
    """

    def __init__(self, scans: Any, compute: dict, bar: Any,
                 groups: tuple[np.ndarray, np.ndarray] | None = None):
        self.scans, self.compute, self.bar, self.groups = scans, compute, bar, groups
        self.log = ReadLog("scans")
        n_scans = len(scans.items)
        step = scans_per_task(n_scans, compute)
        self.ranges = [(start, min(start + step, n_scans)) for start in range(0, n_scans, step)]

    def __call__(self, task: PassTask) -> dict:
        # The stage and the loader inside each task when small; the groups grid (a voxel
        # grid of int64) and anything large once per pass.
        shipped_task, shipped_scans = _shipped(task), _shipped(self.scans)
        shipped_groups = None if self.groups is None else dask.delayed(self.groups, pure=False)
        partial = dask.delayed(_scan_partial, pure=False)
        level = [partial(shipped_task, shipped_scans, start, stop, shipped_groups)
                 for start, stop in self.ranges]
        result = _run_pass(level, self.bar, self.compute)
        self.log.start_pass()
        for index, print_ in sorted(result.pop("scan_prints"), key=lambda entry: entry[0]):
            self.log.check(index, f"scan {index}", print_)
        self.log.end_pass()
        return result


# -- row blocks of Dask arrays ----------------------------------------------------------------
def _block_name(index: int, start: int | None, stop: int | None, masked: bool) -> str:
    where = f"block {index}" if start is None or stop is None else \
        f"block {index}, rows {start}..{stop - 1}"
    return f"probs ({where}{'; row numbers count its valid rows' if masked else ''})"


def block_rows(probabilities: Any, labels: Any, valid: Any, index: int, start: int | None,
               stop: int | None) -> tuple[np.ndarray, np.ndarray, bool]:
    """A block's rows and labels with its valid mask applied (runs on a worker); the flag
    says whether rows were dropped."""
    probabilities, labels = np.asarray(probabilities), np.asarray(labels)
    if labels.shape != probabilities.shape[:1]:
        raise ValueError(
            f"{_block_name(index, start, stop, False)}: {probabilities.shape[0]} rows but its "
            f"labels block has shape {labels.shape} (rows must line up)"
        )
    masked = False
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != labels.shape:
            raise ValueError(
                f"{_block_name(index, start, stop, False)}: valid block of shape {valid.shape} "
                f"does not match the labels block of shape {labels.shape}"
            )
        if not valid.all():
            probabilities, labels, masked = probabilities[valid], labels[valid], True
    return probabilities, labels, masked


def _run_block(task: PassTask, probabilities: Any, labels: Any, valid: Any, index: int,
               start: int | None, stop: int | None) -> dict:
    """One block's partial result (runs on a worker)."""
    probabilities, labels, masked = block_rows(probabilities, labels, valid, index, start,
                                               stop)
    # Without a mask, error messages give global row numbers.
    offset = 0 if masked or start is None else start
    return _sparse(task(probabilities, labels, _block_name(index, start, stop, masked), offset))


def row_blocks(array: da.Array) -> np.ndarray:
    """The row blocks of an array as Delayed objects. Unoptimized on purpose: optimizing each
    array's graph on its own renames the shared tasks (e.g. one scan read that yields rows
    and labels), and every pass would then read each scan twice."""
    return array.to_delayed(optimize_graph=False).ravel()


class RowPasses:
    """Runs each pass as one Dask computation over the row blocks of Dask arrays."""

    def __init__(self, probs: da.Array, labels: da.Array, valid: da.Array | None,
                 compute: dict, bar: Any):
        self.probs_blocks, self.label_blocks = row_blocks(probs), row_blocks(labels)
        self.valid_blocks = None if valid is None else row_blocks(valid)
        chunks = probs.chunks[0]
        if any(np.isnan(c) for c in chunks):
            self.bounds = [(None, None)] * len(chunks)
        else:
            stops = np.cumsum(chunks).astype(int)
            self.bounds = list(zip(np.concatenate([[0], stops[:-1]]).tolist(), stops.tolist(),
                                   strict=True))
        self.compute, self.bar = compute, bar

    def __call__(self, task: PassTask) -> dict:
        shipped = _shipped(task)  # inside each task when small, else once per pass
        run_block = dask.delayed(_run_block, pure=False)
        level = [
            run_block(shipped, p, y, None if self.valid_blocks is None else self.valid_blocks[i],
                      i, *self.bounds[i])
            for i, (p, y) in enumerate(zip(self.probs_blocks, self.label_blocks, strict=True))
        ]
        return _run_pass(level, self.bar, self.compute)


# -- where to compute --------------------------------------------------------------------------
@contextlib.contextmanager
def scheduler(client: Any):
    """Keyword arguments of ``dask.compute`` for ``client``: ``None`` = Dask's current
    scheduler (the active distributed client if there is one), a scheduler address string
    (connected for the duration), or a ``distributed.Client``."""
    if client is None:
        active = _active_client()
        if active is not None:
            check_workers(active)
        yield {}
    elif isinstance(client, str):
        from distributed import Client

        with Client(client, set_as_default=False) as connected:
            check_workers(connected)
            yield {"scheduler": connected}
    else:
        check_workers(client)
        yield {"scheduler": client}


def _active_client() -> Any:
    try:
        from distributed import default_client

        return default_client()
    except (ImportError, ValueError):
        return None


#: Workers found to run this hcp, by (address, scratch directory): a worker process keeps
#: both for its life, and one restarted at the same address gets a new directory.
_CHECKED_WORKERS: set = set()
_CHECKED_LOCK = threading.Lock()


def check_workers(client: Any) -> None:
    """Fail fast when the workers lack this hcp (their tasks would not deserialize, or would
    compute with other code). Each worker process is asked once (later calls ask only the
    workers not seen before: one look-up on the scheduler instead of a call to every
    worker)."""
    import importlib.metadata

    if not hasattr(client, "run"):
        return
    unseen, names = None, None
    if hasattr(client, "scheduler_info"):
        workers = client.scheduler_info().get("workers", {})
        names = {address: (address, info.get("local_directory"))
                 for address, info in workers.items()}
        if names and all(name[1] for name in names.values()):
            with _CHECKED_LOCK:
                unseen = [address for address, name in names.items()
                          if name not in _CHECKED_WORKERS]
            if not unseen:
                return
        else:
            names = None
    # The distribution's name, not the module's: "hcp" on PyPI is an unrelated project.
    try:
        versions = (client.run(importlib.metadata.version, "hcp-conformal") if unseen is None
                    else client.run(importlib.metadata.version, "hcp-conformal",
                                    workers=unseen))
    except importlib.metadata.PackageNotFoundError:
        raise RuntimeError(
            "client: hcp is not installed on the Dask workers; install the same hcp-conformal "
            "version in their environment"
        ) from None
    here = importlib.metadata.version("hcp-conformal")
    other = {worker: version for worker, version in versions.items() if version != here}
    if other:
        raise RuntimeError(f"client: the Dask workers run other hcp versions than this "
                           f"process ({here}): {other}")
    if names is not None:
        with _CHECKED_LOCK:
            _CHECKED_WORKERS.update(names[address] for address in versions if address in names)
