"""Hierarchical conformal prediction (HCP, Algorithm 1 of the α-OCC paper, and a direct rule).

Two levels. The geometric level decides "occupied or background" with conformal thresholds
calibrated on the rare classes ``Y_r`` only, so that each rare class is flagged as occupied with
probability at least ``1 - α_o^y``. The semantic level then builds class-conditional LAC sets
for the rows flagged occupied. ``rule="paper"`` calibrates them at the per-class level ``α_s^y``
of Proposition 1 (plug-in: coverage ``(1 - α_s^y)(1 - α_o^y) = 1 - α_y`` with the empirical
``α_o^y``); ``rule="direct"`` (the default) runs one conformal step per class over all of its
calibration rows on the composite score "``1 - p_y`` if the row passes the gate, +inf
otherwise", which is exact for every class the gate is not fitted on (docs/math.md). A class
whose target the gate cannot reach is calibrated without the gate (``unattainable="cccp"``).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from hcp._array_api import (
    from_numpy,
    host_fallback,
    scatter_rows,
    screened_at_most,
)
from hcp._base import ConformalClassifierMixin
from hcp._gate_bounds import SCREEN_MARGIN as _MARGIN
from hcp._gate_bounds import Float32KL as _Float32KL  # noqa: F401 (old name, importable)
from hcp._gate_bounds import float_floor as _float_floor
from hcp._gate_bounds import kl_lower_bound as _kl_lower_bound  # noqa: F401
from hcp._gate_bounds import kl_mass_floor as _kl_mass_floor  # noqa: F401
from hcp._gate_bounds import xlogx_over as _xlogx_over  # noqa: F401
from hcp._groups import GROUP_ATTRIBUTES
from hcp._hierarchical_groups import (
    GROUP_EXTRA_ATTRIBUTES,
    check_hcp_group_state,
    group_guarantees,
    group_occupied_builder,
    group_set_builder,
    grouped_stages,
)
from hcp._sets import FloorComparison, RowFill, lac_floors
from hcp._validation import (
    SUM_TOLERANCE,
    check_alpha,
    check_class_alpha,
    check_class_index,
    check_class_set,
    check_real,
)
from hcp.alpha import semantic_alpha
from hcp.calibration import CalibrationStage, float16_codes
from hcp.persistence import (
    LOWEST_LABEL_SCORE,
    check_infinite_where,
    check_lowest_score,
    check_same,
    register,
    saved_array,
    saved_counts,
)
from hcp.quantile import conformal_rank, conformal_ranks, minimum_calibration_size
from hcp.risk import ConformalRiskControl, LossCurves
from hcp.score_objects import GeometricScore, geometric_score, saved_geometric_score
from hcp.scores import (
    DEFAULT_EPSILON,
    GEOMETRIC_SCORE_NAMES,
    background_mask,
    lac_scores,
    row_sum,
)
from hcp.tree import LabelTree

__all__ = ["HierarchicalConformalClassifier", "GEOMETRIC_SCORE_NAMES", "RULE_NAMES",
           "UNATTAINABLE_NAMES", "SIZE_MARGIN"]

#: How the semantic level is calibrated: one conformal step per class over all of its rows
#: through the gate (``"direct"``), or Proposition 1's plug-in level (``"paper"``).
RULE_NAMES = ("direct", "paper")
#: What a class gets whose target the gate cannot reach: its CCCP threshold on every row
#: (``"cccp"``), or Algorithm 1's +inf inside the gate (``"keep"``).
UNATTAINABLE_NAMES = ("cccp", "keep")

#: The direct rule calibrates a class without the gate when its gated sets would hold more
#: than this many times its CCCP set entries on the calibration rows. The margin keeps the
#: choice away from near-ties, where a choice that flips from one calibration set to the next
#: would cost coverage (docs/math.md, "The fallback").
SIZE_MARGIN = 1.25

class _GeometricStage(CalibrationStage):
    """Algorithm 1, lines 2-5: q_o^y on the geometric scores of rows labelled y, y in Y_r."""

    collect_first = True  # rare-class rows: a few per 10^4 voxels
    codes_plane_rows = scores_plane_rows = True  # both index the rare-class rows

    def __init__(self, model: HierarchicalConformalClassifier):
        self.model = model
        self.n_groups = model.rare_classes_.shape[0]
        self.position = np.full(model.n_classes_, -1, dtype=np.int64)
        self.position[model.rare_classes_] = np.arange(self.n_groups)

    def _rows(self, labels: np.ndarray) -> np.ndarray:
        """The rows labelled with a rare class."""
        rare = self.model.rare_classes_
        if rare.shape[0] > 4:
            return np.flatnonzero(self.position[labels] >= 0)
        # a few comparisons beat a lookup that gathers through every label
        wanted = labels == rare[0]
        for y in rare[1:]:
            wanted |= labels == y
        return np.flatnonzero(wanted)

    def score_rows(self, probabilities, labels):
        rows = self._rows(labels)
        groups = self.position[labels[rows]]
        scores = self.model._geometric_scores_of_labels(probabilities[rows], labels[rows])
        return scores, groups, None

    def label_mask(self):
        return self.model.is_rare_

    def code_rows(self, probabilities, labels):
        if probabilities.dtype != np.float16:
            return None
        rows = self._rows(labels)
        codes = self.model._gate().float16_codes(probabilities[rows], labels[rows])
        return None if codes is None else (codes, self.position[labels[rows]], None)

    def ranks(self, counts, tally):
        missing = self.model.rare_classes_[counts == 0]
        if missing.size:
            raise ValueError(
                f"rare_classes: class {missing.tolist()} has no calibration rows; HCP cannot "
                "calibrate its occupied recall (add calibration data or drop it from rare_classes)"
            )
        return conformal_ranks(counts, self.model.occupied_alpha_[self.model.rare_classes_])

    def finish(self, thresholds, counts, tally):
        model = self.model
        gates = np.full(model.n_classes_, np.nan)
        gates[model.rare_classes_] = thresholds
        return {"occupied_thresholds_": gates}


class _SemanticStage(CalibrationStage):
    """Algorithm 1, lines 6-16 (``rule="paper"``) or the direct rule: α_o^y of non-rare
    classes, α_s^y, and q_s^y on occupied rows.

    Groups ``0..K-1`` hold the gated rows' scores of each class. With
    ``unattainable="cccp"``, groups ``K..2K-1`` hold every row's score of each class, so the
    CCCP threshold of a class the gate cannot serve is selected in the same pass: whether a
    class falls back is known from the counts alone (its gated rank exceeds its gated rows).
    """

    codes_plane_rows = scores_plane_rows = True  # both index the non-background rows

    def __init__(self, model: HierarchicalConformalClassifier):
        self.model = model
        self.with_fallback = model.unattainable == "cccp"
        self.n_groups = model.n_classes_ * (2 if self.with_fallback else 1)
        self.tally_size = model.n_classes_
        self.occupied_of: dict = {}  # occupied-mask functions per input dtype

    def _with_fallback_rows(self, scores, row_labels, occupied):
        """Gated scores in groups ``y``; with the fallback, every score again in ``K + y``."""
        if not self.with_fallback:
            return scores[occupied], row_labels[occupied]
        return (np.concatenate([scores[occupied], scores]),
                np.concatenate([row_labels[occupied], row_labels + self.model.n_classes_]))

    def _gated(self, probabilities, labels):
        """The non-background rows, their labels, which are predicted occupied, and the misses
        per class."""
        model = self.model
        rows = np.flatnonzero(~model.background_[labels])
        if probabilities.dtype not in self.occupied_of:
            self.occupied_of[probabilities.dtype] = model._occupied_builder(probabilities.dtype)
        block, row_labels = probabilities[rows], labels[rows]
        occupied = self.occupied_of[probabilities.dtype](block)
        if model.gated_nodes_.size:  # a tree: every gate on the label's path must pass too
            inside = np.flatnonzero(occupied)
            passes = model._path_passes(np.asarray(block[inside]))
            occupied[inside] = passes[np.arange(inside.shape[0]), row_labels[inside]]
        misses = np.bincount(row_labels[~occupied], minlength=model.n_classes_)
        return block, row_labels, occupied, misses.astype(np.int64)

    def label_mask(self):
        return ~self.model.background_

    def score_rows(self, probabilities, labels):
        block, row_labels, occupied, misses = self._gated(probabilities, labels)
        scores, groups = self._with_fallback_rows(lac_scores(block, row_labels), row_labels,
                                                  occupied)
        return scores, groups, misses

    def code_rows(self, probabilities, labels):
        if probabilities.dtype != np.float16:
            return None
        block, row_labels, occupied, misses = self._gated(probabilities, labels)
        codes, groups = self._with_fallback_rows(float16_codes(block, row_labels), row_labels,
                                                 occupied)
        return codes, groups, misses

    def _levels(self, counts, tally):
        """Per class: the gated rows, all rows, the plug-in α_o^y and Proposition 1's α_s^y
        (a function of the counts and the misses: nothing is stored)."""
        model = self.model
        k = model.n_classes_
        hits, misses = counts[:k], tally
        total = hits + misses
        occupied_alpha = model.occupied_alpha_.copy()
        # A gate chosen over scans (occupied_risk) has no voxel-level α_o: its rare classes
        # take the plug-in miss rate too.
        plug_in = ~model.background_ & (~model.is_rare_ | model._scan_gated()) & (total > 0)
        occupied_alpha[plug_in] = misses[plug_in] / total[plug_in]
        # A non-rare class absent from calibration has no α_o: its threshold is +inf.
        occupied_alpha[~model.background_ & ~model.is_rare_ & (total == 0)] = np.nan
        return hits, total, occupied_alpha, semantic_alpha(model.alpha_, occupied_alpha)

    def ranks(self, counts, tally):
        model = self.model
        hits, total, occupied_alpha, semantic = self._levels(counts, tally)
        ranks = (_direct_ranks(model, total) if model.rule == "direct" else
                 self._paper_ranks(hits, occupied_alpha, semantic))
        if not self.with_fallback:
            return ranks
        # A class whose gated rank lands beyond its gated rows (on a +inf) falls back to its
        # CCCP rank over all of its rows. The direct rule also compares every class's two
        # sets (see _SizeStage), so it selects the CCCP threshold of each.
        wanted = ~model.background_ & ((ranks > hits) | (model.rule == "direct"))
        fallback = conformal_ranks(total, np.where(wanted, model.alpha_, np.nan))
        return np.concatenate([ranks, fallback])

    def _paper_ranks(self, hits, occupied_alpha, semantic):
        """Proposition 1: rank at level α_s^y among the gated rows of y."""
        model = self.model
        ranks = np.zeros(model.n_classes_, dtype=np.int64)
        for y in np.flatnonzero(~model.background_):
            a_s = semantic[y]
            if np.isnan(a_s):
                ranks[y] = hits[y] + 1  # no calibration rows: +inf
            elif a_s == 0:  # (1 - 0)(1 - α_o) = 1 - α: reached by keeping the class (+inf)
                ranks[y] = hits[y] + 1
            elif a_s < 0:
                ranks[y] = hits[y] + 1
                if model.unattainable == "keep":  # the fallback warns once, in finish
                    reach = 1.0 - occupied_alpha[y]
                    warnings.warn(
                        f"class {y}: target coverage {1 - model.alpha_[y]:.4g} is unattainable "
                        f"through the geometric gate (occupied recall {reach:.4g} on "
                        f"calibration, semantic alpha {a_s:.4g} < 0); its semantic threshold "
                        f"is +inf and its coverage can reach at most {reach:.4g}",
                        UserWarning,
                        stacklevel=4,
                    )
            else:
                ranks[y] = conformal_rank(int(hits[y]), float(a_s))
        return ranks

    def finish(self, thresholds, counts, tally):
        model = self.model
        k = model.n_classes_
        _, _, occupied_alpha, semantic = self._levels(counts, tally)
        gated = thresholds[:k].copy()
        gated[model.background_] = np.nan
        self.unreached = _unreached_classes(model, gated)
        fallback = np.full(k, np.nan)
        fitted = {"occupied_alpha_": occupied_alpha, "semantic_alpha_": semantic,
                  "semantic_thresholds_": gated, "occupied_hits_": counts[:k].copy(),
                  "occupied_misses_": tally, "fallback_thresholds_": fallback,
                  "fallback_classes_": np.zeros(0, dtype=np.int64)}
        # What the size stage reads (this stage's own state, not the model's).
        self.size_candidates = np.zeros(0, dtype=np.int64)
        self.gated_thresholds = gated
        if self.with_fallback:
            cccp = thresholds[k:]
            fallback[self.unreached] = cccp[self.unreached]
            fitted["fallback_classes_"] = self.unreached
            self.fallback_thresholds = fallback
            if model.rule == "direct":
                # The gated threshold is never below CCCP's (the k-th smallest of a subset);
                # where it is above, the gate may cost more set entries than it saves.
                finite = ~model.background_ & np.isfinite(gated)
                self.size_candidates = np.flatnonzero(finite & (gated > np.where(
                    finite, cccp, np.inf)))
                self.cccp_thresholds = cccp
        return fitted


class _SizeStage(CalibrationStage):
    """The direct rule's last check (``unattainable="cccp"``): per candidate class, the set
    entries its gated threshold and its CCCP threshold give on all calibration rows. A class
    whose gated sets are larger than ``SIZE_MARGIN`` times its CCCP sets is calibrated without
    the gate, like an unreachable one.

    Nothing is selected: the counts are the stage's tally (``2K``: gated, then CCCP)."""

    n_groups = 1

    def __init__(self, model: HierarchicalConformalClassifier, semantic: _SemanticStage):
        self.model = model
        self.tally_size = 2 * model.n_classes_
        self.classes = semantic.size_candidates
        self.gated = semantic.gated_thresholds[self.classes]
        self.cccp = semantic.cccp_thresholds[self.classes]
        self.fallback = semantic.fallback_thresholds
        self.occupied_of: dict = {}
        self.floors: dict = {}

    def _floors(self, dtype):
        if dtype not in self.floors:
            # occupied_of first: Dask's threads share this stage, and a thread that finds the
            # floors goes on to read occupied_of
            self.occupied_of[dtype] = self.model._occupied_builder(dtype)
            self.floors[dtype] = (lac_floors(self.gated, dtype), lac_floors(self.cccp, dtype))
        return self.floors[dtype]

    @staticmethod
    def _passes(columns, floors):
        """(n, m) bool: the candidate columns at or above their floors. float16 columns come
        as their bit patterns with the sign bit dropped (-0.0 read as +0.0), whose order is
        that of the non-negative float16 values: several times faster than numpy's float16
        comparison."""
        if columns.dtype != np.uint16:  # not float16 bit patterns: compare the values
            return columns >= floors[None, :]
        floor_bits = np.where(floors <= 0, 0, floors.astype(np.float16).view(np.uint16))
        return columns >= floor_bits.astype(np.uint16)[None, :]

    def score_rows(self, probabilities, labels):
        k = self.model.n_classes_
        gated_floors, cccp_floors = self._floors(probabilities.dtype)
        columns = probabilities[:, self.classes]
        if columns.dtype == np.float16:
            columns = columns.view(np.uint16) & np.uint16(0x7FFF)
        tally = np.zeros(2 * k, dtype=np.int64)
        count = lambda passes: np.add.reduce(passes.view(np.uint8), axis=0,  # noqa: E731
                                             dtype=np.int64)
        tally[k + self.classes] = count(self._passes(columns, cccp_floors))
        passing = self._passes(columns, gated_floors)
        # The gate is evaluated only on rows where some candidate passes its gated floor.
        rows = np.flatnonzero(np.add.reduce(passing.view(np.uint8), axis=1))
        if rows.size:
            kept = rows[self.occupied_of[probabilities.dtype](probabilities[rows])]
            inside = passing[kept]
            if self.model.gated_nodes_.size:  # a tree: the gates on each class's path too
                path = self.model._path_passes(np.asarray(probabilities[kept]))
                inside = inside & path[:, self.classes]
            tally[self.classes] = count(inside)
        return np.empty(0), None, tally

    def ranks(self, counts, tally):
        return np.zeros(1, dtype=np.int64)

    def finish(self, thresholds, counts, tally):
        k = self.model.n_classes_
        larger = tally[self.classes] > SIZE_MARGIN * tally[k + self.classes]
        switched = self.classes[larger]
        self.entries = {int(c): (int(tally[c]), int(tally[k + c])) for c in switched}
        fallback = self.fallback.copy()
        fallback[switched] = self.cccp[larger]
        return {"fallback_thresholds_": fallback,
                "fallback_classes_": np.flatnonzero(~np.isnan(fallback))}


class _NodeGateStage(CalibrationStage):
    """The gates of the tree's internal nodes below ``occupied`` (``tree=``): for each such
    node ``v`` with rare leaves under it and each rare leaf ``y`` under ``v``, the conformal
    quantile at ``α_o^y`` of ``v``'s geometric score on the rows labelled ``y``."""

    collect_first = True  # rare-class rows only
    scores_plane_rows = True  # indexes the rare-class rows

    def __init__(self, model: HierarchicalConformalClassifier):
        self.model = model
        nodes = model.gated_nodes_
        under = model.tree_.membership[nodes] & model.is_rare_[None, :]  # (M_g, K)
        self.pair_of = np.full(under.shape, -1, dtype=np.int64)
        self.pair_of[under] = np.arange(int(under.sum()))
        self.pairs = np.argwhere(under)  # (pair, 2): gated node position, rare leaf
        self.n_groups = int(self.pairs.shape[0])

    def score_rows(self, probabilities, labels):
        model = self.model
        rare_rows = np.flatnonzero(model.is_rare_[labels])
        parts, groups = [], []
        for position in range(model.gated_nodes_.shape[0]):  # a few nodes
            pair = self.pair_of[position, labels[rare_rows]]
            rows = rare_rows[pair >= 0]
            if rows.size:
                parts.append(model._node_scores(position, np.asarray(probabilities[rows]),
                                                labels[rows]))
                groups.append(pair[pair >= 0])
        if not parts:
            return np.empty(0), np.empty(0, dtype=np.int64), None
        return np.concatenate(parts), np.concatenate(groups), None

    def label_mask(self):
        return self.model.is_rare_

    def ranks(self, counts, tally):
        return conformal_ranks(counts, self.model.occupied_alpha_[self.pairs[:, 1]])

    def finish(self, thresholds, counts, tally):
        model = self.model
        table = np.full((model.gated_nodes_.shape[0], model.n_classes_), np.nan)
        table[self.pairs[:, 0], self.pairs[:, 1]] = thresholds
        return {"node_gate_thresholds_": table}


def _direct_ranks(model: HierarchicalConformalClassifier, total: np.ndarray) -> np.ndarray:
    """The direct rule: for each non-background class, the conformal rank at level α_y among
    ALL of its calibration rows, applied to the composite score (``1 - p_y`` on gated rows,
    +inf elsewhere). The gated scores are the finite ones, so this rank selects among them;
    a rank above the class's gated count lands on a +inf (the threshold is +inf).

    A rare class's rows also fit the gate, which costs at most ``1/(n + 1)`` of coverage
    (docs/math.md): its rank is one higher, so its guarantee is exact as well."""
    alphas = np.where(model.background_, np.nan, model.alpha_)
    return conformal_ranks(total, alphas) + _rank_bumps(model)


def _rank_bumps(model: HierarchicalConformalClassifier) -> np.ndarray:
    """``(K,)`` int: how many ranks the direct rule adds to each class — one per gate on its
    path that is fitted on its own rows (the top gate for a rare class, and in a tree every
    gated node above a rare leaf: docs/math.md); 0 for every other class."""
    bumps = model.is_rare_.astype(np.int64)
    if model.gated_nodes_.size:
        under = model.tree_.membership[model.gated_nodes_] & model.is_rare_[None, :]
        bumps += under.sum(axis=0)
    return bumps


def _unreached_classes(model: HierarchicalConformalClassifier,
                       gated: np.ndarray) -> np.ndarray:
    """Non-background classes whose gated threshold (``gated``) is +inf: the rank fell on a
    +inf (or beyond the class's rows), so the gate cannot deliver their target."""
    return np.flatnonzero(~model.background_ & (gated == np.inf))


def _rows_needed(alpha: float, extra: int) -> int:
    """Smallest row count whose rank (plus ``extra``) is within the rows."""
    n = minimum_calibration_size(alpha)
    while conformal_rank(n, alpha) + extra > n:
        n += 1
    return n


def _warn_fallback(model: HierarchicalConformalClassifier, unreached: np.ndarray,
                   entries: dict) -> None:
    """One warning naming every class the gate cannot bring to its target (and why: its gate
    recall or its row count) and every class whose gated sets would be larger than CCCP's."""
    if model.rule == "paper" and model.unattainable == "keep":
        return  # Algorithm 1's own per-class warnings were given by the rank stage
    hits, misses = model.occupied_hits_, model.occupied_misses_
    bumps = _rank_bumps(model) if model.rule == "direct" else np.zeros(model.n_classes_, int)
    reasons = []
    for y in unreached.tolist():
        n, target = int(hits[y] + misses[y]), 1.0 - float(model.alpha_[y])
        extra = int(bumps[y])
        needed = _rows_needed(float(model.alpha_[y]), extra)
        if n < needed:
            reasons.append(f"class {y} ({n} calibration rows, target {target:.4g} needs "
                           f"at least {needed})")
        else:
            reasons.append(f"class {y} (gate recall {hits[y] / n:.4g} on {n} calibration "
                           f"rows, target {target:.4g})")
    parts = []
    if reasons:
        parts.append(f"{', '.join(reasons)}: target coverage is unattainable through the "
                     "geometric gate")
    if entries:
        parts.append(", ".join(
            f"class {c} ({inside} set entries through the gate on the calibration rows, "
            f"{without} without)" for c, (inside, without) in entries.items())
            + f": through the gate its sets would hold more than {SIZE_MARGIN:g} times the "
            "entries of its CCCP sets")
    then = ("calibrated without the gate: its CCCP threshold applies to every row "
            "(fallback_classes_)" if model.unattainable == "cccp" else
            "kept in every gated row (unattainable='keep'): coverage at most the gate recall")
    warnings.warn("; ".join(parts) + f"; {then}", UserWarning, stacklevel=4)


def _gate_passes(gate: GeometricScore, rows: np.ndarray, rare: np.ndarray,
                 thresholds: np.ndarray, scores_of: Any) -> np.ndarray:
    """``(n,)`` bool: whether each row passes a gate with threshold ``thresholds[j]`` for rare
    class ``rare[j]``; ``scores_of(labels)`` scores the rows for those labels. A floor score
    compares ``p_y`` with its floors in the rows' dtype; another per-class score is scored
    for each rare class; a label-free one once, against the largest threshold."""
    floors = gate.floors(thresholds, rows.dtype)
    if floors is not None:
        return np.asarray((rows[:, rare] >= floors[None, :]).any(axis=1))
    if gate.per_class:
        passes = np.zeros(rows.shape[0], dtype=bool)
        for label, threshold in zip(rare.tolist(), np.asarray(thresholds).tolist(),
                                    strict=True):  # a few rare classes
            passes |= scores_of(np.full(rows.shape[0], label, dtype=np.int64)) <= threshold
        return passes
    return scores_of(np.zeros(rows.shape[0], dtype=np.int64)) <= np.max(thresholds)


@register
class HierarchicalConformalClassifier(ConformalClassifierMixin):
    """Hierarchical conformal classifier (HCP): occupied recall for rare classes, then
    class-conditional sets only where the geometric level says "occupied".

    Calibration (Algorithm 1 of the α-OCC paper):

    1. For each rare class ``y`` in ``rare_classes``, ``q_o^y`` is the conformal quantile, at
       level ``α_o^y``, of the geometric scores of the calibration rows labelled ``y``. A row is
       *predicted occupied* iff some rare class passes: ``s_geo(x, y) <= q_o^y``.
    2. For every non-background class ``y``: among its calibration rows, ``tp_y`` are predicted
       occupied and ``fn_y`` are not. Non-rare classes take the plug-in ``α_o^y = fn/(tp+fn)``;
       ``α_s^y = 1 - (1 - α_y)/(1 - α_o^y)`` (Proposition 1) and ``q_s^y`` is the conformal
       quantile of ``1 - p_y`` over the predicted-occupied rows labelled ``y`` at level ``α_s^y``.

    That is ``rule="paper"``. The default ``rule="direct"`` replaces step 2 by one conformal step
    per non-background class ``y`` over ALL of its ``n_y`` calibration rows: ``q_s^y`` is the
    conformal quantile at level ``α_y`` of the composite score ``1 - p_y`` on predicted-occupied
    rows and ``+inf`` on the others, i.e. the ``k``-th smallest gated score with
    ``k = ceil((n_y + 1)(1 - α_y))``. For a class the gate is not fitted on (every non-rare
    class) this gives ``P(y in C(x) | Y = y) >= 1 - α_y`` exactly (docs/math.md).

    A class whose gated threshold is +inf (its rank falls on a +inf: the gate's recall of it is
    below the target, or it has too few rows) cannot reach its target through the gate. With
    ``unattainable="cccp"`` (default) it is calibrated without the gate: its CCCP threshold
    (``1 - p_y`` over all its rows at ``α_y``) applies to every row, gated or not; the fitted
    model lists these classes in ``fallback_classes_`` and warns once, naming each with the gate
    recall (or the row count) that made its target unreachable. Under the direct rule a class
    whose gated sets would hold more than :data:`hcp.hierarchical.SIZE_MARGIN` times its CCCP
    set entries on the calibration rows falls back the same way. ``unattainable="keep"`` keeps
    Algorithm 1's +inf inside the gate: the class is in every gated row's set and its coverage is
    the gate's recall of it. ``rule="paper", unattainable="keep"`` is Algorithm 1 bit for bit.

    Prediction: rows not predicted occupied get the background class(es) (plus any fallback
    class that passes its threshold); occupied rows get ``{y not background : 1 - p_y <= q_s^y}``
    (fallback classes: their CCCP threshold), which may be empty ("occupied, class unknown").

    Groups (Mondrian, ``fit(X, y, groups=g)``, e.g. range bands): both levels are calibrated
    per (class, group) — each rare class's gate ``q_o^{y,g}`` on its rows in group ``g``, each
    class's direct-rule threshold ``q^{y,g}`` on its rows in ``g`` through ``g``'s gate, the
    fallbacks decided within ``g`` — so each group's fit is HCP without groups on the group's
    rows and ``P(y in C(x) | Y = y, G = g) >= 1 - α_y`` holds per cell (docs/math.md, "HCP
    with groups"). A cell with too few rows (for its gate level ``α_o^y`` or its CCCP rank at
    ``α_y``) is predicted by the fit without groups, whose attributes the model keeps as its
    own, and is named in ``group_fallback_`` and one warning. ``predict_set``,
    ``predict_occupied`` and ``predict_node`` then take the rows' groups. Needs
    ``rule="direct"`` and no ``occupied_risk``.

    Parameters
    ----------
    estimator : object with ``predict_proba`` or None
        A fitted classifier; ``None`` means ``X`` holds ``(n, K)`` probabilities.
    alpha : float or array of length K
        Target class error rates ``α_y`` (entries of background classes are ignored).
    rare_classes : int or collection of int
        The rare, safety-critical classes ``Y_r`` whose occupied recall is guaranteed.
    occupied_alpha : float, dict, array of length K, or "even"
        ``α_o^y`` for the rare classes: one value, ``{class: α_o}``, a per-class array, or
        ``"even"`` for the even split ``1 - α_o = sqrt(1 - α_y)``.
    empty_class : int or collection of int
        Background class index (0 for SemanticKITTI, 17 for Occ3D) or several (the KL reference
        then puts ε on each of them).
    geometric_score : {"kl", "lac", "occupied"} or hcp.score_objects.GeometricScore
        ``"kl"``: Eq. 3 (:func:`hcp.scores.kl_scores`); ``"lac"``: the per-rare-class class score
        ``1 - p_y``; ``"occupied"``: ``1 - sum of non-background probabilities``; or a score
        object (:class:`hcp.score_objects.KL`, ``ClassScore``, ``Occupied``, or a custom
        :class:`hcp.score_objects.GeometricScore`, whose gate is exact but screens fewer rows).
    epsilon : float
        ε of the KL reference (default :data:`hcp.scores.DEFAULT_EPSILON` = 1e-3).
    rule : {"direct", "paper"}
        Semantic calibration: one exact conformal step per class through the gate
        (``"direct"``, default) or Proposition 1's plug-in level ``α_s^y`` (``"paper"``).
    unattainable : {"cccp", "keep"}
        A class whose target the gate cannot reach: its CCCP threshold on every row
        (``"cccp"``, default), or +inf inside the gate as in Algorithm 1 (``"keep"``).
    tree : None, :class:`hcp.LabelTree` or dict
        A label tree whose root has two children: the background classes and ``occupied``
        (everything else). ``None`` is that two-level tree and gives the same sets. Below
        ``occupied``, every internal node with a rare leaf under it carries a gate of its own:
        the geometric score with the classes outside the node as the background, calibrated
        on the node's rare leaves at their ``α_o^y``. A class is then kept only where every
        gate on its path passes, and calibrated by the direct rule on that composite score
        (docs/math.md: an exact class-conditional guarantee per leaf; a rare leaf's rank is
        one higher per gate on its path that its rows fit). Needs ``rule="direct"`` when
        some node below ``occupied`` is gated.
    occupied_risk : None, float, dict or array of length K
        A per-*scan* gate: the rare classes' gate thresholds are chosen by conformal risk
        control over calibration scans (:class:`hcp.ConformalRiskControl` on each scan's share
        of class-``y`` voxels the gate misses, :class:`hcp.occ.risk.GateMiss`) instead of by the
        voxel quantile, so that on a new scan the expected share of its class-``y`` voxels the
        gate misses is at most ``occupied_risk[y]``. ``occupied_alpha`` is then not used; the
        rare classes' ``occupied_alpha_`` is their calibration miss rate. The scans come from
        ``fit(X, y, scan_index=...)``, from :func:`hcp.occ.fit_stream`, or from curves given to
        :meth:`set_gate_curves` before fitting (e.g. built on Dask).

    Attributes
    ----------
    tree_ : LabelTree
        The tree used (the two-level tree for ``tree=None``); :meth:`predict_node` reads it.
    gated_nodes_ : (M_g,) int
        Internal-node positions (in ``tree_.internal_nodes``) of the gated nodes below
        ``occupied``, empty for a two-level tree.
    node_gate_thresholds_ : (M_g, K) float or None
        Per gated node and rare leaf under it, the conformal quantile of the node's score on
        that leaf's rows (NaN elsewhere); ``None`` without gated nodes.
    occupied_thresholds_ : (K,) float
        ``q_o^y`` for rare classes, NaN elsewhere.
    semantic_thresholds_ : (K,) float
        ``q_s^y`` inside the gate (``inf`` when unattainable or uncalibrated, NaN for
        background classes).
    fallback_classes_ : (m,) int
        The classes calibrated without the gate (``unattainable="cccp"``), ascending.
    fallback_thresholds_ : (K,) float
        Their CCCP thresholds, applied to every row (NaN for the other classes).
    occupied_alpha_ : (K,) float
        ``α_o^y``: given for rare classes, the calibration miss rate for the others.
    semantic_alpha_ : (K,) float
        ``α_s^y`` of Proposition 1 (the level ``rule="paper"`` uses; reported for comparison
        under ``rule="direct"``).
    alpha_ : (K,) float
        Target error rates (NaN for background classes).
    occupied_hits_, occupied_misses_ : (K,) int
        Calibration rows of each class predicted occupied / not.
    occupied_risk_ : (K,) float
        The per-scan gate targets (NaN for non-rare classes and without ``occupied_risk``).
    gate_scan_risk_, gate_scan_empirical_risk_ : (K,) float
        For each risk-controlled rare class, the adjusted risk ``(n R̂ + 1)/(n + 1)`` (at most
        its target) and the mean miss share ``R̂`` of the calibration scans at its gate
        threshold (NaN elsewhere).
    n_scans_ : int
        Calibration scans of the risk-controlled gate (0 without ``occupied_risk``).
    group_values_ : (G,) int or None
        With ``fit(..., groups=g)``: the sorted group values (``None`` without groups; so are
        the attributes below). The attributes above are then those of the fit without groups.
    group_counts_ : (K, G) int
        Calibration rows per (class, group).
    group_thresholds_ : (K, G) float
        Per cell, the direct-rule threshold inside the group's gate (the pooled
        ``semantic_thresholds_`` where the cell falls back; NaN for background classes).
    group_occupied_thresholds_ : (K, G) float
        Each group's gate thresholds ``q_o^{y,g}`` (NaN for non-rare classes).
    group_gate_fallback_ : (K, G) bool
        Rare-class cells with too few rows for ``α_o^y``: the group's gate uses the pooled
        ``q_o^y`` (and in a tree the pooled node gates of ``y``).
    group_fallback_ : (K, G) bool
        Cells predicted by the fit without groups: too few rows for the class's CCCP rank at
        ``α_y``, or a rare class whose gate cell falls back.
    group_fitted_ : list of G dicts
        Each group's own fitted state (the attributes of HCP fitted on the group's rows, with
        the pooled gate in its fallen-back cells); its ``fallback_classes_`` etc. say which
        classes the group calibrates without its gate.
    classes_, n_classes_, n_calibration_

    Examples
    --------
    >>> import numpy as np
    >>> from hcp import HierarchicalConformalClassifier
    >>> rng = np.random.default_rng(0)
    >>> y = rng.choice(3, size=3000, p=[0.9, 0.08, 0.02])
    >>> P = rng.dirichlet(np.ones(3), size=3000) * 0.5
    >>> P[np.arange(3000), y] += 0.5
    >>> model = HierarchicalConformalClassifier(alpha=0.2, rare_classes=[2],
    ...                                         occupied_alpha=0.1).fit(P, y)
    >>> model.predict_set(P[:2]).shape
    (2, 3)
    >>> bool(model.semantic_alpha_[2] > 0)
    True
    >>> model.fallback_classes_.tolist()
    []
    >>> bands = rng.integers(0, 2, size=3000)  # e.g. near / far
    >>> by_band = HierarchicalConformalClassifier(alpha=0.2, rare_classes=[2],
    ...                                           occupied_alpha=0.1).fit(P, y, groups=bands)
    >>> by_band.group_occupied_thresholds_.shape, bool(by_band.group_fallback_.any())
    ((3, 2), False)
    >>> by_band.predict_set(P[:2], groups=bands[:2]).shape
    (2, 3)
    """

    _fitted_attributes = (
        "occupied_thresholds_", "semantic_thresholds_", "fallback_thresholds_",
        "occupied_alpha_", "semantic_alpha_", "alpha_", "occupied_hits_", "occupied_misses_",
        "rare_classes_", "is_rare_", "background_", "classes_", "n_classes_", "n_calibration_",
        "node_gate_thresholds_",
        "occupied_risk_", "gate_scan_risk_", "gate_scan_empirical_risk_", "n_scans_",
        *GROUP_ATTRIBUTES, *GROUP_EXTRA_ATTRIBUTES,
    )
    #: Fitted attributes a file may lack (written before trees or groups): ``None`` then.
    _optional_fitted_attributes = ("node_gate_thresholds_", *GROUP_ATTRIBUTES,
                                   *GROUP_EXTRA_ATTRIBUTES)
    _supports_groups = True
    node_gate_thresholds_: np.ndarray | None
    #: Per-scan gate curves given for the next fit (occupied_risk), consumed by it.
    _pending_gate_curves: dict | None = None
    #: The group models of a fit with groups (rebuilt from group_fitted_ after loading).
    _group_models: list | None = None
    #: What a file of an older format version means for parameters it does not hold.
    _legacy_params = {1: {"rule": "paper", "unattainable": "keep", "occupied_risk": None}}

    def __init__(
        self,
        estimator: Any = None,
        alpha: Any = 0.1,
        rare_classes: Any = None,
        occupied_alpha: Any = 0.1,
        empty_class: Any = 0,
        geometric_score: str = "kl",
        epsilon: float = DEFAULT_EPSILON,
        rule: str = "direct",
        unattainable: str = "cccp",
        tree: Any = None,
        occupied_risk: Any = None,
    ):
        self.estimator = estimator
        self.alpha = alpha
        self.rare_classes = rare_classes
        self.occupied_alpha = occupied_alpha
        self.empty_class = empty_class
        self.geometric_score = geometric_score
        self.epsilon = epsilon
        self.rule = rule
        self.unattainable = unattainable
        self.tree = tree
        self.occupied_risk = occupied_risk

    @classmethod
    def _legacy_fitted(cls, fitted: dict, version: int, params: dict) -> dict:
        # A version 1 file is an Algorithm 1 model ("keep"): no class has a fallback threshold.
        n_classes = fitted.get("n_classes_")
        if version == 1 and "fallback_thresholds_" not in fitted and (
            isinstance(n_classes, int) and not isinstance(n_classes, bool) and n_classes >= 0
        ):
            fitted["fallback_thresholds_"] = {
                "__ndarray__": [{"__float__": "nan"}] * n_classes, "dtype": "<f8"}
        if version == 1 and isinstance(n_classes, int) and not isinstance(n_classes, bool) and (
            n_classes >= 0
        ):  # no scan-level gate before version 2
            for name in ("occupied_risk_", "gate_scan_risk_", "gate_scan_empirical_risk_"):
                fitted.setdefault(name, {"__ndarray__": [{"__float__": "nan"}] * n_classes,
                                         "dtype": "<f8"})
            fitted.setdefault("n_scans_", 0)
        return fitted

    # -- parameters ----------------------------------------------------------------------
    def _resolve_occupied_alpha(
        self, n_classes: int, rare: np.ndarray, alpha: np.ndarray
    ) -> np.ndarray:
        resolved = np.full(n_classes, np.nan)
        value = self.occupied_alpha
        if isinstance(value, str):
            if value != "even":
                raise ValueError(f"occupied_alpha: unknown rule {value!r} (use 'even')")
            resolved[rare] = 1.0 - np.sqrt(1.0 - alpha[rare])
        elif isinstance(value, dict):
            keys = [check_class_index(k, n_classes, "occupied_alpha (a key)") for k in value]
            if sorted(keys) != rare.tolist():
                raise ValueError(
                    f"occupied_alpha: dict keys {sorted(keys)} must be exactly the rare classes "
                    f"{rare.tolist()}"
                )
            for key, a in zip(keys, value.values(), strict=True):
                resolved[key] = check_alpha(a, f"occupied_alpha[{key}]")
        elif np.ndim(value) == 0:
            resolved[rare] = check_alpha(value, "occupied_alpha")
        else:
            resolved[rare] = check_class_alpha(value, n_classes, "occupied_alpha")[rare]
        return resolved

    def _check_params(self, n_classes: int) -> dict:
        self._gate()
        for name, names in (("rule", RULE_NAMES), ("unattainable", UNATTAINABLE_NAMES)):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in names:
                raise ValueError(f"{name}: unknown choice {value!r}; choose one of {list(names)}")
        check_real(self.epsilon, "epsilon", low=0, low_open=True)
        background = background_mask(n_classes, self.empty_class)
        if not background.any():
            raise ValueError("empty_class: HCP needs at least one background class, got none")
        if self.rare_classes is None:
            raise ValueError("rare_classes: HCP needs at least one rare class (e.g. person)")
        rare = check_class_set(self.rare_classes, n_classes, "rare_classes")
        if rare.size == 0:
            raise ValueError("rare_classes: HCP needs at least one rare class (e.g. person)")
        if background[rare].any():
            raise ValueError(
                f"rare_classes: {rare.tolist()} includes a background class "
                f"(empty_class={self.empty_class!r})"
            )
        is_rare = np.zeros(n_classes, dtype=bool)
        is_rare[rare] = True
        alpha = check_class_alpha(self.alpha, n_classes)
        alpha[background] = np.nan
        tree, gated_nodes = self._resolve_tree(n_classes, background, is_rare)
        risk = np.full(n_classes, np.nan)
        if self.occupied_risk is not None:
            if gated_nodes.size:
                # The per-scan certificate covers the top gate only; node gates below it are
                # voxel quantiles whose rank argument assumes a voxel-quantile top gate.
                raise ValueError("occupied_risk: not combined with a tree whose nodes below "
                                 "'occupied' carry gates (use tree=None or a two-level tree)")
            risk[rare] = self._resolve_rare_rates(self.occupied_risk, "occupied_risk",
                                                  n_classes, rare)
        return {
            "background_": background,
            "rare_classes_": rare,
            "is_rare_": is_rare,
            "alpha_": alpha,
            "occupied_alpha_": self._resolve_occupied_alpha(n_classes, rare, alpha),
            "tree_": tree,
            "gated_nodes_": gated_nodes,
            "occupied_risk_": risk,
            "gate_scan_risk_": np.full(n_classes, np.nan),
            "gate_scan_empirical_risk_": np.full(n_classes, np.nan),
            "n_scans_": 0,
        }

    def _resolve_tree(self, n_classes: int, background: np.ndarray,
                      is_rare: np.ndarray) -> tuple[LabelTree, np.ndarray]:
        """The label tree (``tree=None``: background | everything else) and the internal
        positions of the nodes below ``occupied`` that carry a gate (those with rare leaves)."""
        if self.tree is None:
            return LabelTree.two_level(n_classes, np.flatnonzero(background)), np.zeros(
                0, dtype=np.int64)
        if isinstance(self.tree, LabelTree):
            tree = self.tree
        elif isinstance(self.tree, dict):
            tree = LabelTree.from_dict(self.tree, n_classes=n_classes)
        else:
            raise TypeError(f"tree: expected None, a LabelTree or a dict, got "
                            f"{type(self.tree).__name__}")
        if tree.n_classes != n_classes:
            raise ValueError(f"tree: has {tree.n_classes} classes, the data {n_classes}")
        top = tree.children(tree.root)
        leaves = [set(tree.leaves(node).tolist()) for node in top]
        expected = set(np.flatnonzero(background).tolist())
        if len(top) != 2 or expected not in leaves:
            raise ValueError(
                f"tree: HCP needs the root's children to be two nodes, the background classes "
                f"{sorted(expected)} and the rest (the gate's 'occupied'); the root "
                f"{tree.root!r} has {top}"
            )
        occupied = top[1 - leaves.index(expected)]
        if isinstance(occupied, int):
            return tree, np.zeros(0, dtype=np.int64)
        k = tree.n_classes
        top_index = tree.node_index(occupied)
        below = [j for j in range(len(tree.internal_nodes))
                 if j + k != top_index and tree.membership[j].any()
                 and bool((tree.membership[j] <= tree.membership[top_index - k]).all())]
        gated = np.array([j for j in below if is_rare[tree.membership[j]].any()],
                         dtype=np.int64)
        if gated.size and self.rule != "direct":
            names = [tree.internal_nodes[j] for j in gated]
            raise ValueError(f"tree: nodes below {occupied!r} carry gates ({names}), which "
                             "only rule='direct' calibrates")
        return tree, gated

    # -- the tree's node gates (tree=...) ------------------------------------------------
    def _node_scores(self, position: int, rows: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Gated node ``gated_nodes_[position]``'s geometric score of float rows: the model's
        geometric score with the classes outside the node as the background (``kl``: the
        reference ε outside the node, 1 inside; ``occupied``: 1 - the node's mass; ``lac``:
        ``1 - p_y`` of the label, as at the top gate)."""
        outside = np.flatnonzero(~self.tree_.membership[self.gated_nodes_[position]])
        return self._gate().scores(rows, labels, empty_class=outside, epsilon=self.epsilon)

    def _node_passes(self, rows: np.ndarray) -> np.ndarray:
        """``(n, M_g)`` bool: whether each row passes each gated node's gate (exact: the
        float64 scores against the thresholds)."""
        out = np.empty((rows.shape[0], self.gated_nodes_.shape[0]), dtype=bool)
        table = self.node_gate_thresholds_
        assert table is not None  # fitted with gated nodes
        gate = self._gate()
        for position in range(self.gated_nodes_.shape[0]):  # a few nodes
            rare = np.flatnonzero(~np.isnan(table[position]))
            out[:, position] = _gate_passes(gate, rows, rare, table[position, rare],
                                            lambda r, p=position: self._node_scores(p, rows, r))
        return out

    def _path_passes(self, rows: np.ndarray) -> np.ndarray:
        """``(n, K)`` bool: whether every gated node on each class's path passes."""
        path = self.tree_.membership[self.gated_nodes_].T.astype(np.float32)  # (K, M_g)
        failed = (~self._node_passes(rows)).astype(np.float32) @ path.T
        return failed == 0

    @staticmethod
    def _resolve_rare_rates(value: Any, name: str, n_classes: int, rare: np.ndarray
                            ) -> np.ndarray:
        """One rate for every rare class, ``{class: rate}`` or a per-class array, at ``rare``."""
        if isinstance(value, dict):
            keys = [check_class_index(k, n_classes, f"{name} (a key)") for k in value]
            if sorted(keys) != rare.tolist():
                raise ValueError(f"{name}: dict keys {sorted(keys)} must be exactly the rare "
                                 f"classes {rare.tolist()}")
            rates = dict(zip(keys, value.values(), strict=True))
            return np.array([check_alpha(rates[y], f"{name}[{y}]") for y in rare.tolist()])
        if np.ndim(value) == 0:
            return np.full(rare.shape[0], check_alpha(value, name))
        return check_class_alpha(value, n_classes, name)[rare]

    def _check_fitted_state(self, fitted: dict, derived: dict,
                            gate_patched: np.ndarray | None = None) -> None:
        """Loading: every array's dtype, shape and legal values, and Algorithm 1's relations
        between them (masks from the parameters, plug-in α_o, Proposition 1, +inf thresholds
        exactly where the conformal rank exceeds the count). ``gate_patched`` (a group's
        state, :mod:`hcp._hierarchical_groups`): the rare classes whose gate threshold is the
        pooled one, exempt from the count checks of their own gate."""
        own_gate = np.ones(fitted["n_classes_"], dtype=bool) if gate_patched is None else (
            ~np.asarray(gate_patched, dtype=bool))
        k = fitted["n_classes_"]
        masks = {}
        for name in ("background_", "is_rare_"):
            masks[name] = saved_array(fitted[name], name, "b", (k,))
            check_same(masks[name], derived[name], name, "params")
        rare = saved_array(fitted["rare_classes_"], "rare_classes_", "iu",
                           derived["rare_classes_"].shape)
        check_same(rare, derived["rare_classes_"], "rare_classes_", "params.rare_classes")
        background, is_rare = masks["background_"], masks["is_rare_"]
        alpha = saved_array(fitted["alpha_"], "alpha_", "f", (k,), nan=True)
        check_same(alpha, derived["alpha_"], "alpha_", "params.alpha")
        hits = saved_counts(fitted["occupied_hits_"], "occupied_hits_", k)
        misses = saved_counts(fitted["occupied_misses_"], "occupied_misses_", k)
        total = hits + misses
        if total[background].any() or total.sum() > fitted["n_calibration_"]:
            raise ValueError(
                "fitted.occupied_hits_/occupied_misses_: counts background rows or more rows "
                f"than fitted.n_calibration_ = {fitted['n_calibration_']}"
            )
        if (total[rare] == 0)[own_gate[rare]].any():
            raise ValueError("fitted.occupied_hits_: a rare class has no calibration rows")
        occupied_alpha = saved_array(fitted["occupied_alpha_"], "occupied_alpha_", "f", (k,),
                                     nan=True)
        expected = derived["occupied_alpha_"].copy()
        plug_in = ~background & (~is_rare | (self.occupied_risk is not None)) & (total > 0)
        expected[plug_in] = misses[plug_in] / total[plug_in]
        check_same(occupied_alpha, expected, "occupied_alpha_",
                   "params.occupied_alpha and the saved hit/miss counts")
        semantic = saved_array(fitted["semantic_alpha_"], "semantic_alpha_", "f", (k,),
                               nan=True, negative_inf=True)
        check_same(semantic, semantic_alpha(alpha, occupied_alpha), "semantic_alpha_",
                   "Proposition 1 on fitted.alpha_ and fitted.occupied_alpha_")
        gates = saved_array(fitted["occupied_thresholds_"], "occupied_thresholds_", "f", (k,),
                            nan=True, positive_inf=True)
        check_same(np.isnan(gates), ~is_rare, "occupied_thresholds_ (its NaN entries)",
                   "fitted.is_rare_")
        scan_gated = self.occupied_risk is not None
        if scan_gated:
            self._check_scan_gate_state(fitted, derived, gates, rare)
        else:
            checked = rare[own_gate[rare]]
            check_infinite_where(
                gates[checked],
                conformal_ranks(total[checked], occupied_alpha[checked]) > total[checked],
                "occupied_thresholds_ (rare classes in order)",
            )
            for name in ("occupied_risk_", "gate_scan_risk_", "gate_scan_empirical_risk_"):
                check_same(saved_array(fitted[name], name, "f", (k,), nan=True), derived[name],
                           name, "params.occupied_risk = None (all NaN)")
            if fitted["n_scans_"] != 0:
                raise ValueError("fitted.n_scans_: expected 0 without params.occupied_risk")
        levels = saved_array(fitted["semantic_thresholds_"], "semantic_thresholds_", "f", (k,),
                             nan=True, positive_inf=True)
        check_same(np.isnan(levels), background, "semantic_thresholds_ (its NaN entries)",
                   "fitted.background_")
        foreground = np.flatnonzero(~background)
        if self.rule == "direct":
            bumps = is_rare.astype(np.int64)  # as _rank_bumps: one per gate fitted on y
            if derived["gated_nodes_"].size:
                bumps += (derived["tree_"].membership[derived["gated_nodes_"]]
                          & is_rare[None, :]).sum(axis=0)
            ranks = conformal_ranks(total[foreground], alpha[foreground]) + bumps[foreground]
            infinite = ranks > hits[foreground]
        else:
            a_s = semantic[foreground]
            attainable = a_s > 0  # NaN (class absent) and a_s <= 0 give +inf
            ranks = conformal_ranks(hits[foreground], np.where(attainable, a_s, np.nan))
            infinite = ~attainable | (ranks > hits[foreground])
        check_infinite_where(levels[foreground], infinite,
                             "semantic_thresholds_ (non-background classes in order)")
        fallback = saved_array(fitted["fallback_thresholds_"], "fallback_thresholds_", "f",
                               (k,), nan=True, positive_inf=True)
        has_fallback = ~np.isnan(fallback)
        unreached = np.zeros(k, dtype=bool)
        unreached[foreground[np.isinf(levels[foreground])]] = True
        if self.unattainable == "cccp":
            # every unreached class; under the direct rule also classes whose CCCP threshold
            # is below their gated one (their CCCP sets were smaller)
            allowed = unreached.copy()
            if self.rule == "direct":
                allowed[foreground] |= np.isfinite(levels[foreground])
            wrong = (unreached & ~has_fallback) | (has_fallback & ~allowed)
            wrong |= has_fallback & ~unreached & ~(fallback < np.where(has_fallback, levels, 0))
        else:
            wrong = has_fallback
        if wrong.any():
            index = int(np.flatnonzero(wrong)[0])
            raise ValueError(
                f"fitted.fallback_thresholds_: entry {index} is {fallback[index]}, inconsistent "
                "with fitted.semantic_thresholds_ and params.rule/unattainable")
        fallback_classes = np.flatnonzero(has_fallback)
        check_infinite_where(
            fallback[fallback_classes],
            conformal_ranks(total[fallback_classes], alpha[fallback_classes])
            > total[fallback_classes],
            "fallback_thresholds_ (fallback classes in order)",
        )
        check_lowest_score(levels, LOWEST_LABEL_SCORE, "semantic_thresholds_", "a 'lac' score")
        # KL(p || r) >= -log(sum r) (Gibbs), with r = epsilon on the background, 1 elsewhere
        gate = self._gate()
        check_lowest_score(gates, gate.lowest(k, float(self.epsilon)), "occupied_thresholds_",
                           f"the {gate.name or gate!r} score")
        fitted.update(
            background_=background, is_rare_=is_rare, rare_classes_=rare, alpha_=alpha,
            occupied_hits_=hits, occupied_misses_=misses, occupied_alpha_=occupied_alpha,
            semantic_alpha_=semantic, occupied_thresholds_=gates, semantic_thresholds_=levels,
            fallback_thresholds_=fallback, fallback_classes_=fallback_classes,
            tree_=derived["tree_"], gated_nodes_=derived["gated_nodes_"],
            node_gate_thresholds_=self._saved_node_gates(fitted, derived, k),
        )
        if not scan_gated:
            fitted.update({name: derived[name] for name in (
                "occupied_risk_", "gate_scan_risk_", "gate_scan_empirical_risk_", "n_scans_")})
        if gate_patched is None:
            check_hcp_group_state(self, fitted, derived)

    def _check_scan_gate_state(self, fitted: dict, derived: dict, gates: np.ndarray,
                               rare: np.ndarray) -> None:
        """Loading a per-scan gate: its targets from the parameters, and each rare class's
        certificate (n R + 1)/(n + 1) <= its target (floats as saved: within 1e-12)."""
        from hcp._validation import check_integer

        k = fitted["n_classes_"]
        risk = saved_array(fitted["occupied_risk_"], "occupied_risk_", "f", (k,), nan=True)
        check_same(risk, derived["occupied_risk_"], "occupied_risk_", "params.occupied_risk")
        try:
            n = check_integer(fitted["n_scans_"], "fitted.n_scans_", low=1)
        except TypeError as error:
            raise ValueError(str(error)) from None
        adjusted = saved_array(fitted["gate_scan_risk_"], "gate_scan_risk_", "f", (k,),
                               nan=True)
        empirical = saved_array(fitted["gate_scan_empirical_risk_"],
                                "gate_scan_empirical_risk_", "f", (k,), nan=True)
        for values, name in ((adjusted, "gate_scan_risk_"),
                             (empirical, "gate_scan_empirical_risk_")):
            check_same(np.isnan(values), np.isnan(risk), f"{name} (its NaN entries)",
                       "fitted.occupied_risk_")
        if not np.isfinite(gates[rare]).all():
            raise ValueError("fitted.occupied_thresholds_: a per-scan gate threshold is a "
                             "calibration score, never infinite")
        slack = 1e-12
        expected = (n * empirical[rare] + 1.0) / (n + 1)
        bad = (np.abs(adjusted[rare] - expected) > slack) | (adjusted[rare] > risk[rare] + slack)
        bad |= (empirical[rare] < 0) | (empirical[rare] > 1)
        if bad.any():
            y = int(rare[np.flatnonzero(bad)[0]])
            raise ValueError(
                f"fitted.gate_scan_risk_: class {y} has adjusted risk {adjusted[y]!r} for mean "
                f"miss share {empirical[y]!r} over {n} scans; expected (n R + 1)/(n + 1) <= "
                f"fitted.occupied_risk_[{y}] = {risk[y]!r}"
            )
        fitted.update(occupied_risk_=risk, gate_scan_risk_=adjusted,
                      gate_scan_empirical_risk_=empirical, n_scans_=n)

    def _saved_node_gates(self, fitted: dict, derived: dict, k: int) -> np.ndarray | None:
        """Loading: the node gate table is null without gated nodes, else ``(M_g, K)`` with
        numbers exactly at (gated node, rare leaf under it)."""
        gated, value = derived["gated_nodes_"], fitted.get("node_gate_thresholds_")
        if not gated.size:
            if value is not None:
                raise ValueError("fitted.node_gate_thresholds_: set, but params.tree has no "
                                 "gated node below 'occupied'")
            return None
        table = saved_array(value, "node_gate_thresholds_", "f", (gated.shape[0], k),
                            nan=True, positive_inf=True)
        expected = derived["tree_"].membership[gated] & derived["is_rare_"][None, :]
        check_same(~np.isnan(table), expected, "node_gate_thresholds_ (its non-NaN entries)",
                   "params.tree and params.rare_classes")
        return table

    def _bound_inputs(self):
        """Direct rule: a class the gate is not fitted on, and a fallback class, have an exact
        conformal step over all ``n_y`` of their rows at ``α_y``. NaN (no bound claimed) for
        the background, for the rare classes (their rows also fit the gate: docs/math.md),
        for Proposition 1's plug-in levels (``rule="paper"``), and for a class kept at +inf
        inside the gate (``unattainable="keep"``: its coverage is the gate's recall)."""
        counts = self.occupied_hits_ + self.occupied_misses_
        exact = ~self.background_ & ~self.is_rare_ & (self.rule == "direct")
        exact &= ~np.isinf(self.semantic_thresholds_)
        exact[self.fallback_classes_] = True
        return counts, np.where(exact, self.alpha_, np.nan)

    def _stages(self, n_classes: int):
        # Stage 2 reads stage 1's thresholds, so it is built only when stage 1 is done.
        if self._scan_gated():
            self._install_scan_gates()
        else:
            yield _GeometricStage(self)
        if self.gated_nodes_.size:
            yield _NodeGateStage(self)
        else:
            self.node_gate_thresholds_ = None
        semantic = _SemanticStage(self)
        yield semantic
        size = None
        if semantic.size_candidates.size:
            size = _SizeStage(self, semantic)
            yield size
        # One warning, once every stage is done (the generator runs on to its end).
        entries = size.entries if size is not None else {}
        if semantic.unreached.size or entries:
            _warn_fallback(self, semantic.unreached, entries)

    # -- per-scan gate (occupied_risk) -----------------------------------------------------
    def _scan_gated(self) -> bool:
        return self.occupied_risk is not None

    def fit(self, X: Any, y: Any, groups: Any = None,
            scan_index: Any = None) -> HierarchicalConformalClassifier:
        """Calibrate on held-out data (see the class doc).

        Parameters
        ----------
        X : (n, K) probabilities if ``estimator`` is None, else the estimator's input.
        y : (n,) labels.
        groups : (n,) integers or None
            Mondrian groups, as for SCP and CCCP: the gate and the direct rule calibrated per
            (class, group), see the class doc; too-small cells use the fit without groups.
        scan_index : (n,) int, optional
            The scan of each row; with ``occupied_risk`` the rare classes' gate is chosen by
            conformal risk control over these scans (every distinct value is one scan).

        Returns
        -------
        self
        """
        if scan_index is not None:
            if not self._scan_gated():
                raise ValueError("scan_index: only used with occupied_risk (the per-scan gate)")
            self.set_gate_curves(self._gate_curves_from_rows(X, y, scan_index))
        elif self.needs_gate_curves():
            raise ValueError(
                "scan_index: occupied_risk chooses the gate over scans; pass the scan of each "
                "row (scan_index=...), fit with hcp.occ.fit_stream, or call set_gate_curves "
                "first"
            )
        super().fit(X, y, groups=groups)
        return self

    def needs_gate_curves(self) -> bool:
        """True when the next fit needs per-scan gate curves (``occupied_risk`` is set and
        :meth:`set_gate_curves` has not given them)."""
        return self._scan_gated() and self._pending_gate_curves is None

    def set_gate_curves(self, curves: dict) -> HierarchicalConformalClassifier:
        """Give the next fit the per-scan gate curves of the rare classes (``occupied_risk``).

        ``curves`` maps each rare class ``y`` to the :class:`hcp.risk.LossCurves` of its
        per-scan gate miss share under this model's geometric score (what
        :func:`hcp.occ.risk.scan_loss_curves` or
        :func:`hcp.occ.distributed.dask_scan_loss_curves` build with
        ``GateMiss(y, geometric_score, empty_class, epsilon)``), one sample per scan. The next
        ``fit`` / ``fit_stream`` / ``fit_dask`` uses them once.
        """
        if not isinstance(curves, dict) or not all(
            isinstance(value, LossCurves) for value in curves.values()
        ):
            raise TypeError("curves: expected a dict {rare class: hcp.risk.LossCurves}")
        sizes = {value.n_samples for value in curves.values()}
        if len(sizes) > 1:
            raise ValueError(f"curves: the rare classes' curves count different scans {sizes}")
        self._pending_gate_curves = dict(curves)
        return self

    def _gate_curves_from_rows(self, X: Any, y: Any, scan_index: Any) -> dict:
        """Each rare class's per-scan gate miss share from in-memory rows and their scans."""
        from hcp._array_api import as_host
        from hcp._validation import as_probability_array, check_probability_values

        raw, name = self._raw_probabilities(X)
        probabilities = as_probability_array(as_host(raw), name)
        n, k = probabilities.shape
        labels = self._label_indices(as_host(y), k, n)
        scans = np.asarray(as_host(scan_index))
        if scans.shape != (n,) or not np.issubdtype(scans.dtype, np.integer):
            raise ValueError(f"scan_index: expected {n} integer scan ids (one per row), got "
                             f"{scans.dtype} of shape {scans.shape}")
        _, owner = np.unique(scans, return_inverse=True)
        n_scans = int(owner.max()) + 1 if n else 0
        derived = self._check_params(k)
        background = np.flatnonzero(derived["background_"])
        curves = {}
        for target in derived["rare_classes_"].tolist():
            rows = np.flatnonzero(labels == target)
            block = probabilities[rows]
            check_probability_values(block, f"{name} (rows of rare class {target})")
            scores = self._gate().scores(block, labels[rows], empty_class=background,
                                         epsilon=self.epsilon)
            if rows.size == 0:
                raise ValueError(f"rare_classes: class {target} has no calibration rows; the "
                                 "per-scan gate cannot be calibrated")
            curves[target] = LossCurves.from_miss_shares(scores, owner[rows], n_scans)
        return curves

    def _install_scan_gates(self) -> None:
        """The rare classes' gate thresholds by conformal risk control over scans."""
        curves = self._pending_gate_curves
        self._pending_gate_curves = None
        if curves is None:
            raise ValueError("occupied_risk: no per-scan gate curves (fit with scan_index, "
                             "hcp.occ.fit_stream, or set_gate_curves first)")
        rare = self.rare_classes_
        if sorted(curves) != rare.tolist():
            raise ValueError(f"curves: keys {sorted(curves)} must be exactly the rare classes "
                             f"{rare.tolist()}")
        self.occupied_thresholds_ = np.full(self.n_classes_, np.nan)
        self.gate_controllers_ = {}
        for target in rare.tolist():
            try:
                controller = ConformalRiskControl(alpha=float(self.occupied_risk_[target]))
                controller.fit_curves(curves[target])
            except ValueError as error:
                raise ValueError(f"occupied_risk[{target}]: {error}") from None
            self.gate_controllers_[target] = controller
            self.occupied_thresholds_[target] = controller.threshold_
            self.gate_scan_risk_[target] = controller.adjusted_risk_
            self.gate_scan_empirical_risk_[target] = controller.empirical_risk_
            self.n_scans_ = controller.n_samples_

    def guarantees(self) -> dict[str, list[str]]:
        """What the fitted model promises, per class: ``{"voxel": [...], "scan": [...]}``.

        Voxel statements hold over exchangeable calibration and test voxels; scan statements
        over exchangeable scans (:mod:`hcp.risk`). Fitted with groups, the statements are per
        (class, group), over voxels exchangeable within each cell.
        """
        self._check_fitted()
        if getattr(self, "group_values_", None) is not None:  # Mondrian: per (class, group)
            return {"voxel": group_guarantees(self), "scan": []}
        voxel, scan = [], []
        fallback = set(np.asarray(getattr(self, "fallback_classes_", [])).tolist())
        for y in np.flatnonzero(~self.background_).tolist():
            target = 1 - float(self.alpha_[y])
            how = ("its CCCP threshold, without the gate" if y in fallback else
                   "one conformal step through the gate (rule='direct')"
                   if self.rule == "direct" else "Proposition 1 with the plug-in alpha_o")
            # A voxel quantile gate costs a rare class one rank (docs/math.md); a gate chosen
            # over scans is no order statistic of its voxels, and that argument does not apply.
            caveat = ("; the per-scan gate was fitted on this class's own rows, so this is not "
                      "exact" if self.is_rare_[y] and y not in fallback and self.rule == "direct"
                      and self._scan_gated() else "")
            voxel.append(f"class {y}: P(y in set | voxel of class y) >= {target:.4g} by "
                         f"{how}{caveat}")
        for y in self.rare_classes_.tolist():
            if self._scan_gated():
                scan.append(
                    f"class {y}: on a new scan exchangeable with the {self.n_scans_} calibration "
                    f"scans, the expected share of its class-{y} voxels the gate misses is at "
                    f"most {float(self.occupied_risk_[y]):.4g} (conformal risk control; "
                    f"calibration scans: {float(self.gate_scan_empirical_risk_[y]):.4g})")
            else:
                voxel.append(
                    f"class {y}: P(gate flags a voxel of class y) >= "
                    f"{1 - float(self.occupied_alpha_[y]):.4g} (voxel quantile of the gate)")
        return {"voxel": voxel, "scan": scan}

    # -- geometric level -----------------------------------------------------------------
    def saved_params(self) -> dict[str, Any]:
        params = super().saved_params()
        params["geometric_score"] = saved_geometric_score(self.geometric_score)
        return params

    def _gate(self) -> GeometricScore:
        """The geometric score object of ``geometric_score`` (a name or an object)."""
        return geometric_score(self.geometric_score)

    def _geometric_scores_of_labels(self, probabilities: np.ndarray, labels: np.ndarray):
        return self._gate().scores(probabilities, labels,
                                   empty_class=np.flatnonzero(self.background_),
                                   epsilon=self.epsilon)

    def _label_free_scores(self, probabilities: np.ndarray) -> np.ndarray:
        return self._gate().scores(probabilities, None,
                                   empty_class=np.flatnonzero(self.background_),
                                   epsilon=self.epsilon)

    def _occupied_builder(self, dtype: np.dtype, xp: Any = None, device: Any = None):
        """Function from probability rows of ``dtype`` to the predicted-occupied mask: numpy
        rows, or with ``xp`` rows of that namespace on ``device`` (the same decisions).

        Exact — the same decisions as comparing the float64 geometric scores with the gate —
        but rows whose score provably clears the gate are decided from the background mass
        alone (:meth:`hcp.score_objects.GeometricScore.mass_floor`), so confident empty rows
        cost no logarithms. On numpy rows the other rows' scores are estimated first (KL: in
        float32, :class:`hcp._gate_bounds.Float32KL`) and only rows within the estimate's error
        band of the gate are scored in float64; on a device they are scored in float64 there
        and rows near the gate are rescored on the host.
        """
        gate, rare = self._gate(), self.rare_classes_
        thresholds = self.occupied_thresholds_[rare]
        floors = gate.floors(thresholds, dtype)
        if floors is not None:  # one comparison in the input dtype per rare class
            if xp is None:
                return lambda block: (block[:, rare] >= floors[None, :]).any(axis=1)
            floors_xp, rare_xp = from_numpy(floors, xp, device), from_numpy(rare, xp, device)
            return lambda block: xp.any(xp.take(block, rare_xp, axis=1) >= floors_xp[None, :],
                                        axis=1)
        on_host = type(gate).device_scores is GeometricScore.device_scores  # no device scores
        if gate.per_class or (xp is not None and on_host):
            host = self._per_class_gate(gate, rare, thresholds) if gate.per_class else (
                self._occupied_builder(dtype))
            return host if xp is None else host_fallback(host, xp, device)
        limit = float(np.max(thresholds))
        if limit == np.inf:
            if xp is None:
                return lambda block: np.ones(block.shape[0], dtype=bool)
            return lambda block: xp.ones(block.shape[0], dtype=xp.bool, device=device)
        background = np.flatnonzero(self.background_)
        n_background = background.shape[0]
        n_other = self.n_classes_ - n_background
        tolerance = SUM_TOLERANCE[np.dtype(dtype)]
        margin = _MARGIN * (1.0 + abs(limit))
        # Rows whose background mass reaches the floor provably score above the gate.
        floor = gate.mass_floor(limit + margin, n_background, n_other, tolerance,
                                float(self.epsilon))
        if xp is not None:
            return self._device_gate(gate, limit, floor, dtype, xp, device)
        floor_in_dtype = _float_floor(floor, dtype) if n_background == 1 else None
        estimate = gate.estimate(self.n_classes_, background, float(self.epsilon), tolerance)

        def occupied(block: np.ndarray) -> np.ndarray:
            if floor_in_dtype is not None:  # one comparison in the input dtype, no float64 copy
                unsure = np.flatnonzero(block[:, background[0]] < floor_in_dtype)
            else:
                unsure = np.flatnonzero(row_sum(block, background) < floor)
            result = np.zeros(block.shape[0], dtype=bool)
            if unsure.size == 0:
                return result
            # every row unsure (a pass over the non-background voxels): no copy of the block
            rows = block if unsure.size == block.shape[0] else block[unsure]
            if estimate is not None:
                # An estimate off the float64 score by less than its band: rows outside the
                # band are decided by it, the few inside it are scored exactly.
                approximate = estimate(rows)
                band = estimate.band + margin
                sure_in = approximate < limit - band
                left = ~sure_in & (approximate <= limit + band)
            else:
                sure_in = np.zeros(rows.shape[0], dtype=bool)
                left = ~sure_in
            result[unsure[sure_in]] = True
            if left.any():
                result[unsure[left]] = self._label_free_scores(rows[left]) <= limit
            return result

        return occupied

    def _per_class_gate(self, gate: GeometricScore, rare: np.ndarray, thresholds: np.ndarray):
        """The gate of a per-class score without floors: some rare class passes its own."""
        background = np.flatnonzero(self.background_)
        return lambda block: _gate_passes(gate, block, rare, thresholds, lambda r: gate.scores(
            block, r, empty_class=background, epsilon=self.epsilon))

    def _device_gate(self, gate: GeometricScore, limit: float, floor: float, dtype: np.dtype,
                     xp: Any, device: Any):
        """The label-free gate on device rows: the background-mass screen, float64 scores on
        the device, and host rescoring of the rows near the gate (the numpy decisions)."""
        background = from_numpy(np.flatnonzero(self.background_), xp, device)
        others = from_numpy(np.flatnonzero(~self.background_), xp, device)
        epsilon = float(self.epsilon)

        def occupied(block):
            mass = xp.sum(xp.take(block, background, axis=1), axis=1, dtype=xp.float64)
            rows = xp.nonzero(mass < floor)[0]
            result = xp.zeros(block.shape[0], dtype=xp.bool, device=device)
            if rows.shape[0] == 0:
                return result
            candidates = xp.take(block, rows, axis=0)
            scores = gate.device_scores(xp.astype(candidates, xp.float64), background, others,
                                        epsilon, xp)
            decided = screened_at_most(candidates, scores, limit, self._label_free_scores, xp)
            return scatter_rows(result, rows, decided, xp)

        return occupied

    def predict_occupied(self, X: Any, groups: Any = None) -> np.ndarray:
        """Geometric level: ``(n,)`` bool, True where some rare class passes its gate
        (with groups — required exactly when fitted with them — each row's group's gate)."""
        self._check_fitted()
        if self._check_groups_at_predict(groups):
            return self._map_groups(X, groups, occupied=True)
        return self._map_blocks(X, "_occupied_builder", None)

    # -- groups (Mondrian): hcp._hierarchical_groups -----------------------------------
    def _grouped_stages(self, n_classes: int, n_user_groups: int):
        return grouped_stages(self, n_classes, n_user_groups, (
            _GeometricStage, _NodeGateStage, _SemanticStage, _SizeStage), SIZE_MARGIN)

    def _grouped_set_builder(self, dtype: np.dtype, position: int):
        return group_set_builder(self, dtype, position)

    def _grouped_occupied_builder(self, dtype: np.dtype, position: int):
        return group_occupied_builder(self, dtype, position)

    def _clear_groups(self) -> None:
        for attribute in (*GROUP_ATTRIBUTES, *GROUP_EXTRA_ATTRIBUTES):
            setattr(self, attribute, None)
        self._group_models = None

    # -- semantic level ------------------------------------------------------------------
    def _gated_thresholds(self) -> np.ndarray:
        """The thresholds applied inside the gate: ``q_s^y``, a fallback class's CCCP
        threshold, and -inf for the background classes."""
        thresholds = np.where(self.background_, -np.inf, self.semantic_thresholds_)
        fallback = self.fallback_classes_
        thresholds[fallback] = self.fallback_thresholds_[fallback]
        return thresholds

    def _set_builder(self, dtype: np.dtype, xp: Any = None, device: Any = None):
        """Function from probability rows of ``dtype`` to their sets (``(block, out=None)``);
        with ``xp``, of rows of that namespace on ``device`` (the same sets)."""
        if xp is not None:
            if self.gated_nodes_.size:  # a tree's node gates: the host builder, the same sets
                return host_fallback(self._set_builder(dtype), xp, device)
            return self._device_sets(dtype, xp, device)
        occupied_of = self._occupied_builder(dtype)
        compare = FloorComparison(lac_floors(self._gated_thresholds(), dtype))
        fill_background = RowFill(self.background_)
        fallback = self.fallback_classes_
        fallback_floors = lac_floors(self.fallback_thresholds_[fallback], dtype)[None, :]

        def build(block: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
            occupied = occupied_of(block)
            sets = fill_background(np.empty(block.shape, dtype=bool) if out is None else out)
            if fallback.size:  # calibrated without the gate: the same threshold on every row
                outside = np.flatnonzero(~occupied)
                if outside.size:
                    sets[outside[:, None], fallback[None, :]] = (
                        block[outside[:, None], fallback[None, :]] >= fallback_floors)
            rows = np.flatnonzero(occupied)
            if rows.size:
                sets[rows] = compare(block[rows])
                if gated_tree:  # a class needs every gate on its path (fallbacks: none)
                    sets[rows] &= self._path_passes(block[rows]) | ungated[None, :]
            return sets

        gated_tree = bool(self.gated_nodes_.size)
        ungated = np.zeros(self.n_classes_, dtype=bool)
        ungated[fallback] = True
        return build

    def _device_sets(self, dtype: np.dtype, xp: Any, device: Any):
        """The sets of device rows in one comparison each side of the gate."""
        occupied_of = self._occupied_builder(dtype, xp, device)
        floors = from_numpy(lac_floors(self._gated_thresholds(), dtype), xp, device)[None, :]
        # Outside the gate: the background classes, and the fallback classes that pass.
        outside = np.where(self.background_, -np.inf, np.inf)
        outside[self.fallback_classes_] = lac_floors(
            self.fallback_thresholds_[self.fallback_classes_], dtype)
        outside_floors = from_numpy(outside.astype(dtype), xp, device)[None, :]

        def build(block):
            occupied = occupied_of(block)
            return xp.where(occupied[:, None], block >= floors, block >= outside_floors)

        return build
