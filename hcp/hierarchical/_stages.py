"""HCP's calibration stages (Algorithm 1 and the direct rule) and their rank rules."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from hcp._array_api import device_of, foreign_namespace, from_numpy, numpy_dtype, to_numpy
from hcp._plane_rows import take_rows
from hcp.alpha import semantic_alpha
from hcp.calibration import (
    LATER_BLOCK_ROWS,
    N_CODES,
    CalibrationStage,
    float16_codes,
    group_counts,
)
from hcp.hierarchical import SIZE_MARGIN
from hcp.hierarchical._gate import _unsure_rows
from hcp.hierarchical._size import (  # noqa: F401  (_SizeStage: its home before _size)
    CODE_BITS,
    _cccp_from_codes,
    _SizeCounts,
    _SizeStage,
    label_codes_of_rows,
)
from hcp.quantile import conformal_rank, conformal_ranks, minimum_calibration_size
from hcp.scores import lac_scores, lac_scores_of_rows

__all__ = ["_GeometricStage", "_SemanticStage", "_SizeStage", "_NodeGateStage", "_direct_ranks",
           "_rank_bumps", "_unreached_classes", "_rows_needed", "_warn_fallback"]


class _GeometricStage(CalibrationStage):
    """Algorithm 1, lines 2-5: q_o^y on the geometric scores of rows labelled y, y in Y_r."""

    collect_first = True  # rare-class rows: a few per 10^4 voxels
    codes_plane_rows = scores_plane_rows = True  # both index the rare-class rows
    first_block_rows = LATER_BLOCK_ROWS  # in memory: a few rows of each block scored

    def __init__(self, model: Any, cccp_codes: bool = False):
        self.model = model
        self.n_groups = model.rare_classes_.shape[0]
        self.position = np.full(model.n_classes_, -1, dtype=np.int64)
        self.position[model.rare_classes_] = np.arange(self.n_groups)
        self.scorer = model._gate_scorer()  # picklable, checked once
        # Passes over float16 chunks (cccp_codes): the code of p_y of every non-background
        # row per class, so that every class's CCCP threshold is known after this pass and
        # the semantic pass can count the size check's set entries (see _SemanticStage).
        self.cccp_codes = cccp_codes
        self.tally_size = model.n_classes_ * N_CODES if cccp_codes else 0
        self.cccp_thresholds: np.ndarray | None = None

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

    #: Device rows: the rare classes' few rows are picked where they live and scored on the
    #: host, so the thresholds are the numpy path's to the last bit.
    any_namespace = True

    def score_rows(self, probabilities, labels):
        xp = foreign_namespace(probabilities)
        if xp is not None:
            position = from_numpy(self.position, xp, device_of(labels))
            picked = xp.nonzero(xp.take(position, labels) >= 0)[0]
            probabilities = to_numpy(xp.take(probabilities, picked, axis=0))
            labels = to_numpy(xp.take(labels, picked))
        rows = self._rows(labels)
        groups = self.position[labels[rows]]
        scores = self.scorer(probabilities[rows], labels[rows])
        return scores, groups, self._code_tally(probabilities, labels)

    def _code_tally(self, probabilities, labels):
        """``(K * N_CODES,)`` counts of (label, float16 code of ``p_y``) over the
        non-background rows (``None``: not counted, for rows that are not float16)."""
        if not self.cccp_codes or self.single_pass or probabilities.dtype != np.float16:
            return None
        rows = np.flatnonzero(~self.model.background_[labels])
        row_labels = labels[rows]
        codes = label_codes_of_rows(probabilities, rows, row_labels)
        index = row_labels.astype(np.intp)
        index <<= CODE_BITS
        index |= codes
        return np.bincount(index, minlength=self.tally_size)

    def label_mask(self):
        return self.model.is_rare_

    def code_rows(self, probabilities, labels):
        if probabilities.dtype != np.float16:
            return None
        rows = self._rows(labels)
        codes = self.model._gate().float16_codes(probabilities[rows], labels[rows])
        return None if codes is None else (codes, self.position[labels[rows]],
                                           self._code_tally(probabilities, labels))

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
        if self.cccp_codes and tally is not None and np.any(tally):
            self.cccp_thresholds = _cccp_from_codes(model, np.asarray(tally))
        return {"occupied_thresholds_": gates}


#: At most this many rows flagged by the gate are kept in memory for the size stage (an
#: in-memory fit holds its rows anyway; beyond this the size stage gates the rows itself).
FLAGGED_ROWS = 1 << 22


class _SemanticStage(CalibrationStage):
    """Algorithm 1, lines 6-16 (``rule="paper"``) or the direct rule: α_o^y of non-rare
    classes, α_s^y, and q_s^y on occupied rows.

    Groups ``0..K-1`` hold the gated rows' scores of each class. With
    ``unattainable="cccp"``, groups ``K..2K-1`` hold every row's score of each class, so the
    CCCP threshold of a class the gate cannot serve is selected in the same pass: whether a
    class falls back is known from the counts alone (its gated rank exceeds its gated rows).
    """

    codes_plane_rows = scores_plane_rows = True  # both index the non-background rows

    def __init__(self, model: Any, cccp_hint: np.ndarray | None = None):
        self.model = model
        self.with_fallback = model.unattainable == "cccp"
        self.n_groups = model.n_classes_ * (2 if self.with_fallback else 1)
        self.tally_size = model.n_classes_
        # With every class's CCCP threshold from the first pass (cccp_hint, float16 passes),
        # this pass also counts the size check's entries: see _SizeCounts.
        self.size_counts = None
        if (cccp_hint is not None and self.with_fallback and model.rule == "direct"
                and not model.gated_nodes_.size):
            self.size_counts = _SizeCounts(model, cccp_hint)
            self.tally_size += self.size_counts.tally_size
        self.size_entries: dict = {}
        self.occupied_of: dict = {}  # occupied-mask functions per input dtype
        # Device rows are scored where they live, except through a tree's node gates.
        self.any_namespace = not model.gated_nodes_.size
        # In one pass over rows in memory (single_pass), the rows the top gate flags, every
        # label's (the size stage's gated entries): per block, None once not kept.
        self.flagged: list | None = [] if (
            self.with_fallback and model.rule == "direct") else None
        self.n_flagged = 0
        self.screens: dict = {}  # the gate's screen per input dtype

    def _with_fallback_rows(self, scores, row_labels, occupied):
        """Gated scores in groups ``y``; with the fallback, every score again in ``K + y``."""
        if not self.with_fallback:
            return scores[occupied], row_labels[occupied]
        return (np.concatenate([scores[occupied], scores]),
                np.concatenate([row_labels[occupied], row_labels + self.model.n_classes_]))

    def _gated(self, probabilities, labels):
        """The non-background rows (``None`` where not gathered), their positions and labels,
        which are predicted occupied, and the misses per class."""
        model, dtype = self.model, probabilities.dtype
        if dtype not in self.occupied_of:
            self.occupied_of[dtype] = model._occupied_builder(dtype)
        rows = np.flatnonzero(~model.background_[labels])
        row_labels = labels[rows]
        block = None
        if self.single_pass and self.flagged is not None and isinstance(probabilities,
                                                                         np.ndarray):
            occupied = self._flag_rows(probabilities)[rows]
        else:
            if self.single_pass:  # rows not kept whole: the size stage gates them itself
                self.flagged = None
            block = take_rows(probabilities, rows)
            occupied = self.occupied_of[dtype](block)
        if model.gated_nodes_.size:  # a tree: every gate on the label's path must pass too
            inside = np.flatnonzero(occupied)
            passes = model._path_passes(take_rows(probabilities, rows[inside]))
            occupied[inside] = passes[np.arange(inside.shape[0]), row_labels[inside]]
        misses = np.bincount(row_labels[~occupied], minlength=model.n_classes_)
        return block, rows, row_labels, occupied, misses.astype(np.int64)

    def _flag_rows(self, probabilities: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: the top gate's decision on every row of an in-memory block (the rows
        its screen leaves gated once), keeping the flagged rows for the size stage, which
        then counts its gated entries on them alone. Stops keeping beyond
        :data:`FLAGGED_ROWS` rows."""
        dtype = probabilities.dtype
        if dtype not in self.screens:
            self.screens[dtype] = self.model._gate_screen(dtype)
        screen = self.screens[dtype]
        flags = np.zeros(probabilities.shape[0], dtype=bool)
        if screen is not None:
            unsure = _unsure_rows(probabilities, *screen)
            candidates = take_rows(probabilities, unsure)
        else:
            unsure, candidates = np.arange(probabilities.shape[0]), probabilities
        passed = np.flatnonzero(self.occupied_of[dtype](candidates))
        flags[unsure[passed]] = True
        flagged = take_rows(candidates, passed)
        self.n_flagged += flagged.shape[0]
        if self.flagged is not None and self.n_flagged > FLAGGED_ROWS:
            self.flagged = None
        elif self.flagged is not None:  # per block, in order: its row count and flagged rows
            self.flagged.append((probabilities.shape[0], flagged))
        return flags

    def label_mask(self):
        # counting the size check's entries reads every row
        return None if self.size_counts is not None else ~self.model.background_

    def _tally(self, probabilities, labels, block, rows, occupied, misses):
        """The misses, and with :class:`_SizeCounts` the size check's counts of these rows."""
        if self.size_counts is None:
            return misses
        occupied_of = self.occupied_of[probabilities.dtype]
        if block is None:
            block = take_rows(probabilities, rows)
        return np.concatenate([misses, self.size_counts.rows(
            probabilities, labels, block, occupied, occupied_of)])

    def score_rows(self, probabilities, labels):
        xp = foreign_namespace(probabilities)
        if xp is not None:
            return self._device_rows(probabilities, labels, xp)
        block, rows, row_labels, occupied, misses = self._gated(probabilities, labels)
        scores = (lac_scores_of_rows(probabilities, rows, row_labels) if block is None
                  else lac_scores(block, row_labels))
        tally = self._tally(probabilities, labels, block, rows, occupied, misses)
        scores, groups = self._with_fallback_rows(scores, row_labels, occupied)
        return scores, groups, tally

    def _device_rows(self, probabilities, labels, xp):
        """:meth:`score_rows` of device rows, on the device: the gate's device builder and
        LAC scores ``1 - p_y`` (one correctly rounded subtraction, exact anywhere)."""
        model = self.model
        self.flagged = None  # device rows: the size stage gates them itself
        device = device_of(probabilities)
        background = from_numpy(model.background_, xp, device)
        rows = xp.nonzero(~xp.take(background, labels))[0]
        block = xp.take(probabilities, rows, axis=0)
        row_labels = xp.take(labels, rows)
        dtype = numpy_dtype(xp, probabilities.dtype)
        occupied = model._occupied_builder(dtype, xp, device)(block)
        misses = group_counts(row_labels[~occupied], int(rows.shape[0]), model.n_classes_)
        if not self.with_fallback:
            hits = row_labels[occupied]
            return lac_scores(block[occupied], hits), hits, misses
        scores = lac_scores(block, row_labels)
        return (xp.concat([scores[occupied], scores]),
                xp.concat([row_labels[occupied], row_labels + model.n_classes_]), misses)

    def code_rows(self, probabilities, labels):
        if probabilities.dtype != np.float16:
            return None
        block, rows, row_labels, occupied, misses = self._gated(probabilities, labels)
        if block is None:
            block = take_rows(probabilities, rows)
        tally = self._tally(probabilities, labels, block, rows, occupied, misses)
        codes, groups = self._with_fallback_rows(float16_codes(block, row_labels), row_labels,
                                                 occupied)
        return codes, groups, tally

    def _levels(self, counts, tally):
        """Per class: the gated rows, all rows, the plug-in α_o^y and Proposition 1's α_s^y
        (a function of the counts and the misses: nothing is stored)."""
        model = self.model
        k = model.n_classes_
        hits, misses = counts[:k], tally[:k]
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
                  "occupied_misses_": tally[:k].copy(), "fallback_thresholds_": fallback,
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
                if self.size_counts is not None and self.size_candidates.size:
                    decided = self.size_counts.decide(self.size_candidates, gated, cccp,
                                                      np.asarray(tally[k:]))
                    if decided is not None:  # no size pass: the counts of this one decide
                        switched, self.size_entries = decided
                        fallback[switched] = cccp[switched]
                        fitted["fallback_classes_"] = np.flatnonzero(~np.isnan(fallback))
                        self.size_candidates = np.zeros(0, dtype=np.int64)
        return fitted


class _NodeGateStage(CalibrationStage):
    """The gates of the tree's internal nodes below ``occupied`` (``tree=``): for each such
    node ``v`` with rare leaves under it and each rare leaf ``y`` under ``v``, the conformal
    quantile at ``α_o^y`` of ``v``'s geometric score on the rows labelled ``y``."""

    collect_first = True  # rare-class rows only
    scores_plane_rows = True  # indexes the rare-class rows

    def __init__(self, model: Any):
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


def _direct_ranks(model: Any, total: np.ndarray) -> np.ndarray:
    """The direct rule: for each non-background class, the conformal rank at level α_y among
    ALL of its calibration rows, applied to the composite score (``1 - p_y`` on gated rows,
    +inf elsewhere). The gated scores are the finite ones, so this rank selects among them;
    a rank above the class's gated count lands on a +inf (the threshold is +inf).

    A rare class's rows also fit the gate, which costs at most ``1/(n + 1)`` of coverage
    (docs/math.md): its rank is one higher, so its guarantee is exact as well."""
    alphas = np.where(model.background_, np.nan, model.alpha_)
    return conformal_ranks(total, alphas) + _rank_bumps(model)


def _rank_bumps(model: Any) -> np.ndarray:
    """``(K,)`` int: how many ranks the direct rule adds to each class — one per gate on its
    path that is fitted on its own rows (the top gate for a rare class, and in a tree every
    gated node above a rare leaf: docs/math.md); 0 for every other class."""
    bumps = model.is_rare_.astype(np.int64)
    if model.gated_nodes_.size:
        under = model.tree_.membership[model.gated_nodes_] & model.is_rare_[None, :]
        bumps += under.sum(axis=0)
    return bumps


def _unreached_classes(model: Any,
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


def _warn_fallback(model: Any, unreached: np.ndarray,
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

