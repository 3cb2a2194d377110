"""Calibration as a sequence of exact selection stages — shared by in-memory, streaming and
distributed fitting, so all three give bit-identical thresholds by construction.

Every estimator describes its calibration as stages. A stage turns probability rows and labels
into ``(scores, groups, tally)``: float64 scores, the group (usually a class) each score belongs
to, and optional integer counts to be summed over all rows. Once every row has been seen, the
stage is told the per-group counts (and tally) and answers the 1-based rank wanted in each group
(through :func:`hcp.quantile.conformal_rank`); the k-th smallest score per group is then selected
— by :func:`hcp.quantile.kth_smallest_by_group` in memory, by an exact multi-pass radix selection
when streaming — and handed back to the stage, which stores the estimator's fitted attributes.
A later stage may depend on an earlier one (HCP's semantic level needs the geometric thresholds).

Two optional hooks let out-of-memory fitting (:mod:`hcp.streaming`) read the data fewer times,
with the same selected values. A stage whose score on float16 rows is the LAC score ``1 - p_y``
answers :meth:`CalibrationStage.code_rows` with the float16 bit patterns of ``p_y``: such a
score takes at most 2^16 values (:func:`lac_code_scores`), so per-group counts of the patterns
select the k-th smallest score exactly in one pass. A stage whose rows are few (HCP's geometric
level: the rare classes only) sets ``collect_first`` so that its scores are collected during the
first pass.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from hcp._array_api import foreign_namespace, sorted_group_counts, to_numpy
from hcp._plane_rows import PlaneRows
from hcp._validation import BLOCK_ROWS, validated_blocks
from hcp.quantile import kth_smallest_by_group
from hcp.scores import lac_scores

__all__ = ["CalibrationPlan", "CalibrationStage", "check_streaming_model", "float16_codes",
           "group_counts", "lac_code_scores", "run_stages", "stage_rows"]

#: Number of float16 bit patterns (codes of :meth:`CalibrationStage.code_rows`).
N_CODES = 1 << 16


class CalibrationStage(ABC):
    """One exact selection problem of an estimator's calibration.

    Attributes
    ----------
    n_groups : int
        Number of groups whose k-th smallest score is selected.
    tally_size : int
        Length of the integer tally summed over all rows (0 if unused).
    """

    n_groups: int = 1
    tally_size: int = 0
    #: Rows with a group are few: collect their scores in the first streaming pass.
    collect_first: bool = False
    #: :meth:`score_rows` scores every row, in order, and a row's group is its label (CCCP):
    #: in memory the labels then serve as the groups as they are, without a copy.
    groups_are_labels: bool = False
    #: :meth:`code_rows` reads the rows only through :func:`float16_codes`, ``.dtype``,
    #: ``.shape`` and ``rows[index]``, so a :class:`hcp._plane_rows.PlaneRows` (rows gathered
    #: lazily off a scan's class planes) serves it as it is.
    codes_plane_rows: bool = False
    #: The same for :meth:`score_rows` (stages that score a few rows of each chunk).
    scores_plane_rows: bool = False
    #: :meth:`score_rows` takes the rows in any Array API namespace (a torch tensor on its
    #: device) and scores them there with the numpy path's values bit for bit. A stage without
    #: it is given host copies of a device array's rows (:func:`stage_rows`).
    any_namespace: bool = False
    #: Set by :func:`run_stages`: every row is scored exactly once, in order, in this process
    #: (a stage may then keep what a later stage of the same fit reads, or stop work it has
    #: proved unneeded). Streaming and distributed runners leave it False.
    single_pass: bool = False
    #: Rows per validated block when this stage is the first (``None``: the validation's
    #: cache-sized block). A stage that scores a few rows of each block (HCP's rare classes)
    #: takes larger blocks: fewer calls, each still validated in cache-sized pieces.
    first_block_rows: int | None = None

    @abstractmethod
    def score_rows(
        self, probabilities: np.ndarray | PlaneRows, labels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Scores (float64), groups (negative = unused; ``None`` = all in group 0), tally."""

    def code_rows(
        self, probabilities: np.ndarray | PlaneRows, labels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None] | None:
        """Like :meth:`score_rows`, with each score given by its code: a uint16 index into
        :func:`lac_code_scores` (the float16 bit pattern of ``p_y``) — or ``None`` when the
        scores of these rows have no such code (the default)."""
        return None

    def label_mask(self) -> np.ndarray | None:
        """Boolean mask over classes: rows labelled outside it add nothing to this stage
        (``None``: every row counts). Lets a later pass over voxel scans gather fewer rows."""
        return None

    @abstractmethod
    def ranks(self, counts: np.ndarray, tally: np.ndarray | None) -> np.ndarray:
        """1-based rank per group (0 = do not select, > count = ``+inf``), a function of its
        arguments: it sets nothing, so a runner may ask again."""

    @abstractmethod
    def finish(
        self, thresholds: np.ndarray, counts: np.ndarray, tally: np.ndarray | None
    ) -> dict[str, Any] | None:
        """The fitted attributes the selected thresholds give, ``{name: value}``, which the
        plan (:class:`CalibrationPlan`) stores on the estimator. (A stage that stores its
        attributes itself returns ``None``: HCP's fan-out stage with groups, which fits one
        model per group besides the estimator.)"""


def group_counts(groups: Any, n_rows: int, n_groups: int) -> np.ndarray:
    """Rows per group, on the host (a ``None`` groups array means every row is in group 0;
    negative groups are not counted). ``groups`` may be an array of any Array API namespace,
    counted where it lives.

    Examples
    --------
    >>> group_counts(np.array([0, 2, 2, -1]), 4, 3).tolist()
    [1, 0, 2]
    """
    if groups is None:
        counts = np.zeros(n_groups, dtype=np.int64)
        counts[0] = n_rows
        return counts
    if foreign_namespace(groups) is not None:
        return sorted_group_counts(groups, n_groups)
    used = groups[groups >= 0] if (groups < 0).any() else groups
    return np.bincount(used, minlength=n_groups)[:n_groups].astype(np.int64)


def float16_codes(probabilities: np.ndarray | PlaneRows, labels: np.ndarray) -> np.ndarray:
    """The bit pattern (uint16) of ``p_y`` in each row of float16 ``probabilities``.

    Examples
    --------
    >>> P = np.array([[0.25, 0.75], [0.5, 0.5]], dtype=np.float16)
    >>> codes = float16_codes(P, np.array([1, 0]))
    >>> lac_code_scores()[codes].tolist()
    [0.25, 0.5]
    """
    if isinstance(probabilities, PlaneRows):
        return probabilities.label_codes(labels)
    n, k = probabilities.shape
    if not probabilities.flags.c_contiguous:  # e.g. F-ordered rows of a voxel volume
        return probabilities[np.arange(n), labels].view(np.uint16)
    flat = probabilities.reshape(-1)
    return flat[np.arange(0, n * k, k, dtype=np.int64) + labels].view(np.uint16)


_CODE_SCORES: list = []


def lac_code_scores() -> np.ndarray:
    """The float64 LAC score ``1 - p`` of every float16 value ``p``, indexed by its bit pattern
    (NaN patterns give NaN). Computed by :func:`hcp.scores.lac_scores` itself, so a score looked
    up here is the score ``fit`` computes, bit for bit."""
    if not _CODE_SCORES:
        values = np.arange(N_CODES, dtype=np.uint32).astype(np.uint16).view(np.float16)
        with np.errstate(invalid="ignore"):
            table = lac_scores(values.reshape(-1, 1), np.zeros(N_CODES, dtype=np.int64))
        table.setflags(write=False)
        _CODE_SCORES.append(table)
    return _CODE_SCORES[0]


def _concatenate(parts: list, tally_size: int):
    if len(parts) == 1 and foreign_namespace(parts[0][0]) is not None:  # one device block
        return parts[0]
    if not parts:
        return np.empty(0), None, (np.zeros(tally_size, dtype=np.int64) if tally_size else None)
    scores = np.concatenate([part[0] for part in parts])
    if all(part[1] is None for part in parts):
        groups = None
    else:
        groups = np.concatenate(
            [np.zeros(p[0].shape[0], dtype=np.int64) if p[1] is None else p[1] for p in parts]
        )
    tallies = [part[2] for part in parts if part[2] is not None]
    tally = np.sum(tallies, axis=0) if tallies else None
    return scores, groups, tally


#: Rows per block of the stages after the first, which validate nothing: a later stage
#: usually scores a subset of each block (HCP's semantic level: the non-background rows), and
#: larger blocks give it arrays long enough that numpy's per-call cost does not dominate.
LATER_BLOCK_ROWS = 1 << 17


def stage_rows(stage: CalibrationStage, probabilities: Any, labels: Any):
    """``stage.score_rows`` of rows in any namespace: as they are for a stage that scores any
    namespace, else on host copies (the one place a device array is re-scored by the numpy
    code: exact for every stage)."""
    if stage.any_namespace or foreign_namespace(probabilities) is None:
        return stage.score_rows(probabilities, labels)
    return stage.score_rows(to_numpy(probabilities), to_numpy(labels))


class CalibrationPlan:
    """An estimator's calibration, which every runner executes the same way.

    ``fit`` (rows in memory, :func:`run_stages`), :func:`hcp.streaming.fit_streaming` and
    :func:`hcp.occ.fit_stream` (passes over chunks or scans) and
    :func:`hcp.occ.distributed.fit_dask` (passes on Dask workers) all run the plan of
    ``model.calibration_plan(n_classes, group_values)``, so they fit the same model:

    1. making the plan checks the parameters and resets the learned state;
    2. iterating it gives the stages in order (:class:`CalibrationStage`: scores and a group
       per row, the ranks wanted per group); the runner selects each stage's k-th smallest
       score per group, exactly, and gives the thresholds, the group counts and the tally to
       :meth:`record`, which stores the attributes the stage's ``finish`` returns — before it
       asks for the next stage, which may be built from them (HCP's semantic level reads the
       geometric thresholds);
    3. :meth:`set_rows` stores the number of calibration rows once the runner knows it, and
       :meth:`done` closes the fit.

    With ``group_values`` (Mondrian groups, sorted), the rows' labels are
    ``label + K * position`` codes and every stage is split by group.

    Examples
    --------
    A runner of its own: the rows in memory, every stage's thresholds by
    :func:`hcp.quantile.kth_smallest_by_group`.

    >>> import numpy as np, hcp
    >>> from hcp.quantile import kth_smallest_by_group
    >>> P = np.random.default_rng(0).dirichlet(np.ones(3), 500); y = P.argmax(1)
    >>> model = hcp.ClassConditionalConformalClassifier(alpha=0.1)
    >>> plan = model.calibration_plan(3)
    >>> plan.set_rows(500)
    >>> for stage in plan:
    ...     scores, groups, tally = stage.score_rows(P, y)
    ...     counts = np.bincount(groups, minlength=stage.n_groups)
    ...     ranks = stage.ranks(counts, tally)
    ...     plan.record(stage, kth_smallest_by_group(scores, groups, ranks, stage.n_groups),
    ...                 counts, tally)
    >>> plan.done().thresholds_.tolist() == (
    ...     hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(P, y).thresholds_.tolist())
    True
    """

    def __init__(self, model: Any, n_classes: int, group_values: np.ndarray | None = None):
        if group_values is not None and not getattr(model, "_supports_groups", False):
            raise ValueError(f"groups: {type(model).__name__} does not calibrate by groups")
        self.model, self.n_classes, self.group_values = model, int(n_classes), group_values
        model._start_fit(self.n_classes)
        if group_values is None:
            self._stages = model._stages(self.n_classes)
        else:
            model.group_values_ = group_values
            self._stages = model._grouped_stages(self.n_classes, int(group_values.shape[0]))

    def __iter__(self):
        return iter(self._stages)

    def record(self, stage: CalibrationStage, thresholds: np.ndarray, counts: np.ndarray,
               tally: np.ndarray | None) -> None:
        """Store what ``stage.finish(thresholds, counts, tally)`` returns on the estimator."""
        fitted = stage.finish(thresholds, counts, tally)
        for name, value in (fitted or {}).items():
            setattr(self.model, name, value)

    def set_rows(self, n_rows: int) -> None:
        """Store the number of calibration rows (``n_calibration_``)."""
        self.model.n_calibration_ = int(n_rows)

    def done(self) -> Any:
        """Close the fit (a model fitted without groups has no group attributes); returns
        the estimator."""
        if self.group_values is None and hasattr(self.model, "_clear_groups"):
            self.model._clear_groups()
        return self.model


def run_stages(plan: Any, probabilities: Any, labels: Any, name: str = "X") -> None:
    """Run a calibration plan (:class:`CalibrationPlan`, or any iterable of stages with a
    ``record`` method) on rows held in memory.

    numpy rows are scored in cache-sized blocks; during the first stage each block's values
    are validated just before it is scored, so checking costs no extra pass over memory. An
    Array API array (validated where it lives, with its labels in its namespace) is one block:
    the stages score it on its device where they can (:func:`stage_rows`), and scores on the
    device are selected there with exact order statistics
    (:func:`hcp.quantile.kth_smallest_by_group`). Either way the thresholds are the numpy
    path's float64 values.
    """
    device = foreign_namespace(probabilities) is not None
    for index, stage in enumerate(plan):
        if device:
            blocks: Any = [(slice(None), probabilities)]
        elif index == 0:
            blocks = validated_blocks(probabilities, name,
                                      block_rows=stage.first_block_rows or BLOCK_ROWS)
        else:
            blocks = validated_blocks(probabilities, name, block_rows=LATER_BLOCK_ROWS,
                                      check=False)
        parts, counts = [], np.zeros(stage.n_groups, dtype=np.int64)
        stage.single_pass = True
        for rows, block in blocks:
            scores, groups, tally = stage_rows(stage, block, labels[rows])
            if tally is not None:
                tally = np.asarray(tally, dtype=np.int64)
            # Counted per block while its groups are in cache, not in a pass of their own.
            counts += group_counts(groups, scores.shape[0], stage.n_groups)
            parts.append((scores, None, tally) if stage.groups_are_labels else
                         (scores, groups, tally))
        scores, groups, tally = _concatenate(parts, stage.tally_size)
        if stage.groups_are_labels:
            groups = labels if foreign_namespace(scores) is not None or not device else (
                to_numpy(labels))
        ranks = stage.ranks(counts, tally)
        thresholds = kth_smallest_by_group(scores, groups, ranks, stage.n_groups, counts)
        plan.record(stage, thresholds, counts, tally)


def check_streaming_model(model: Any, max_candidates: int) -> None:
    """Refuse what no out-of-memory fit (streaming, Dask) can calibrate: a model that wraps an
    estimator (these fits take probabilities), and ``max_candidates`` below 1.

    Examples
    --------
    >>> import hcp
    >>> check_streaming_model(hcp.SplitConformalClassifier(alpha=0.1), 0)
    Traceback (most recent call last):
    ...
    ValueError: max_candidates: must be >= 1, got 0
    """
    if getattr(model, "estimator", None) is not None:
        raise ValueError("model: out-of-memory calibration takes probabilities; use "
                         "estimator=None")
    if max_candidates < 1:
        raise ValueError(f"max_candidates: must be >= 1, got {max_candidates}")
