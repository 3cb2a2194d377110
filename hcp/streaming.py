"""Exact calibration over data that does not fit in memory.

:func:`fit_streaming` runs an estimator's calibration stages (:mod:`hcp.calibration`) over a
re-iterable of row chunks. Each stage's k-th smallest score per group is found by an exact
radix selection on the float64 bits: the first pass counts rows per group and histograms the
top 16 bits of an order-preserving integer key; each further pass histograms the next 16 bits
of the rows still in the chosen bucket, until few enough candidates remain to be collected and
selected in memory. Memory is bounded by the histograms (``n_groups × 65536`` counts), one chunk
and ``max_candidates`` collected scores — never by the number of rows. The selected value is the
exact k-th smallest score, so the thresholds equal those of an in-memory ``fit`` bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from hcp._validation import (
    as_probability_array,
    check_labels,
    check_n_classes,
    check_probability_values,
)
from hcp.calibration import CalibrationStage

__all__ = ["fit_streaming"]

_SIGN = np.uint64(1 << 63)
_DIGIT_BITS = 16
_DIGITS = 1 << _DIGIT_BITS


def _keys(scores: np.ndarray) -> np.ndarray:
    """Order-preserving uint64 keys of float64 scores (-0.0 is read as +0.0)."""
    bits = np.ascontiguousarray(scores + 0.0, dtype=np.float64).view(np.uint64)
    negative = (bits & _SIGN) != 0
    return np.where(negative, ~bits, bits | _SIGN)


def _value(key: int) -> float:
    key = np.uint64(key)
    bits = key ^ _SIGN if key & _SIGN else ~key
    return float(np.array([bits], dtype=np.uint64).view(np.float64)[0])


def _check_reiterable(chunks: Any, name: str) -> None:
    if iter(chunks) is chunks:
        raise TypeError(
            f"{name}: must be re-iterable (a list, or an object whose __iter__ starts over); "
            "a generator or iterator can only be read once and calibration reads it several times"
        )


def _validated_chunks(chunks: Iterable, n_classes: int | None, check: bool):
    """Yield (probabilities, labels) per chunk; checks values and labels when ``check``."""
    for index, chunk in enumerate(chunks):
        try:
            probabilities, labels = chunk
        except (TypeError, ValueError):
            raise TypeError(f"chunks: item {index} is not a (probabilities, labels) pair") from None
        name = f"chunk {index} probabilities"
        probabilities = as_probability_array(probabilities, name)
        if n_classes is not None:
            check_n_classes(probabilities, n_classes, name)
        if check:
            check_probability_values(probabilities, name)
            labels = check_labels(labels, probabilities.shape[1], probabilities.shape[0],
                                  f"chunk {index} labels")
        else:
            labels = np.asarray(labels, dtype=np.int64)
        yield probabilities, labels


class _RadixSelection:
    """State of one stage's exact per-group selection across passes."""

    def __init__(self, n_groups: int):
        self.n_groups = n_groups
        self.resolved = 0  # leading key bits fixed so far (the same for every active group)
        self.prefix = np.zeros(n_groups, dtype=np.uint64)
        self.residual = np.zeros(n_groups, dtype=np.int64)
        self.active = np.zeros(n_groups, dtype=bool)
        self.result = np.full(n_groups, np.nan)

    def start(self, counts: np.ndarray, ranks: np.ndarray) -> None:
        self.result[ranks > counts] = np.inf
        self.active = (ranks >= 1) & (ranks <= counts)
        self.residual = np.where(self.active, ranks, 0).astype(np.int64)

    def matching(self, keys: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """Rows of active groups whose key starts with the group's current prefix."""
        ok = groups >= 0
        ok[ok] = self.active[groups[ok]]
        if self.resolved:
            shift = np.uint64(64 - self.resolved)
            ok[ok] = (keys[ok] >> shift) == self.prefix[groups[ok]]
        return ok

    def digits(self, keys: np.ndarray) -> np.ndarray:
        shift = np.uint64(64 - self.resolved - _DIGIT_BITS)
        return ((keys >> shift) & np.uint64(_DIGITS - 1)).astype(np.int64)

    def narrow(self, histogram: np.ndarray) -> None:
        """Pick each active group's bucket from a (n_groups, 65536) histogram of digits."""
        for g in np.flatnonzero(self.active):
            cumulative = np.cumsum(histogram[g])
            digit = int(np.searchsorted(cumulative, self.residual[g]))
            before = int(cumulative[digit - 1]) if digit else 0
            self.residual[g] -= before
            self.prefix[g] = (self.prefix[g] << np.uint64(_DIGIT_BITS)) | np.uint64(digit)
        self.resolved += _DIGIT_BITS
        if self.resolved == 64:
            for g in np.flatnonzero(self.active):
                self.result[g] = _value(int(self.prefix[g]))
            self.active[:] = False

    def bucket_sizes(self, histogram: np.ndarray) -> int:
        chosen = self.prefix[self.active] & np.uint64(_DIGITS - 1)
        return int(histogram[np.flatnonzero(self.active), chosen.astype(np.int64)].sum())

    def finish_from_candidates(self, candidates: list[list[np.ndarray]]) -> None:
        for g in np.flatnonzero(self.active):
            values = np.concatenate(candidates[g]) if candidates[g] else np.empty(0)
            r = int(self.residual[g])
            self.result[g] = np.partition(values, r - 1)[r - 1]
        self.active[:] = False


def _histogram(selection: _RadixSelection, keys, groups) -> np.ndarray:
    rows = selection.matching(keys, groups)
    index = groups[rows] * _DIGITS + selection.digits(keys[rows])
    return np.bincount(index, minlength=selection.n_groups * _DIGITS)


def _run_stage(stage: CalibrationStage, chunks, n_classes, check: bool, max_candidates: int,
               progress) -> int:
    """Run one stage over the chunks; returns the number of rows seen."""
    n_groups = stage.n_groups
    selection = _RadixSelection(n_groups)
    counts = np.zeros(n_groups, dtype=np.int64)
    tally = np.zeros(stage.tally_size, dtype=np.int64) if stage.tally_size else None
    histogram = np.zeros(n_groups * _DIGITS, dtype=np.int64)
    selection.active[:] = True  # histogram every group in the first pass; ranks come after
    n_rows = 0
    for probabilities, labels in _validated_chunks(chunks, n_classes, check):
        n_rows += probabilities.shape[0]
        scores, groups, chunk_tally = stage.score_rows(probabilities, labels)
        if groups is None:
            groups = np.zeros(scores.shape[0], dtype=np.int64)
        used = groups[groups >= 0]
        counts += np.bincount(used, minlength=n_groups)[:n_groups]
        if tally is not None and chunk_tally is not None:
            tally += chunk_tally
        histogram += _histogram(selection, _keys(scores), groups)
        progress()
    ranks = stage.ranks(counts, tally)
    selection.start(counts, ranks)
    if selection.active.any():
        selection.narrow(histogram.reshape(n_groups, _DIGITS))
    while selection.active.any():
        collect = selection.bucket_sizes(histogram.reshape(n_groups, _DIGITS)) <= max_candidates
        candidates: list[list[np.ndarray]] = [[] for _ in range(n_groups)]
        histogram = np.zeros(n_groups * _DIGITS, dtype=np.int64)
        for probabilities, labels in _validated_chunks(chunks, n_classes, False):
            scores, groups, _ = stage.score_rows(probabilities, labels)
            if groups is None:
                groups = np.zeros(scores.shape[0], dtype=np.int64)
            keys = _keys(scores)
            if collect:
                rows = selection.matching(keys, groups)
                for g in np.unique(groups[rows]):
                    candidates[g].append(scores[rows][groups[rows] == g])
            else:
                histogram += _histogram(selection, keys, groups)
            progress()
        if collect:
            selection.finish_from_candidates(candidates)
        else:
            selection.narrow(histogram.reshape(n_groups, _DIGITS))
    stage.finish(selection.result, counts, tally)
    return n_rows


def fit_streaming(model: Any, chunks: Iterable, *, max_candidates: int = 4_000_000,
                  progress: bool = False, description: str = "calibrating"):
    """Calibrate ``model`` exactly on row chunks that are read several times, never all held.

    Parameters
    ----------
    model : SplitConformalClassifier, ClassConditionalConformalClassifier or
        HierarchicalConformalClassifier with ``estimator=None``.
    chunks : re-iterable of ``(probabilities (m, K), labels (m,))``
        Iterated once per pass (2–4 passes per calibration stage; HCP has two stages).
    max_candidates : int
        Collect the remaining candidates in memory once at most this many are left.
    progress : bool
        Show a tqdm progress bar over chunk reads.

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
    if getattr(model, "estimator", None) is not None:
        raise ValueError("model: streaming calibration takes probabilities; use estimator=None")
    if max_candidates < 1:
        raise ValueError(f"max_candidates: must be >= 1, got {max_candidates}")
    _check_reiterable(chunks, "chunks")
    # Peek at one chunk for K; the rows are counted during the first pass of the first stage.
    first = next(iter(_validated_chunks(chunks, None, False)), None)
    if first is None:
        raise ValueError("chunks: no chunks to calibrate on")
    n_classes = first[0].shape[1]
    del first
    model._start_fit(n_classes)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(desc=description, unit="chunk")

    def tick() -> None:
        if bar is not None:
            bar.update(1)

    try:
        for index, stage in enumerate(model._stages(n_classes)):
            rows = _run_stage(stage, chunks, n_classes, index == 0, max_candidates, tick)
            if index == 0:
                model.n_calibration_ = rows
    finally:
        if bar is not None:
            bar.close()
    return model
