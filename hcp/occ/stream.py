"""Calibrating and predicting on folders of voxel volumes, one scan at a time.

:func:`fit_stream` turns each scan's ``(K, X, Y, Z)`` volume into calibration rows with
:func:`hcp.occ.grid_to_rows` (label 255 and invalid voxels skipped) and runs the exact
selection of :func:`hcp.streaming.fit_streaming` (one pass over float16 scans for SCP and CCCP,
two for HCP): the thresholds equal an in-memory ``fit`` on all rows concatenated, bit for bit,
while memory holds one scan at a time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from hcp._array_api import device_of, foreign_namespace
from hcp._grouped_chunks import GroupedChunks
from hcp._plane_rows import PlaneRows
from hcp.occ.grid import (
    PlaneBuffer,
    _grid_to_rows,
    _kept_voxels,
    _KeptVoxels,
    grid_to_rows,
    rows_to_grid,
)
from hcp.occ.sets import pack_sets
from hcp.selection import PassTask
from hcp.streaming import (
    ReadLog,
    fingerprint,
    fit_streaming,
    run_pass_over_chunks,
)

__all__ = ["LazyScans", "fit_stream", "predict_scan", "run_scan_pass"]


class LazyScans:
    """A re-iterable of scans that loads each one only when it is reached.

    Parameters
    ----------
    items : sequence
        One entry per scan (e.g. a pair of file paths).
    load : callable
        ``load(item)`` returns ``(probs, labels)`` or ``(probs, labels, valid)``.
    names : sequence of str, optional
        One name per scan (e.g. its scan id), used in error messages; default ``"scan i"``.

    Examples
    --------
    >>> scans = LazyScans([1, 2], lambda n: (np.full((2, 1, 1, n), 0.5), np.zeros((1, 1, n))))
    >>> [probs.shape for probs, labels in scans]
    [(2, 1, 1, 1), (2, 1, 1, 2)]
    """

    def __init__(self, items: Sequence, load: Callable[[Any], tuple],
                 names: Sequence[str] | None = None):
        self.items = list(items)
        self.load = load
        self.names = None if names is None else [str(name) for name in names]
        if self.names is not None and len(self.names) != len(self.items):
            raise ValueError(f"names: {len(self.names)} names for {len(self.items)} scans")

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        for item in self.items:
            yield self.load(item)


class _ScanRows:
    """Re-iterable view of scans as calibration row chunks.

    The rows of a scan live in memory reused for the next scan (``buffer``,
    :class:`PlaneBuffer`): a consumer (:func:`hcp.streaming.fit_streaming`) is done with a
    chunk before it asks for the next one. Messages number the scans from ``start`` (a view
    of some of the scans, :func:`run_scan_pass`).

    Every pass fingerprints each scan as loaded (before any cut to some labels) and refuses
    one that differs from its first read (:class:`hcp.streaming.ReadLog`), so
    ``fit_streaming`` need not check these chunks again. ``prints``, when a list, also gets
    each scan's ``(number, fingerprint)``, for a runner that checks them elsewhere
    (:func:`hcp.occ.distributed.fit_dask`'s driver); ``whole=False`` says the scans are a
    share of the calibration scans, which may hold no calibration voxels.
    """

    checks_repeat_reads = True

    def __init__(self, scans: Iterable, logits: bool, ignore_index: int,
                 classes: np.ndarray | None = None, groups: np.ndarray | None = None,
                 log: ReadLog | None = None, *, start: int = 0,
                 buffer: PlaneBuffer | None = None, prints: list | None = None,
                 whole: bool = True):
        self.scans, self.logits, self.ignore_index = scans, logits, ignore_index
        self.classes = classes  # only voxels labelled with one of these (None: all)
        self.groups = groups  # flat (X*Y*Z,) group of every voxel, the same for every scan
        self.buffer = PlaneBuffer() if buffer is None else buffer
        self.log = ReadLog("scans") if log is None else log  # shared by the restricted views
        self.start, self.prints, self.whole = start, prints, whole

    def restrict_labels(self, mask: np.ndarray) -> _ScanRows:
        """The same scans, yielding only the voxels whose label is in ``mask`` (the
        :class:`hcp.streaming.LabelRestrictable` protocol)."""
        return _ScanRows(self.scans, self.logits, self.ignore_index, np.flatnonzero(mask),
                         self.groups, self.log, start=self.start, buffer=self.buffer,
                         prints=self.prints, whole=self.whole)

    def _with_groups(self, chunk: tuple, voxels: np.ndarray, grid_size: int,
                     index: int) -> tuple:
        """``(rows, labels, groups)``: each kept voxel's group from the groups grid."""
        if self.groups is None:
            return chunk
        if grid_size != self.groups.shape[0]:
            # the caller prefixes the scan's name
            raise ValueError(f"its grid has {grid_size} voxels, the groups grid "
                             f"{self.groups.shape[0]}")
        return (chunk[0], chunk[1], self.groups[voxels])

    def _name(self, index: int) -> str:
        names = self.scans.names if isinstance(self.scans, LazyScans) else None
        return f"scan {index}" if names is None else f"scan {names[index - self.start]}"

    def __iter__(self):
        self.log.start_pass()
        n_classes = None
        n_kept = 0
        for index, scan in enumerate(self.scans, self.start):
            if not isinstance(scan, tuple | list) or len(scan) not in (2, 3):
                raise TypeError(
                    f"scans: item {index} must be (probs, labels) or (probs, labels, valid)"
                )
            probs, labels = scan[0], scan[1]
            valid = scan[2] if len(scan) == 3 else None
            if labels is None:
                raise ValueError(f"scans: item {index} has no labels; calibration needs them")
            name = self._name(index)
            # Fingerprints that travel to another process leave out what depends on the
            # machine that reads the file (a memory map's path and inode).
            print_ = fingerprint(probs, labels, valid, portable=self.prints is not None)
            self.log.check(index - self.start, name, print_)
            if self.prints is not None:
                self.prints.append((index, print_))
            scan_classes = int(np.shape(probs)[0]) if np.ndim(probs) else 0
            if n_classes is None:
                n_classes = scan_classes
            elif scan_classes != n_classes:
                raise ValueError(f"{name}: probs have {scan_classes} classes, the scans before "
                                 f"it {n_classes}")
            if self.classes is not None:
                labels = np.asarray(labels)
                wanted = _labelled_with(labels, self.classes)
                valid = wanted if valid is None else np.asarray(valid) & wanted
            chunk: tuple
            try:
                numpy_volume = foreign_namespace(probs) is None and not self.logits
                if numpy_volume and np.asarray(probs).dtype == np.float16:
                    # float16 rows stay in the volume's class planes: the stages read sums,
                    # p_y and the few rows they score off the planes (hcp._plane_rows).
                    kept = _kept_voxels(probs, labels, valid, self.ignore_index)
                    chunk = self._with_groups((self._plane_rows(kept), kept.labels),
                                              kept.voxels, kept.columns.shape[1], index)
                elif numpy_volume and self.classes is None:
                    # Every kept voxel: class planes gathered one at a time (F-ordered rows,
                    # which the stages read as they are) are the cheaper gather from a volume.
                    # A pass over a few classes' voxels gathers C-ordered rows, which its stage
                    # gathers from again.
                    rows = _grid_to_rows(probs, labels, valid, False, self.ignore_index, "F",
                                         self.buffer)
                    chunk = self._with_groups((rows.rows, rows.labels), rows.index,
                                              int(np.prod(np.shape(probs)[1:])), index)
                else:
                    rows = grid_to_rows(probs, labels, valid, logits=self.logits,
                                        ignore_index=self.ignore_index)
                    chunk = self._with_groups((rows.rows, rows.labels), _host(rows.index),
                                              int(np.prod(tuple(probs.shape)[1:])), index)
            except (ValueError, TypeError) as error:
                raise type(error)(f"{name}: {error}") from None
            n_kept += int(chunk[0].shape[0])
            yield chunk
        if self.whole and self.log.passes == 1 and n_kept == 0 and self.log.recorded:
            raise ValueError(f"scans: no calibration voxels in {len(self.log.recorded)} scan(s) "
                             f"(every voxel is ignored (label {self.ignore_index}) or invalid)")
        self.log.end_pass()

    def _plane_rows(self, kept: _KeptVoxels) -> PlaneRows:
        buffer, columns, index = self.buffer, kept.columns, kept.voxels
        return PlaneRows(columns, index, gather=lambda: buffer.take(columns, index).T)


def _labelled_with(labels: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """``np.isin(labels, classes)``; classes that form one run ``lo..hi`` (HCP's non-background
    classes 1..K-1) are two comparisons in the labels' own dtype (np.isin compares once per
    class, a lookup table first widens every label to an index)."""
    if (classes.size and np.issubdtype(labels.dtype, np.integer)
            and np.array_equal(classes, np.arange(classes[0], classes[0] + classes.size))):
        low, high = int(classes[0]), int(classes[-1])
        info = np.iinfo(labels.dtype)
        if info.min <= low and high <= info.max:
            kind = labels.dtype.type
            return (labels >= kind(low)) & (labels <= kind(high))
    return np.isin(labels, classes)


def _host(array: Any) -> np.ndarray:
    from hcp._array_api import as_host

    return np.asarray(as_host(array))


def fit_stream(estimator: Any, scans: Iterable, *, logits: bool = False,
               ignore_index: int = 255, progress: bool = False,
               max_candidates: int = 4_000_000, groups: Any = None, loss: Any = None,
               thresholds: Any = None):
    """Calibrate a conformal classifier on many voxel scans with bounded memory, exactly.

    Parameters
    ----------
    estimator : SplitConformalClassifier, ClassConditionalConformalClassifier or
        HierarchicalConformalClassifier (with ``estimator=None``)
    scans : re-iterable of ``(probs (K, X, Y, Z), labels (X, Y, Z))`` or
        ``(probs, labels, valid)``
        Read more than once (a list of memory maps, or :class:`LazyScans` over file paths):
        float16 scans are read once for SCP and CCCP (LAC score) and twice for HCP; float32
        scans twice and four times (HCP's size check: a pass of its own). HCP with
        ``occupied_risk`` reads them once for the per-scan gate
        (:func:`hcp.occ.risk.hcp_gate_curves`), then for its semantic level.
        Passes after the first gather only the voxels their stage uses (HCP: the rare
        classes, then the non-background classes).
    logits : bool
        The volumes hold logits; a softmax is applied per voxel.
    ignore_index : int
        Label of voxels never calibrated on (255).
    progress : bool
        tqdm progress over scan reads.
    max_candidates : int
        See :func:`hcp.streaming.fit_streaming`.
    groups : (X, Y, Z) integer grid or None
        The group (Mondrian category) of every voxel, the same for every scan — e.g. the range
        bands of :func:`hcp.occ.range_groups`: one calibration per (class, group), equal to
        ``estimator.fit(rows, labels, groups=...)`` on all rows concatenated.
    loss, thresholds
        Only for a :class:`hcp.risk.ConformalRiskControl`: the per-scan loss
        (:mod:`hcp.occ.risk`, e.g. ``GateMiss(6)``) and an optional grid. Its curves are built
        in one pass (a generator of scans is fine) and the controller is fitted on them
        (:func:`hcp.occ.risk.scan_loss_curves`).

    Returns
    -------
    estimator, fitted (thresholds equal to ``estimator.fit`` on all rows concatenated).

    Examples
    --------
    >>> import hcp
    >>> rng = np.random.default_rng(0)
    >>> scans = [(rng.dirichlet(np.ones(3), size=(4, 4, 2)).transpose(3, 0, 1, 2),
    ...           rng.integers(0, 3, size=(4, 4, 2))) for _ in range(3)]
    >>> model = fit_stream(hcp.SplitConformalClassifier(alpha=0.2), scans)
    >>> model.n_calibration_
    96
    """
    # on use, so that importing hcp.occ (and `hcp --help`) stays free of scikit-learn
    from hcp.occ.risk import fit_risk_stream, hcp_gate_curves
    from hcp.risk import ConformalRiskControl

    if isinstance(estimator, ConformalRiskControl):
        if loss is None:
            raise ValueError("loss: a ConformalRiskControl needs the per-scan loss, e.g. "
                             "hcp.occ.risk.GateMiss(6)")
        if groups is not None:
            raise ValueError("groups: a ConformalRiskControl takes no groups (restrict the "
                             "loss to a range band with its within=(near, far) instead)")
        return fit_risk_stream(estimator, scans, loss, thresholds, logits=logits,
                               ignore_index=ignore_index, progress=progress)
    if loss is not None or thresholds is not None:
        raise ValueError("loss: only a ConformalRiskControl takes a loss and thresholds")
    flat_groups, group_values = None, None
    if groups is not None:
        from hcp._groups import check_groups

        grid = np.asarray(groups)
        if grid.ndim != 3:
            raise ValueError(f"groups: expected an (X, Y, Z) grid, got shape {grid.shape}")
        flat_groups = check_groups(grid.reshape(-1), grid.size)
        group_values = np.unique(flat_groups)
    rows = _ScanRows(scans, logits, ignore_index, groups=flat_groups)
    if iter(scans) is scans:
        raise TypeError(
            "scans: must be re-iterable (a list or hcp.occ.LazyScans); calibration reads the "
            "scans several times and a generator can only be read once"
        )
    if getattr(estimator, "needs_gate_curves", lambda: False)():
        # HCP with occupied_risk: one pass for the per-scan gate, then the semantic level
        estimator.set_gate_curves(hcp_gate_curves(estimator, scans, logits=logits,
                                                  ignore_index=ignore_index, progress=progress))
    return fit_streaming(estimator, rows, max_candidates=max_candidates, progress=progress,
                         description="calibrating (scan reads)", group_values=group_values)


def run_scan_pass(task: PassTask, scans: Iterable, *, start: int = 0, logits: bool = False,
                  ignore_index: int = 255, buffer: PlaneBuffer | None = None,
                  groups: np.ndarray | None = None, group_values: np.ndarray | None = None,
                  prints: list | None = None) -> dict | None:
    """One pass of a calibration stage over some scans, exactly as :func:`fit_stream` runs it.

    Each scan becomes calibration rows as in :func:`fit_stream` (float16 volumes stay class
    planes, :class:`hcp._plane_rows.PlaneRows`; a pass that validates nothing reads only its
    stage's voxels) and the pass's partial results are merged
    (:func:`hcp.streaming.run_pass_over_chunks`). A distributed runner calls this on each
    worker's share of the scans (:func:`hcp.occ.distributed.fit_dask`) and merges the
    results with :func:`hcp.selection.merge_partials`; messages number the scans from
    ``start``, and ``buffer`` is memory reused from one call to the next.

    ``groups`` (the flat ``(X*Y*Z,)`` group of every voxel) and ``group_values`` (their sorted
    distinct values) make the rows ``label + K * group position`` codes, for a fit with
    ``fit_stages(..., group_values)`` (:func:`fit_stream`'s ``groups``). Each scan is
    fingerprinted as read; ``prints``, when a list, gets ``(scan number, fingerprint)`` per
    scan so that the caller can check that later passes read the same
    (:class:`hcp.streaming.ReadLog`): one call is one pass, so it cannot do that itself. The
    scans may hold no calibration voxels (the caller checks the total).

    Examples
    --------
    >>> import hcp
    >>> from hcp.streaming import fit_stages
    >>> rng = np.random.default_rng(0)
    >>> scans = [(rng.dirichlet(np.ones(3), size=(4, 4, 2)).transpose(3, 0, 1, 2),
    ...           rng.integers(0, 3, size=(4, 4, 2))) for _ in range(3)]
    >>> model = fit_stages(hcp.SplitConformalClassifier(alpha=0.2), 3,
    ...                    lambda task: run_scan_pass(task, scans), 4_000_000)
    >>> model.threshold_ == fit_stream(hcp.SplitConformalClassifier(alpha=0.2), scans).threshold_
    True
    """
    if (groups is None) != (group_values is None):
        raise ValueError("groups, group_values: give both or neither")
    rows = _ScanRows(scans, logits, ignore_index, groups=groups, start=start, buffer=buffer,
                     prints=prints, whole=False)
    chunks = rows if group_values is None else GroupedChunks(rows, group_values, start)
    return run_pass_over_chunks(task, chunks, start=start)


def predict_scan(estimator: Any, probs: np.ndarray, valid: np.ndarray | None = None, *,
                 logits: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Prediction sets of one scan as a packed ``(X, Y, Z)`` grid, and HCP's occupied mask.

    Bit k of a voxel's word is set when class k is in its set (uint32 for K <= 32, uint64 for
    K <= 64, see :func:`hcp.occ.pack_sets`); the occupied mask is ``None`` for SCP/CCCP.
    Invalid voxels hold 0 / False.

    A torch tensor volume (any device) or another Array API array gives arrays of its own
    namespace on its device (the packed grid as int64 for torch, whose unsigned types lack
    arithmetic; at most 63 classes on a device), with the numpy path's sets.

    Examples
    --------
    >>> import hcp
    >>> probs = np.full((2, 2, 2, 1), 0.5); probs[0, 0] = 0.9; probs[1, 0] = 0.1
    >>> model = hcp.SplitConformalClassifier(alpha=0.5).fit(probs.reshape(2, -1).T, [0, 0, 1, 1])
    >>> packed, occupied = predict_scan(model, probs)
    >>> packed.shape, occupied is None
    ((2, 2, 1), True)
    """
    xp = foreign_namespace(probs)
    shape = tuple(int(n) for n in (probs.shape if xp is not None else np.shape(probs)))
    grid_shape = shape[1:]
    n_classes = shape[0] if shape else 0
    if xp is not None and n_classes > 63:
        # Bits are summed in int64 on the device (torch has no unsigned 64-bit arithmetic).
        raise ValueError(
            f"probs: {n_classes} classes; packed sets on a device hold at most 63 "
            "(pass a numpy volume for up to 64)"
        )
    rows = grid_to_rows(probs, None, valid, logits=logits)
    sets = estimator.predict_set(rows.rows)
    packed = rows_to_grid(_packed_words(sets), rows.index, grid_shape, fill=0)
    occupied = None
    if hasattr(estimator, "predict_occupied"):
        occupied = rows_to_grid(estimator.predict_occupied(rows.rows), rows.index, grid_shape,
                                fill=False)
    return packed, occupied


def _packed_words(sets: Any) -> Any:
    """One bitmask word per row of ``(n, K)`` sets (:func:`hcp.occ.pack_sets`), in the sets'
    namespace: numpy uint32/uint64; on a device int64 (at most 63 classes) — torch keeps it,
    whose unsigned types lack arithmetic; other namespaces get numpy's unsigned dtype."""
    xp = foreign_namespace(sets)
    if xp is None:
        return pack_sets(sets)
    n_classes = int(sets.shape[1])
    weights = xp.asarray([1 << k for k in range(n_classes)], dtype=xp.int64,
                         device=device_of(sets))
    packed = xp.sum(xp.astype(sets, xp.int64) * weights[None, :], axis=1)
    if _is_torch(xp):
        return packed
    return xp.astype(packed, xp.uint32 if n_classes <= 32 else xp.uint64)


def _is_torch(xp: Any) -> bool:
    return "torch" in getattr(xp, "__name__", "")
