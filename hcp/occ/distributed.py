"""Exact conformal calibration on Dask: the thresholds of an in-memory ``fit``, from a cluster.

:func:`fit_dask` runs an estimator's calibration stages (:mod:`hcp.calibration`) with the exact
selection of :mod:`hcp.streaming`, but each pass is a Dask computation: every block of the
data is validated and scored where it lives and returns a small mergeable partial result —
row and group counts plus a sparse histogram (of float16 score codes, or of 16-bit key
digits), HCP's rare-class scores, or, on a last pass, the few candidate scores left — and the
driver sums the partials as their tasks finish (on a ``distributed`` cluster; past 16 of them
a tree of merge tasks on the workers sums them first; Dask's local schedulers sum them in a
tree). Nothing but those partials travels, and since a selected
threshold is the exact k-th smallest score, the fitted thresholds equal ``fit`` on the
concatenated rows bit for bit, whatever the blocks.

A block is a scan or a block of rows. :func:`scan_arrays` and :func:`folder_arrays` describe
voxel scans (``(K, X, Y, Z)`` volumes) that the workers read themselves; given those, each
worker runs on its scans the very pass :func:`hcp.occ.fit_stream` runs in one process
(:func:`hcp.occ.stream.run_scan_pass`: float16 class planes are checked and coded in place,
never gathered into rows). Any ``dask.array`` of ``(n, K)`` rows works too.

Needs the ``dask`` extra (``pip install "hcp-conformal[dask]"``: ``dask[array]`` and
``distributed``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    import dask
    import dask.array as da
except ImportError as error:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "hcp.occ.distributed needs Dask: pip install 'hcp-conformal[dask]' "
        "(dask[array] and distributed)"
    ) from error

from hcp._validation import check_labels
from hcp.alpha import argmax_error_counts
from hcp.occ._dask_passes import (
    RowPasses,
    ScanPasses,
    block_rows,
    row_blocks,
    scheduler,
    tree_sum,
)
from hcp.occ._dask_scans import (
    ScanArrays,
    ScanSource,
    dask_scan_loss_curves,
    folder_arrays,
    scan_arrays,
)
from hcp.streaming import check_streaming_model, fit_stages

__all__ = ["ScanArrays", "ScanSource", "dask_argmax_error_counts", "dask_scan_loss_curves",
           "fit_dask", "folder_arrays", "local_cluster", "scan_arrays"]


# -- inputs --------------------------------------------------------------------------------
def _as_dask(array: Any, name: str, row_chunks: tuple | None) -> da.Array:
    if isinstance(array, da.Array):
        return array
    if hasattr(array, "__array__") or isinstance(array, list | tuple):
        array = np.asarray(array)
        if row_chunks is None or any(np.isnan(c) for c in row_chunks):
            return da.from_array(array, chunks=(1 << 20,) + array.shape[1:])
        return da.from_array(array, chunks=(row_chunks,) + array.shape[1:])
    raise TypeError(f"{name}: expected a dask.array or numpy array, got {type(array).__name__}")


def _aligned(probs: Any, labels: Any, valid: Any) -> tuple[da.Array, da.Array, da.Array | None]:
    """The three arrays with the same row blocks (K in one block)."""
    probs = _as_dask(probs, "probs", None)
    if probs.ndim != 2:
        raise ValueError(f"probs: expected a (n, K) array of probability rows, got shape "
                         f"{probs.shape} (use scan_arrays / folder_arrays for volumes)")
    if probs.numblocks[1] != 1:
        probs = probs.rechunk({1: -1})
    known = not any(np.isnan(c) for c in probs.chunks[0])
    arrays: list[Any] = []  # labels (given), then valid (or None)
    for array, name in ((labels, "labels"), (valid, "valid")):
        if array is None:
            arrays.append(None)
            continue
        array = _as_dask(array, name, probs.chunks[0])
        if array.ndim != 1:
            raise ValueError(f"{name}: expected shape (n,), got {array.shape}")
        if known and not any(np.isnan(c) for c in array.chunks[0]):
            if array.shape[0] != probs.shape[0]:
                raise ValueError(f"{name}: {array.shape[0]} rows but probs has {probs.shape[0]}")
            if array.chunks[0] != probs.chunks[0]:
                array = array.rechunk((probs.chunks[0],))
        elif array.numblocks[0] != probs.numblocks[0]:
            raise ValueError(
                f"{name}: with unknown chunk sizes, {name} needs as many blocks as probs "
                f"({array.numblocks[0]} vs {probs.numblocks[0]}); call compute_chunk_sizes()"
            )
        arrays.append(array)
    if valid is not None and arrays[1].dtype != bool:
        raise TypeError(f"valid: must be boolean, got dtype {arrays[1].dtype}")
    return probs, arrays[0], arrays[1]


# -- Mondrian groups ---------------------------------------------------------------------------
def _block_group_values(groups: Any, valid: Any, index: int) -> np.ndarray:
    """The distinct groups of a block's calibrated rows (runs on a worker)."""
    from hcp._groups import check_groups

    array = np.asarray(groups)
    if valid is not None:
        array = array[np.asarray(valid, dtype=bool)]
    return np.unique(check_groups(array, array.shape[0], f"groups (block {index})"))


def _union(parts: list) -> np.ndarray:
    return np.unique(np.concatenate(parts))


def _block_codes(labels: Any, groups: Any, valid: Any = None, *, values: np.ndarray,
                 n_classes: int, block_info: Any = None) -> np.ndarray:
    """``label + K * group position`` of a block's calibrated rows, 0 elsewhere (the codes
    grouped stages read, see :mod:`hcp._groups`; runs on a worker)."""
    from hcp._groups import group_codes, group_positions

    index = block_info[0]["chunk-location"][0] if block_info else "?"
    labels, groups = np.asarray(labels), np.asarray(groups)
    rows = (np.ones(labels.shape[0], dtype=bool) if valid is None
            else np.asarray(valid, dtype=bool))
    out = np.zeros(labels.shape[0], dtype=np.int64)
    kept = int(rows.sum())
    checked = check_labels(labels[rows], n_classes, kept, f"labels (block {index})")
    positions = group_positions(groups[rows], values, kept, f"groups (block {index})")
    out[rows] = group_codes(checked, positions, n_classes)
    return out


def _row_group_codes(probs: da.Array, labels: da.Array, valid: da.Array | None, groups: Any,
                     n_classes: int, compute: dict) -> tuple[da.Array, np.ndarray]:
    """Rows' labels as group codes, and the group values of the calibrated rows (one small
    pass over ``groups`` first)."""
    _, groups, _ = _aligned(probs, groups, None)
    find = dask.delayed(_block_group_values, pure=True)
    valid_blocks = None if valid is None else row_blocks(valid)
    values = tree_sum([find(g, None if valid_blocks is None else valid_blocks[i], i)
                       for i, g in enumerate(row_blocks(groups))], _union, compute)
    extra = () if valid is None else (valid,)
    codes = da.map_blocks(_block_codes, labels, groups, *extra, values=values,
                          n_classes=n_classes, dtype=np.int64)
    return codes, values


def _scan_groups(groups: Any, grid_shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The flat groups grid of scans and its sorted distinct values (as ``fit_stream``)."""
    from hcp._groups import check_groups

    grid = np.asarray(groups)
    if grid.shape != tuple(grid_shape):
        raise ValueError(f"groups: with scans, expected an (X, Y, Z) grid of shape "
                         f"{tuple(grid_shape)} like the scans, got shape {grid.shape}")
    flat = check_groups(grid.reshape(-1), grid.size)
    return flat, np.unique(flat)


def _scan_gate_curves(estimator: Any, scans: ScanSource, client: Any) -> dict:
    """HCP's per-scan gate curves (``occupied_risk``) of scans, each scan read on a worker:
    what :func:`hcp.occ.fit_stream` builds with :func:`hcp.occ.risk.hcp_gate_curves`, one
    Dask computation per rare class."""
    from hcp._validation import check_class_set
    from hcp.occ.risk import GateMiss

    rare = check_class_set(estimator.rare_classes, scans.n_classes, "rare_classes")
    entries = list(enumerate(scans.items))  # what scans.load reads
    return {y: dask_scan_loss_curves(
        entries, scans.load, GateMiss(y, estimator.geometric_score, estimator.empty_class,
                                      estimator.epsilon),
        client=client, logits=scans.logits, ignore_index=scans.ignore_index)
        for y in rare.tolist()}


def fit_dask(estimator: Any, probs: Any, labels: Any = None, valid: Any = None, *,
             client: Any = None, max_candidates: int = 4_000_000, progress: bool = False,
             groups: Any = None):
    """Calibrate a conformal classifier exactly on scans or rows that Dask workers read.

    Each pass of the exact selection is one Dask computation over the blocks of the data:
    workers validate and score their blocks and return mergeable partials (counts, sparse
    histograms, HCP's rare-class scores), summed as they arrive. The passes are those of
    :func:`hcp.streaming.fit_streaming`: float16 data is read once for SCP and CCCP (LAC
    score) and twice for HCP, float32 twice and four times. Given scans
    (:func:`scan_arrays`, :func:`folder_arrays`), a worker loads each of its scans and runs
    :func:`hcp.occ.fit_stream`'s pass on it; given rows, it scores its row blocks. Memory per
    worker is one block plus a ``n_groups x 65536`` histogram; the driver holds the merged
    histogram and at most ``max_candidates`` scores.

    Parameters
    ----------
    estimator : SplitConformalClassifier, ClassConditionalConformalClassifier or
        HierarchicalConformalClassifier with ``estimator=None``
    probs : ScanArrays or dask.array of shape (n, K)
        Scans from :func:`scan_arrays` / :func:`folder_arrays` (then no ``labels`` or
        ``valid``: the scans hold them), or probability rows (float16/32/64), chunked along
        rows (a chunked class axis is merged); a numpy array is wrapped in 1M-row blocks.
    labels : dask.array of shape (n,)
        With rows: their integer labels, rechunked to the row blocks of ``probs``.
    valid : dask.array of shape (n,) of bool, optional
        With rows: the rows to calibrate on (e.g. ``labels != 255``); others are never read.
    client : None, str or distributed.Client
        ``None`` computes on Dask's current scheduler — the active ``distributed.Client`` if
        there is one, else the local threads; a string is a scheduler address to connect to
        for this call.
    max_candidates : int
        Collect the remaining candidates once at most this many are left.
    progress : bool
        tqdm progress over the passes.
    groups : optional
        Mondrian groups (e.g. range bands): one calibration per (class, group). With scans,
        an ``(X, Y, Z)`` integer grid, the group of every voxel of every scan, as in
        :func:`hcp.occ.fit_stream` (equal to its fit). With rows, a dask.array of shape
        ``(n,)``: equal to ``estimator.fit(probs[valid], labels[valid],
        groups=groups[valid])``; the groups of the calibrated rows are gathered first (one
        small pass over ``groups`` only).

    Returns
    -------
    estimator
        Fitted; thresholds equal ``estimator.fit(probs[valid], labels[valid])`` on all rows
        (for scans: ``fit_stream(estimator, scans)``) bit for bit. Like ``fit_stream``,
        the scans must not change between passes: the workers fingerprint each scan they
        read and the driver refuses a pass that read other data than the first. An HCP with
        ``occupied_risk`` gets its per-scan gate curves from the scans first (one more read
        per rare class, :func:`dask_scan_loss_curves`); with rows, call its
        ``set_gate_curves`` before.

    Raises
    ------
    ValueError, TypeError
        Bad input, raised where it is found (on a worker: Dask re-raises it here, naming the
        scan, or the block and its rows).

    Examples
    --------
    >>> import dask.array as da, hcp
    >>> rng = np.random.default_rng(0)
    >>> P = rng.dirichlet(np.ones(4), size=3000); y = rng.integers(0, 4, 3000)
    >>> model = fit_dask(hcp.ClassConditionalConformalClassifier(alpha=0.1),
    ...                  da.from_array(P, chunks=(700, 4)), da.from_array(y, chunks=700))
    >>> reference = hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(P, y)
    >>> bool(np.array_equal(model.thresholds_, reference.thresholds_))
    True

    Scans, each one read by a worker:

    >>> scans = [(rng.dirichlet(np.ones(3), size=(4, 4, 2)).transpose(3, 0, 1, 2),
    ...           rng.integers(0, 3, size=(4, 4, 2))) for _ in range(3)]
    >>> model = fit_dask(hcp.SplitConformalClassifier(alpha=0.2),
    ...                  scan_arrays(range(3), scans.__getitem__))
    >>> model.n_calibration_
    96
    """
    check_streaming_model(estimator, max_candidates)
    scans: ScanSource | None = None
    if isinstance(probs, ScanArrays):
        if labels is not None or valid is not None:
            raise TypeError("labels, valid: scans from scan_arrays / folder_arrays hold their "
                            "labels; call fit_dask(estimator, arrays)")
        scans = probs.scans
        n_classes = scans.n_classes
        scan_groups = None if groups is None else _scan_groups(groups, probs.grid_shape)
        if getattr(estimator, "needs_gate_curves", lambda: False)():
            # HCP with occupied_risk: as fit_stream, the per-scan gate first
            estimator.set_gate_curves(_scan_gate_curves(estimator, scans, client))
    else:
        if labels is None:
            raise TypeError("labels: required with probability rows (only scans from "
                            "scan_arrays / folder_arrays hold their labels)")
        probs, labels, valid = _aligned(probs, labels, valid)
        if probs.numblocks[0] == 0 or probs.shape[0] == 0:
            raise ValueError("probs: no rows to calibrate on")
        n_classes = int(probs.shape[1])
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(desc="calibrating (dask passes)", unit="pass")
    try:
        with scheduler(client) as compute:
            group_values = None
            if scans is not None:
                passes: RowPasses | ScanPasses = ScanPasses(scans, compute, bar, scan_groups)
                group_values = None if scan_groups is None else scan_groups[1]
            else:
                if groups is not None:
                    labels, group_values = _row_group_codes(probs, labels, valid, groups,
                                                            n_classes, compute)
                passes = RowPasses(probs, labels, valid, compute, bar)
            fit_stages(estimator, n_classes, passes, max_candidates, group_values)
    finally:
        if bar is not None:
            bar.close()
    return estimator


def _block_error_counts(probabilities, labels, valid, n_classes: int, index: int) -> np.ndarray:
    probabilities, labels, _ = block_rows(probabilities, labels, valid, index, None, None)
    labels = check_labels(labels, n_classes, probabilities.shape[0], f"labels (block {index})")
    support, errors = argmax_error_counts(probabilities, labels)
    return np.stack([support, errors])


def dask_argmax_error_counts(probs: Any, labels: Any = None, valid: Any = None, *,
                             client: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-class rows and argmax errors of Dask rows (:func:`hcp.alpha.argmax_error_counts`
    summed over blocks): the counts behind the λ protocol, without gathering the rows.

    ``probs`` may be a :class:`ScanArrays` (then no ``labels`` or ``valid``), whose rows
    are used.

    Examples
    --------
    >>> import dask.array as da
    >>> P = np.array([[0.9, 0.1], [0.2, 0.8], [0.6, 0.4]])
    >>> support, errors = dask_argmax_error_counts(da.from_array(P, chunks=(2, 2)),
    ...                                            da.from_array([0, 1, 1], chunks=2))
    >>> support.tolist(), errors.tolist()
    ([1, 2], [0, 1])
    """
    if isinstance(probs, ScanArrays):
        if labels is not None or valid is not None:
            raise TypeError("labels, valid: scans from scan_arrays / folder_arrays hold their "
                            "labels; pass the arrays alone")
        probs, labels, valid = probs[:3]
    elif labels is None:
        raise TypeError("labels: required with probability rows")
    probs, labels, valid = _aligned(probs, labels, valid)
    n_classes = int(probs.shape[1])
    count = dask.delayed(_block_error_counts, pure=True)
    valid_blocks = None if valid is None else row_blocks(valid)
    level = [
        count(p, y, None if valid_blocks is None else valid_blocks[i], n_classes, i)
        for i, (p, y) in enumerate(zip(row_blocks(probs), row_blocks(labels), strict=True))
    ]
    with scheduler(client) as compute:
        result = tree_sum(level, sum, compute)
    return result[0].astype(np.int64), result[1].astype(np.int64)


def local_cluster(n_workers: int, **options: Any) -> Any:
    """A ``distributed.LocalCluster`` of ``n_workers`` single-threaded worker processes whose
    memory allocator behaves as in one process.

    Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536``, which hands memory
    back to the system as soon as it is freed, and (setting any threshold does) stops glibc
    from raising its mmap threshold: each numpy temporary above 128 KiB is then mapped afresh
    and its pages faulted in again, and the passes of :func:`fit_dask` take about twice the
    CPU time they take in one process. These workers start without that variable (glibc's
    defaults; a worker keeps the memory of one scan's temporaries for the next). ``options``
    go to ``LocalCluster`` (defaults: one thread per worker, processes, no dashboard).

    Examples
    --------
    >>> import dask.array as da, hcp
    >>> from distributed import Client
    >>> P = np.random.default_rng(0).dirichlet(np.ones(3), 500); y = P.argmax(1)
    >>> with local_cluster(1, processes=False) as cluster, Client(cluster) as client:
    ...     model = fit_dask(hcp.SplitConformalClassifier(alpha=0.1), P, y, client=client)
    >>> model.threshold_ == hcp.SplitConformalClassifier(alpha=0.1).fit(P, y).threshold_
    True
    """
    from distributed import LocalCluster

    options = {"threads_per_worker": 1, "processes": True, "dashboard_address": None,
               **options}
    # The nanny reads its environment when it is made: inside this block.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        return LocalCluster(n_workers=n_workers, **options)
