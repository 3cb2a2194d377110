"""HCP's geometric gate: the rows predicted occupied, exactly, on numpy and device rows."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp._array_api import (
    from_numpy,
    host_fallback,
    scatter_rows,
    screened_at_most,
)
from hcp._gate_bounds import SCREEN_MARGIN as _MARGIN
from hcp._gate_bounds import float_floor as _float_floor
from hcp._plane_rows import take_rows
from hcp._validation import SUM_TOLERANCE
from hcp.hierarchical import _EstimatorPart
from hcp.score_objects import GeometricScore, geometric_score
from hcp.scores import row_sum

__all__ = ["GateMixin", "_gate_passes", "_unsure_rows"]


def _unsure_rows(block: np.ndarray, background: np.ndarray, floor: float,
                 floor_in_dtype: Any) -> np.ndarray:
    """Positions of the rows whose background mass is below the screen's floor (the only
    rows a label-free gate can flag, :meth:`GateMixin._mass_screen`)."""
    if floor_in_dtype is not None:  # one comparison in the input dtype, no float64 copy
        return np.flatnonzero(block[:, background[0]] < floor_in_dtype)
    return np.flatnonzero(row_sum(block, background) < floor)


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


class GateMixin(_EstimatorPart):
    """The geometric gate of :class:`hcp.HierarchicalConformalClassifier`: its score object,
    the node gates of a tree, the builders of the occupied mask."""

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

    def _gate(self) -> GeometricScore:
        """The geometric score object of ``geometric_score`` (a name or an object)."""
        return geometric_score(self.geometric_score)

    def _gate_scorer(self) -> Any:
        """The gate's scores of rows (``f(rows, labels=None)``), bound to this model's
        background classes and ε once."""
        return self._gate().scorer(self.n_classes_, np.flatnonzero(self.background_),
                                   float(self.epsilon))

    def _geometric_scores_of_labels(self, probabilities: np.ndarray,
                                    labels: np.ndarray) -> np.ndarray:
        """The gate's float64 scores of rows, for their labels (a per-class score) or not."""
        return self._gate_scorer()(probabilities, labels)

    def _label_free_scores(self, probabilities: np.ndarray) -> np.ndarray:
        """The float64 scores of a label-free gate: the exact decisions' reference."""
        return self._gate_scorer()(probabilities)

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
        background, floor, floor_in_dtype = self._mass_screen(gate, limit, dtype)
        if xp is not None:
            return self._device_gate(gate, limit, floor, dtype, xp, device)
        margin = _MARGIN * (1.0 + abs(limit))
        exact = self._gate_scorer()
        estimate = gate.estimate(self.n_classes_, background, float(self.epsilon),
                                 SUM_TOLERANCE[np.dtype(dtype)])

        def occupied(block: np.ndarray) -> np.ndarray:
            unsure = _unsure_rows(block, background, floor, floor_in_dtype)
            result = np.zeros(block.shape[0], dtype=bool)
            if unsure.size == 0:
                return result
            # every row unsure (a pass over the non-background voxels): no copy of the block
            rows = block if unsure.size == block.shape[0] else take_rows(block, unsure)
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
                result[unsure[left]] = exact(rows[left]) <= limit
            return result

        return occupied

    def _mass_screen(self, gate: GeometricScore, limit: float, dtype: np.dtype
                     ) -> tuple[np.ndarray, float, Any]:
        """The background-mass screen of a label-free gate with threshold ``limit``: the
        background columns, the float64 mass floor from which every row provably scores above
        the gate, and that floor in ``dtype`` where one background column decides (else
        ``None``)."""
        background = np.flatnonzero(self.background_)
        n_background = background.shape[0]
        margin = _MARGIN * (1.0 + abs(limit))
        # a search over float64 values: done once per gate, score, ε and dtype (every stage
        # and every predict call asks again)
        key = (gate, limit, n_background, self.n_classes_, float(self.epsilon), np.dtype(dtype))
        cache = self.__dict__.setdefault("_mass_floors", {})
        if key not in cache:
            floor = gate.mass_floor(limit + margin, n_background, self.n_classes_ - n_background,
                                    SUM_TOLERANCE[np.dtype(dtype)], float(self.epsilon))
            cache.clear()  # one gate at a time
            cache[key] = (floor, _float_floor(floor, dtype) if n_background == 1 else None)
        floor, floor_in_dtype = cache[key]
        return background, floor, floor_in_dtype

    def _gate_screen(self, dtype: np.dtype) -> tuple[np.ndarray, float, Any] | None:
        """What :meth:`_occupied_builder` screens rows of ``dtype`` with before it scores them
        (:meth:`_mass_screen`: rows whose background mass reaches the floor are never
        occupied), or ``None`` where it has no such screen (a floor or per-class gate, or a
        gate that passes every row)."""
        gate, rare = self._gate(), self.rare_classes_
        thresholds = self.occupied_thresholds_[rare]
        if gate.floors(thresholds, dtype) is not None or gate.per_class:
            return None
        limit = float(np.max(thresholds))
        return None if limit == np.inf else self._mass_screen(gate, limit, dtype)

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
        exact = self._gate_scorer()

        def occupied(block):
            mass = xp.sum(xp.take(block, background, axis=1), axis=1, dtype=xp.float64)
            rows = xp.nonzero(mass < floor)[0]
            result = xp.zeros(block.shape[0], dtype=xp.bool, device=device)
            if rows.shape[0] == 0:
                return result
            candidates = xp.take(block, rows, axis=0)
            scores = gate.device_scores(xp.astype(candidates, xp.float64), background, others,
                                        epsilon, xp)
            decided = screened_at_most(candidates, scores, limit, exact, xp)
            return scatter_rows(result, rows, decided, xp)

        return occupied
