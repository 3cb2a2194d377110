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
float16 input SCP and CCCP read the data once and HCP twice (its first pass also counts every
class's codes of ``p_y``, so that the semantic pass counts the direct rule's size check too);
for float32, 2 and 4 times (the size check is a pass of its own).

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
from hcp._read_log import ReadLog, fingerprint
from hcp._validation import (
    as_probability_array,
    check_calibration_rows,
)
from hcp.calibration import check_streaming_model
from hcp.selection import PassTask, merge_partials, run_stage

# PassTask and merge_partials live in hcp.selection (imported here, as they always were).
__all__ = ["LabelRestrictable", "ReadLog", "check_streaming_model", "fingerprint",
           "fit_stages", "fit_streaming", "run_pass_over_chunks"]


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


def fit_stages(model: Any, n_classes: int, run_pass: Callable[[PassTask], dict],
               max_candidates: int, group_values: np.ndarray | None = None) -> Any:
    """Fit ``model`` exactly; ``run_pass(task)`` applies a :class:`hcp.selection.PassTask` to all
    chunks, merged.

    It runs the model's calibration plan (``model.calibration_plan``,
    :class:`hcp.calibration.CalibrationPlan`), as ``fit`` does. With ``group_values``
    (sorted), the chunks' labels are ``label + K * position`` codes and the plan's stages are
    split by group, as ``fit(..., groups=g)`` splits them.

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
    plan = model.calibration_plan(n_classes, group_values)
    for index, stage in enumerate(plan):
        thresholds, counts, tally, rows = run_stage(stage, run_pass, n_classes, index == 0,
                                                    max_candidates)
        if index == 0:
            check_calibration_rows(rows, "chunks")
            plan.set_rows(rows)
        plan.record(stage, thresholds, counts, tally)
    return plan.done()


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
