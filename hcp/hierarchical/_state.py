"""Checking a saved HCP model: every fitted array and Algorithm 1's relations between them."""

from __future__ import annotations

import numpy as np

from hcp._hierarchical_groups import check_hcp_group_state
from hcp.alpha import semantic_alpha
from hcp.hierarchical import _EstimatorPart
from hcp.persistence import (
    LOWEST_LABEL_SCORE,
    check_infinite_where,
    check_lowest_score,
    check_same,
    saved_array,
    saved_counts,
)
from hcp.quantile import conformal_ranks

__all__ = ["SavedStateMixin"]


class SavedStateMixin(_EstimatorPart):
    """The loading checks of :class:`hcp.HierarchicalConformalClassifier`."""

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
