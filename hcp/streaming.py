"""Exact calibration over data that does not fit in memory.

:func:`fit_streaming` runs an estimator's calibration stages (:mod:`hcp.calibration`) over a
re-iterable of row chunks. Each stage's k-th smallest score per group is found by an exact
radix selection on the float64 bits: the first pass counts rows per group and histograms the
top 16 bits of an order-preserving integer key; each further pass histograms the next 16 bits
of the rows still in the chosen bucket, until few enough candidates remain to be collected and
selected in memory. Memory is bounded by the histograms (``n_groups × 65536`` counts), one chunk
and ``max_candidates`` collected scores — never by the number of rows. The selected value is the
exact k-th smallest score, so the thresholds equal those of an in-memory ``fit`` bit for bit.

Two shortcuts make most stages one pass. Float16 rows scored by LAC (SCP and CCCP with
``score="lac"``, HCP's semantic level, HCP's ``"lac"`` geometric score) take at most 2^16 score
values, so the first pass histograms the float16 bit pattern of ``p_y`` per group instead
(:func:`hcp.calibration.lac_code_scores`) and selects from it exactly. HCP's geometric level
only scores rows of the rare classes; the first pass collects their float64 scores while there
are at most ``max_candidates`` of them, and falls back to the radix passes above that. So for
float16 input SCP and CCCP read the data once and HCP twice; for float32, 2 and 3 times.

A chunk may also be a :class:`hcp._plane_rows.PlaneRows` (what :func:`hcp.occ.fit_stream`
makes of a float16 scan): its rows are checked and coded straight off the scan's class planes,
and gathered only for the stages and passes that score them.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hcp._grouped_chunks import GroupedChunks, check_group_values
from hcp._plane_rows import PlaneRows
from hcp._radix import _DIGIT_BITS, _DIGITS, _keys, _RadixSelection
from hcp._read_log import ReadLog, fingerprint
from hcp._validation import (
    as_probability_array,
    check_calibration_rows,
    check_labels,
    check_n_classes,
    check_probability_values,
)
from hcp.calibration import (
    N_CODES,
    CalibrationStage,
    check_streaming_model,
    group_counts,
    lac_code_scores,
)

__all__ = ["LabelRestrictable", "PassTask", "ReadLog", "check_streaming_model", "fingerprint",
           "fit_stages", "fit_streaming", "merge_partials", "run_pass_over_chunks"]

_CODE_BITS = N_CODES.bit_length() - 1  # a group's codes are its bins g * N_CODES + code


@runtime_checkable
class LabelRestrictable(Protocol):
    """Chunks that can serve a pass with only the rows of some labels (a protocol).

    A stage that reads only some classes' rows (HCP's geometric level: the rare classes) says
    so with :meth:`hcp.calibration.CalibrationStage.label_mask`. For a pass that validates
    nothing, :func:`run_pass_over_chunks` then iterates ``chunks.restrict_labels(mask)``
    instead of ``chunks``: a re-iterable of the same ``(probabilities, labels)`` chunks
    holding at least every row whose label is in ``mask`` (a ``(K,)`` bool array), in the
    same order, and possibly fewer of the others. Voxel scans implement it
    (:func:`hcp.occ.fit_stream` gathers fewer voxels); plain lists of chunks need not.

    Examples
    --------
    >>> class Rows(list):
    ...     def restrict_labels(self, mask):
    ...         return Rows((p[mask[y]], y[mask[y]]) for p, y in self)
    >>> isinstance(Rows(), LabelRestrictable), isinstance([], LabelRestrictable)
    (True, False)
    """

    def restrict_labels(self, mask: np.ndarray) -> Iterable:
        """The chunks cut to (at least) the rows labelled in ``mask``."""


def _check_reiterable(chunks: Any, name: str) -> None:
    if iter(chunks) is chunks:
        raise TypeError(
            f"{name}: must be re-iterable (a list, or an object whose __iter__ starts over); "
            "a generator or iterator can only be read once and calibration reads it several times"
        )


def validate_chunk(probabilities: Any, labels: Any, n_classes: int | None, check: bool,
                   name: str, offset: int = 0, label_bound: int | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One chunk as ``(m, K)`` float probabilities and int64 labels.

    Values and labels are checked when ``check`` (the first pass of the first stage);
    ``offset`` is the chunk's first row in the whole data, so messages give global rows.
    ``label_bound`` (default K): labels lie in ``0..label_bound-1`` (grouped stages read
    ``label + K * group`` codes, see :mod:`hcp._groups`).
    """
    probabilities = as_probability_array(probabilities, f"{name} probabilities")
    if n_classes is not None:
        check_n_classes(probabilities, n_classes, f"{name} probabilities")
    if check:
        check_probability_values(probabilities, f"{name} probabilities", offset)
        labels = check_labels(labels, label_bound or probabilities.shape[1],
                              probabilities.shape[0], f"{name} labels")
    else:
        labels = np.asarray(labels, dtype=np.int64)
    return probabilities, labels


FIRST, HISTOGRAM, COLLECT = "first", "histogram", "collect"


def _code_digits() -> np.ndarray:
    """First radix digit of the key of each code's score."""
    return (_keys(np.nan_to_num(lac_code_scores())) >> np.uint64(64 - _DIGIT_BITS)).astype(
        np.int64)


class PassTask:
    """The work one pass of one calibration stage does on one chunk of rows.

    Picklable and free of shared state, so the same object runs in a loop over chunks
    (:func:`fit_streaming`) or on Dask workers (:func:`hcp.occ.distributed.fit_dask`); the
    partial results it returns are merged by :func:`merge_partials` in any order.

    ``kind`` is ``"first"``, ``"histogram"`` (the next-digit histogram of the rows still in
    each group's bucket) or ``"collect"`` (those rows' scores and groups). The first pass
    counts rows, groups and the tally; rows the stage can code (float16 LAC scores, see
    :meth:`hcp.calibration.CalibrationStage.code_rows`) go to a per-group histogram of codes
    (``"codes"``), the others to the first-digit histogram (``"histogram"``); a
    ``collect_first`` stage also keeps the scores of the other rows (``"candidates"``) while
    there are at most ``cap`` of them (``None`` once there are more).
    """

    def __init__(self, stage: CalibrationStage, kind: str, selection: _RadixSelection,
                 n_classes: int, check: bool, cap: int = 0):
        self.stage, self.kind, self.selection = stage, kind, selection.snapshot()
        self.n_classes, self.check, self.cap = n_classes, check, cap

    def __call__(self, probabilities: Any, labels: Any, name: str, offset: int = 0) -> dict:
        if isinstance(probabilities, PlaneRows):
            probabilities, labels = self._plane_rows(probabilities, labels, name, offset)
        else:
            probabilities, labels = validate_chunk(probabilities, labels, self.n_classes,
                                                   self.check, name, offset,
                                                   self._label_bound(probabilities))
        if self.kind == FIRST:
            return self._first(probabilities, labels)
        if isinstance(probabilities, PlaneRows) and not self.stage.scores_plane_rows:
            probabilities = probabilities.materialize()
        scores, groups, _ = self.stage.score_rows(probabilities, labels)
        if groups is None:
            groups = np.zeros(scores.shape[0], dtype=np.int64)
        keys = _keys(scores)
        selection = self.selection
        rows = selection.matching(keys, groups)
        if self.kind == COLLECT:
            return {"groups": groups[rows], "scores": scores[rows]}
        index = groups[rows] * _DIGITS + selection.digits(keys[rows])
        return {"histogram": np.bincount(index, minlength=selection.n_groups * _DIGITS)}

    def _label_bound(self, probabilities: Any) -> int | None:
        """Codes of a grouped stage go up to K * (groups); plain labels up to K."""
        user_groups = getattr(self.stage, "n_user_groups", None)
        if user_groups is None:
            return None
        return int(probabilities.shape[1]) * int(user_groups)

    def _plane_rows(self, rows: PlaneRows, labels: Any, name: str, offset: int
                    ) -> tuple[PlaneRows | np.ndarray, np.ndarray]:
        """:func:`validate_chunk` of rows kept as class planes, without gathering them."""
        if rows.shape[1] < 2 or (self.n_classes is not None
                                 and rows.shape[1] != self.n_classes):
            # the ordinary checks word the error
            return validate_chunk(rows.materialize(), labels, self.n_classes, self.check,
                                  name, offset, self._label_bound(rows))
        if self.check:
            rows.check_values(f"{name} probabilities", offset)
            labels = check_labels(labels, self._label_bound(rows) or rows.shape[1],
                                  rows.shape[0], f"{name} labels")
        else:
            labels = np.asarray(labels, dtype=np.int64)
        if self.kind == FIRST and not self.stage.codes_plane_rows:
            return rows.materialize(), labels
        return rows, labels

    def _first(self, probabilities: np.ndarray | PlaneRows, labels: np.ndarray) -> dict:
        stage, n_groups = self.stage, self.stage.n_groups
        partial: dict = {"rows": probabilities.shape[0], "codes": None, "histogram": None}
        coded = stage.code_rows(probabilities, labels)
        if coded is not None:
            codes, groups, tally = coded
            if groups is None:
                index = codes.astype(np.intp)
            else:
                if groups.shape[0] and groups.min() < 0:
                    used = groups >= 0
                    groups, codes = groups[used], codes[used]
                index = groups.astype(np.intp)
                index <<= _CODE_BITS
                index |= codes
            histogram = np.bincount(index, minlength=n_groups * N_CODES)
            partial["codes"] = histogram
            # every coded row with a group is in the histogram: its sums are the group counts
            partial["counts"] = histogram.reshape(n_groups, N_CODES).sum(axis=1)
            if stage.collect_first:
                partial["candidates"] = (np.empty(0, dtype=np.int64), np.empty(0))
        else:
            if isinstance(probabilities, PlaneRows) and not stage.scores_plane_rows:
                probabilities = probabilities.materialize()
            scores, groups, tally = stage.score_rows(probabilities, labels)
            n_scored = scores.shape[0]
            if groups is None:
                groups = np.zeros(n_scored, dtype=np.int64)
            keys = _keys(scores)
            rows = self.selection.matching(keys, groups)
            index = groups[rows] * _DIGITS + self.selection.digits(keys[rows])
            partial["histogram"] = np.bincount(index, minlength=n_groups * _DIGITS)
            if stage.collect_first:
                kept = int(np.count_nonzero(rows))
                partial["candidates"] = ((groups[rows], scores[rows]) if kept <= self.cap
                                         else None)
            partial["counts"] = group_counts(groups, n_scored, n_groups)
        if stage.tally_size:
            partial["tally"] = (np.zeros(stage.tally_size, dtype=np.int64)
                                if tally is None else np.asarray(tally, dtype=np.int64))
        if stage.collect_first:
            partial["cap"] = self.cap
        return partial


def _merge_candidates(first: tuple | None, second: tuple | None, cap: int) -> tuple | None:
    if first is None or second is None or first[0].shape[0] + second[0].shape[0] > cap:
        return None
    return np.concatenate([first[0], second[0]]), np.concatenate([first[1], second[1]])


def merge_partials(first: dict, second: dict, in_place: bool = False) -> dict:
    """Merge two partial results of the same pass (counts summed, candidates concatenated;
    a histogram absent from one side is ``None``); ``in_place`` adds into ``first``'s arrays
    (only when nothing else holds them)."""
    merged = first if in_place else dict(first)
    for key, value in first.items():
        other = second[key]
        if key == "cap":
            continue
        if key == "candidates":
            merged[key] = _merge_candidates(value, other, first["cap"])
        elif key in ("groups", "scores"):
            merged[key] = np.concatenate([value, other])
        elif value is None or other is None:
            merged[key] = other if value is None else value
        elif in_place and isinstance(value, np.ndarray):
            value += other
        else:
            merged[key] = value + other
    return merged


def _select_weighted(values: np.ndarray, weights: np.ndarray, rank: int) -> float:
    """The ``rank``-th smallest (1-based) of ``values`` each repeated ``weights`` times."""
    order = np.argsort(values, kind="stable")
    position = int(np.searchsorted(np.cumsum(weights[order]), rank))
    return float(values[order[position]])


def _select_first_pass(selection: _RadixSelection, codes: np.ndarray | None,
                       candidates: tuple | None) -> None:
    """Finish every active group from the first pass alone: the code counts and the
    collected scores hold every row's score."""
    table = lac_code_scores()
    codes = None if codes is None else codes.reshape(selection.n_groups, N_CODES)
    groups, scores = candidates if candidates is not None else (None, None)
    for g in np.flatnonzero(selection.active):
        parts, weights = [], []
        if codes is not None:
            present = np.flatnonzero(codes[g])
            parts.append(table[present])
            weights.append(codes[g, present])
        if groups is not None:
            mine = scores[groups == g]
            parts.append(mine)
            weights.append(np.ones(mine.shape[0], dtype=np.int64))
        selection.result[g] = _select_weighted(np.concatenate(parts), np.concatenate(weights),
                                               int(selection.residual[g]))
    selection.active[:] = False


def _add_codes_to_histogram(histogram: np.ndarray, codes: np.ndarray) -> None:
    """Count the coded rows in the first-digit histogram too (the radix passes that follow
    score every row)."""
    digits = _code_digits()
    for g, row in enumerate(codes.reshape(histogram.shape[0], N_CODES)):
        present = np.flatnonzero(row)
        if present.size:
            np.add.at(histogram[g], digits[present], row[present])


def run_stage(stage: CalibrationStage, run_pass: Callable[[PassTask], dict], n_classes: int,
              check: bool, max_candidates: int) -> int:
    """Run one stage exactly; ``run_pass(task)`` applies ``task`` to every chunk and returns
    the merged partials. Returns the number of rows seen.

    One pass suffices when every row was coded or its score collected in the first pass;
    otherwise the radix selection runs on (its first digit comes from the first pass)."""
    n_groups = stage.n_groups
    selection = _RadixSelection(n_groups)
    selection.active[:] = True  # histogram every group in the first pass; ranks come after
    first = run_pass(PassTask(stage, FIRST, selection, n_classes, check, max_candidates))
    counts = first["counts"]
    tally = first.get("tally")
    ranks = stage.ranks(counts, tally)
    selection.start(counts, ranks)
    codes, histogram = first["codes"], first["histogram"]
    candidates = first.get("candidates")
    uncoded = 0 if histogram is None else int(histogram.sum())
    if selection.active.any() and (uncoded == 0 or candidates is not None):
        _select_first_pass(selection, codes, candidates)
    if selection.active.any():
        if histogram is None:
            histogram = np.zeros(n_groups * _DIGITS, dtype=np.int64)
        histogram = histogram.reshape(n_groups, _DIGITS)
        if codes is not None:
            _add_codes_to_histogram(histogram, codes)
        selection.narrow(histogram)
    while selection.active.any():
        if selection.bucket_sizes(histogram) <= max_candidates:
            found = run_pass(PassTask(stage, COLLECT, selection, n_classes, False))
            selection.finish_from_candidates(found["groups"], found["scores"])
        else:
            found = run_pass(PassTask(stage, HISTOGRAM, selection, n_classes, False))
            histogram = found["histogram"].reshape(n_groups, _DIGITS)
            selection.check_bucket_counts(histogram.sum(axis=1))
            selection.narrow(histogram)
    stage.finish(selection.result, counts, tally)
    return int(first["rows"])


def fit_stages(model: Any, n_classes: int, run_pass: Callable[[PassTask], dict],
               max_candidates: int, group_values: np.ndarray | None = None) -> Any:
    """Fit ``model`` exactly; ``run_pass(task)`` applies a :class:`PassTask` to all chunks, merged.

    With ``group_values`` (sorted), the chunks' labels are ``label + K * position`` codes and
    every stage runs behind :class:`hcp._groups.GroupedStage`, as ``fit(..., groups=g)`` does.

    Examples
    --------
    >>> import numpy as np, hcp
    >>> P = np.random.default_rng(0).dirichlet(np.ones(3), 900); y = P.argmax(1)
    >>> chunks = [(P[:400], y[:400]), (P[400:], y[400:])]
    >>> model = fit_stages(hcp.SplitConformalClassifier(alpha=0.1), 3,
    ...                    lambda task: run_pass_over_chunks(task, chunks), 4_000_000)
    >>> model.threshold_ == hcp.SplitConformalClassifier(alpha=0.1).fit(P, y).threshold_
    True
    """
    from hcp._groups import GroupedStage

    if group_values is not None and not getattr(model, "_supports_groups", False):
        raise ValueError(f"groups: {type(model).__name__} does not calibrate by groups")
    model._start_fit(n_classes)
    stages = model._stages(n_classes)
    if group_values is not None:
        model.group_values_ = group_values
        stages = [GroupedStage(stage, n_classes, group_values.shape[0], model._finish_groups)
                  for stage in stages]
    for index, stage in enumerate(stages):
        rows = run_stage(stage, run_pass, n_classes, index == 0, max_candidates)
        if index == 0:
            check_calibration_rows(rows, "chunks")
            model.n_calibration_ = rows
    if group_values is None and hasattr(model, "_clear_groups"):
        model._clear_groups()
    return model


def fit_streaming(model: Any, chunks: Iterable, *, max_candidates: int = 4_000_000,
                  progress: bool = False, description: str = "calibrating",
                  group_values: Any = None):
    """Calibrate ``model`` exactly on row chunks that are read several times, never all held.

    Parameters
    ----------
    model : SplitConformalClassifier, ClassConditionalConformalClassifier or
        HierarchicalConformalClassifier with ``estimator=None``.
    chunks : re-iterable of ``(probabilities (m, K), labels (m,))``
        Iterated once per pass: float16 LAC scores (SCP, CCCP, HCP's semantic level) take one
        pass, other stages 2–4 (HCP's geometric level: one while its rare-class rows number at
        most ``max_candidates``); HCP has two stages.
    max_candidates : int
        Collect the remaining candidates in memory once at most this many are left (and
        HCP's rare-class scores in the first pass while there are at most this many).
    progress : bool
        Show a tqdm progress bar over chunk reads.
    group_values : sequence of ints or None
        Calibrate by groups (Mondrian, as ``fit(..., groups=g)``): every group value the
        chunks hold, declared up front, and each chunk a ``(probabilities, labels, groups)``
        triple. The fit equals ``fit(P, y, groups=g)`` on the concatenated rows.

    Returns
    -------
    model
        Fitted; its thresholds equal ``model.fit`` on the concatenated rows, bit for bit.

    Examples
    --------
    >>> import numpy as np, hcp
    >>> rng = np.random.default_rng(0)
    >>> P = rng.dirichlet(np.ones(4), size=3000); y = rng.integers(0, 4, 3000)
    >>> chunks = [(P[i:i + 700], y[i:i + 700]) for i in range(0, 3000, 700)]
    >>> a = fit_streaming(hcp.ClassConditionalConformalClassifier(alpha=0.1), chunks)
    >>> b = hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(P, y)
    >>> bool(np.array_equal(a.thresholds_, b.thresholds_))
    True
    """
    check_streaming_model(model, max_candidates)
    _check_reiterable(chunks, "chunks")
    values = None if group_values is None else check_group_values(group_values)
    if values is not None:
        chunks = GroupedChunks(chunks, values)
    # Peek at one chunk for K; the rows are counted during the first pass of the first stage.
    # The first pass goes on from this chunk rather than reading it again.
    rest = iter(chunks)
    first = next(rest, None)
    if first is None:
        raise ValueError("chunks: no chunks to calibrate on")
    n_classes = next(p.shape[1] if isinstance(p, PlaneRows) else
                     as_probability_array(p, "chunk 0 probabilities").shape[1]
                     for _, p, _ in _pairs([first]))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(desc=description, unit="chunk")
    pending: Iterator | None = rest

    # Every pass over the chunks as they are must read what the first one read (a view cut to
    # some labels reads less, and chunks that fingerprint their own reads say so).
    log = None if getattr(chunks, "checks_repeat_reads", False) else ReadLog("chunks")

    def run_pass(task: PassTask) -> dict:
        nonlocal first, pending
        source = chunks if pending is None else itertools.chain([first], pending)
        first = pending = None
        merged = run_pass_over_chunks(task, source, on_chunk=None if bar is None else bar.update,
                                      log=log)
        if merged is None:
            raise ValueError("chunks: no chunks on a later pass (the iterable must start over)")
        return merged

    try:
        fit_stages(model, n_classes, run_pass, max_candidates, values)
    finally:
        if bar is not None:
            bar.close()
    return model


def run_pass_over_chunks(task: PassTask, chunks: Iterable, *, start: int = 0,
                         on_chunk: Callable[[], Any] | None = None,
                         log: ReadLog | None = None) -> dict | None:
    """One pass of ``task`` over re-iterable chunks (numbered from ``start``), partials merged
    (``None`` if none): :func:`fit_streaming`'s loop, for other runners too (example:
    :func:`fit_stages`). Chunks that are :class:`LabelRestrictable` give unchecked passes the
    rows their stage reads only.

    With ``log``, a pass over the chunks as they are (not cut to some labels) fingerprints
    every chunk and refuses one that differs from the first pass's read (:class:`ReadLog`)."""
    view = _restricted(chunks, task)
    watch = log if view is chunks else None
    if watch is not None:
        watch.start_pass()
    merged: dict | None = None
    for index, probabilities, labels in _pairs(view, start):
        if watch is not None:
            watch.check(index - start, f"chunk {index}", fingerprint(
                probabilities.shape if isinstance(probabilities, PlaneRows) else probabilities,
                labels))
        partial = task(probabilities, labels, f"chunk {index}")
        merged = partial if merged is None else merge_partials(merged, partial, True)
        if on_chunk is not None:
            on_chunk()
    if watch is not None and merged is not None:
        watch.end_pass()
    return merged


def _restricted(chunks: Iterable, task: PassTask) -> Iterable:
    """The chunks of a pass that validates nothing, cut to the rows its stage needs, when the
    chunks can do that cheaply (``hcp.occ.fit_stream``'s scans gather fewer voxels)."""
    mask = task.stage.label_mask()
    if task.check or mask is None or not isinstance(chunks, LabelRestrictable):
        return chunks
    return chunks.restrict_labels(mask)


def _pairs(chunks: Iterable, start: int = 0):
    """Yield (index, probabilities, labels) per chunk of a re-iterable of pairs."""
    for index, chunk in enumerate(chunks, start):
        try:
            probabilities, labels = chunk
        except (TypeError, ValueError):
            raise TypeError(f"chunks: item {index} is not a (probabilities, labels) pair") from None
        yield index, probabilities, labels
