"""Exact selection over passes: the per-chunk work of a streaming or distributed fit.

:func:`run_stage` runs one calibration stage (:class:`hcp.calibration.CalibrationStage`) to its
exact thresholds through ``run_pass(task)``, a callable that applies a :class:`PassTask` to
every chunk of the data and returns the partial results merged with :func:`merge_partials`.
What runs the passes is the runner's business: a loop over chunks
(:func:`hcp.streaming.fit_streaming`), scans (:func:`hcp.occ.fit_stream`) or Dask workers
(:func:`hcp.occ.distributed.fit_dask`). The selection itself is the exact radix selection on
the float64 bits described in :mod:`hcp.streaming`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from hcp._plane_rows import PlaneRows
from hcp._radix import _DIGIT_BITS, _DIGITS, _keys, _RadixSelection
from hcp._validation import (
    as_probability_array,
    check_labels,
    check_n_classes,
    check_probability_values,
)
from hcp.calibration import N_CODES, CalibrationStage, group_counts, lac_code_scores

__all__ = ["PassTask", "merge_partials", "run_stage", "select_from_codes", "validate_chunk",
           "FIRST", "HISTOGRAM", "COLLECT"]

_CODE_BITS = N_CODES.bit_length() - 1  # a group's codes are its bins g * N_CODES + code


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


#: The kinds of pass: counts and first digits, the next digit's histogram, the candidates.
FIRST, HISTOGRAM, COLLECT = "first", "histogram", "collect"


def _code_digits() -> np.ndarray:
    """First radix digit of the key of each code's score."""
    return (_keys(np.nan_to_num(lac_code_scores())) >> np.uint64(64 - _DIGIT_BITS)).astype(
        np.int64)


class PassTask:
    """The work one pass of one calibration stage does on one chunk of rows.

    Picklable and free of shared state, so the same object runs in a loop over chunks
    (:func:`hcp.streaming.fit_streaming`) or on Dask workers
    (:func:`hcp.occ.distributed.fit_dask`); the partial results it returns are merged by
    :func:`merge_partials` in any order.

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


def select_from_codes(codes: np.ndarray, counts: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """Per group, the ``ranks[g]``-th smallest LAC score of the rows whose float16 codes
    ``codes[g]`` counts (``(G, N_CODES)``): what the first pass of a coded stage selects
    (``+inf`` where the rank exceeds the group's rows, NaN where it is below 1).

    Examples
    --------
    >>> codes = np.zeros((1, N_CODES), dtype=np.int64)
    >>> codes[0, np.array([0.25, 0.5], dtype=np.float16).view(np.uint16)] = [1, 2]
    >>> select_from_codes(codes, np.array([3]), np.array([1])).tolist()
    [0.5]
    """
    selection = _RadixSelection(codes.shape[0])
    selection.start(np.asarray(counts), np.asarray(ranks))
    _select_first_pass(selection, codes, None)
    return selection.result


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
              check: bool, max_candidates: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
    """Select one stage's thresholds exactly; ``run_pass(task)`` applies ``task`` to every
    chunk and returns the merged partials. Returns the thresholds, the group counts, the tally
    (for :meth:`hcp.calibration.CalibrationPlan.record`) and the number of rows seen.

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
    return selection.result, counts, tally, int(first["rows"])
