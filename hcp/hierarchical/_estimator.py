"""The estimator :class:`HierarchicalConformalClassifier` (HCP)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp._array_api import (
    from_numpy,
    host_fallback,
)
from hcp._base import ConformalClassifierMixin
from hcp._groups import GROUP_ATTRIBUTES
from hcp._hierarchical_groups import (
    GROUP_EXTRA_ATTRIBUTES,
    group_guarantees,
    group_occupied_builder,
    group_set_builder,
    grouped_stages,
)
from hcp._sets import FloorComparison, RowFill, lac_floors
from hcp._validation import BLOCK_ROWS
from hcp.hierarchical._gate import GateMixin
from hcp.hierarchical._params import ParamsMixin
from hcp.hierarchical._scan_gate import ScanGateMixin
from hcp.hierarchical._stages import (
    SIZE_MARGIN,
    _GeometricStage,
    _NodeGateStage,
    _SemanticStage,
    _SizeStage,
    _warn_fallback,
)
from hcp.hierarchical._state import SavedStateMixin
from hcp.persistence import register
from hcp.score_objects import saved_geometric_score
from hcp.scores import DEFAULT_EPSILON

__all__ = ["HierarchicalConformalClassifier"]


@register
class HierarchicalConformalClassifier(ParamsMixin, SavedStateMixin, GateMixin, ScanGateMixin,
                                      ConformalClassifierMixin):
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
    #: The gate's screen, estimate and exact rescoring per block: twice the usual rows.
    _predict_block_rows = 2 * BLOCK_ROWS
    node_gate_thresholds_: np.ndarray | None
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

    # -- parameters ----------------------------------------------------------------------

    # -- the tree's node gates (tree=...) ------------------------------------------------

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
        geometric = None
        if self._scan_gated():
            self._install_scan_gates()
        else:
            # The direct rule's size check can be counted in the semantic pass once every
            # class's CCCP threshold is known from the first one (float16 passes).
            geometric = _GeometricStage(self, cccp_codes=(
                self.rule == "direct" and self.unattainable == "cccp"
                and not self.gated_nodes_.size))
            yield geometric
        if self.gated_nodes_.size:
            yield _NodeGateStage(self)
        else:
            self.node_gate_thresholds_ = None
        semantic = _SemanticStage(self, None if geometric is None else geometric.cccp_thresholds)
        yield semantic
        size = None
        if semantic.size_candidates.size:
            size = _SizeStage(self, semantic)
            yield size
        # One warning, once every stage is done (the generator runs on to its end).
        entries = size.entries if size is not None else semantic.size_entries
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

        def build_two_level(block: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
            # Every row compared once with the thresholds inside the gate (the background's
            # never pass, a fallback class's is its CCCP threshold, applied everywhere), then
            # the rows the gate does not flag keep the background and the fallback classes.
            occupied = occupied_of(block)
            sets = compare(block, np.empty(block.shape, dtype=bool) if out is None else out)
            # the flag repeated along each row: a flat AND (a broadcast one is slow on short rows)
            flags = np.repeat(occupied, block.shape[1]).reshape(block.shape)
            if fallback.size:
                flags |= ungated[None, :]
            np.logical_and(sets, flags, out=sets)
            sets[:, background] = ~occupied[:, None]
            return sets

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
        background = np.flatnonzero(self.background_)
        if gated_tree:
            return build

        def build_by_layout(block: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
            # a strided block (a volume's transposed planes) is compared row by row only where
            # the gate flags: the whole-block comparison pays for the strides on every row
            if block.flags.c_contiguous:
                return build_two_level(block, out)
            return build(block, out)

        return build_by_layout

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
