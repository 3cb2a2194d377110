"""HCP with groups (Mondrian): both levels calibrated per (class, group).

``HierarchicalConformalClassifier.fit(X, y, groups=g)`` fits, in the same passes over the data,
the model without groups (the *pooled* model: the estimator's own attributes) and one HCP per
group on that group's rows (the *group models*): the rare classes' gates ``q_o^{y,g}`` on the
rows of class ``y`` in group ``g``, then the direct rule's composite-score thresholds
``q^{y,g}`` on the class-``y`` rows of group ``g`` through group ``g``'s gate, with every
fallback of the direct rule (unattainable → the cell's CCCP threshold, the size fallback)
decided inside the group. Two kinds of cells have too few rows and use the pooled model:

* a rare class ``y`` whose rows in ``g`` are too few for its gate level ``α_o^y``
  (``group_gate_fallback_``): group ``g``'s gate uses the pooled ``q_o^y`` (and, in a tree,
  the pooled node gates of ``y``), and class ``y`` itself is predicted in ``g`` by the pooled
  model (its gate is then not a quantile of the cell's rows, so the cell keeps only the pooled
  statement);
* a class whose rows in ``g`` are too few for its CCCP rank at ``α_y`` (``group_fallback_``,
  which also holds the cells above): class ``y`` is predicted in ``g`` by the pooled model.

The stages of all ``G + 1`` models run side by side (:class:`FanOutStage`): a stage sees the
``label + K * group position`` codes of :mod:`hcp._groups`, hands the pooled model's stage
every row and each group model's stage its group's rows, and keeps their selection problems
apart by offsetting their groups. In memory, streaming and on Dask the same stages run, so the
fits are the same bit for bit.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from hcp.calibration import CalibrationStage
from hcp.quantile import conformal_ranks

__all__ = ["FanOutStage", "GROUP_EXTRA_ATTRIBUTES", "grouped_stages", "group_set_builder",
           "group_occupied_builder", "group_guarantees", "check_hcp_group_state"]

#: HCP's fitted group attributes beyond :data:`hcp._groups.GROUP_ATTRIBUTES`.
GROUP_EXTRA_ATTRIBUTES = ("group_gate_fallback_", "group_occupied_thresholds_",
                          "group_fitted_")


class FanOutStage(CalibrationStage):
    """Stages of several models run as one: ``parts`` is a list of ``(member, stage)``; member
    0 sees every row, member ``g + 1`` the rows of user group ``g``. With ``cell_counts`` the
    tally also counts the rows of every (class, group) cell (``K * G`` entries at its end).

    With ``lenient_gates`` the group models' gate stages rank without their check that every
    rare class has rows (a cell without rows falls back instead of failing). ``after(cells)``
    runs once every part has finished."""

    def __init__(self, parts: list, n_classes: int, n_user_groups: int,
                 cell_counts: bool = False, lenient_gates: bool = False,
                 after: Any = None):
        self.parts = parts
        self.n_classes = int(n_classes)
        self.n_user_groups = int(n_user_groups)  # the streaming label bound reads it
        sizes = [stage.n_groups for _, stage in parts]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.n_groups = int(self.offsets[-1])
        tallies = [stage.tally_size for _, stage in parts]
        self.tally_offsets = np.concatenate([[0], np.cumsum(tallies)]).astype(np.int64)
        self.cell_counts = cell_counts
        self.tally_size = int(self.tally_offsets[-1]) + (
            self.n_classes * self.n_user_groups if cell_counts else 0)
        self.lenient_gates = lenient_gates
        self.after = after

    def score_rows(self, probabilities, labels):
        return self._rows(probabilities, labels, "score_rows")

    def code_rows(self, probabilities, labels):
        """The parts' float16 codes when every part codes its rows (else ``None``: scored)."""
        return self._rows(probabilities, labels, "code_rows")

    def _rows(self, probabilities, labels, method: str):
        codes = np.asarray(labels, dtype=np.int64)
        decoded, positions = codes % self.n_classes, codes // self.n_classes
        scores, groups = [], []
        tally = np.zeros(self.tally_size, dtype=np.int64)
        for index, (member, stage) in enumerate(self.parts):
            if member == 0:
                block, block_labels = probabilities, decoded
            else:
                rows = np.flatnonzero(positions == member - 1)
                if not rows.size:
                    continue
                block, block_labels = probabilities[rows], decoded[rows]
            result = getattr(stage, method)(block, block_labels)
            if result is None:  # this part has no codes for these rows
                return None
            part_scores, part_groups, part_tally = result
            part_groups = (np.zeros(part_scores.shape[0], dtype=np.int64) if part_groups is None
                           else np.asarray(part_groups, dtype=np.int64))
            scores.append(part_scores if method == "code_rows"
                          else np.asarray(part_scores, dtype=np.float64))
            groups.append(np.where(part_groups >= 0, part_groups + self.offsets[index], -1))
            if part_tally is not None and stage.tally_size:
                start = self.tally_offsets[index]
                tally[start : start + stage.tally_size] += np.asarray(part_tally, np.int64)
        if self.cell_counts:
            cells = decoded * self.n_user_groups + positions
            tally[self.tally_offsets[-1]:] += np.bincount(
                cells, minlength=self.n_classes * self.n_user_groups)
        if not scores:
            empty = np.empty(0, dtype=np.uint16 if method == "code_rows" else np.float64)
            return empty, np.empty(0, dtype=np.int64), tally if self.tally_size else None
        return (np.concatenate(scores), np.concatenate(groups),
                tally if self.tally_size else None)

    def _part_tally(self, tally, index: int, stage: CalibrationStage):
        if not stage.tally_size:
            return None
        start = self.tally_offsets[index]
        return np.asarray(tally[start : start + stage.tally_size], dtype=np.int64)

    def ranks(self, counts, tally):
        out = []
        for index, (member, stage) in enumerate(self.parts):
            part = np.asarray(counts[self.offsets[index] : self.offsets[index + 1]], np.int64)
            if self.lenient_gates and member:
                rare = stage.model.rare_classes_
                rank = conformal_ranks(part, stage.model.occupied_alpha_[rare])
            else:
                rank = stage.ranks(part, self._part_tally(tally, index, stage))
            out.append(np.asarray(rank, np.int64))
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def finish(self, thresholds, counts, tally):
        """Each part's attributes go to its own model (the estimator's, member 0, and the
        group models'), so this stage stores them itself and returns ``None``; ``after``
        then reads them."""
        for index, (_, stage) in enumerate(self.parts):
            window = slice(self.offsets[index], self.offsets[index + 1])
            fitted = stage.finish(np.asarray(thresholds[window]), np.asarray(counts[window]),
                                  self._part_tally(tally, index, stage))
            for name, value in (fitted or {}).items():
                setattr(stage.model, name, value)
        if self.after is not None:
            cells = None
            if self.cell_counts:
                cells = np.asarray(tally[self.tally_offsets[-1]:], dtype=np.int64).reshape(
                    self.n_classes, self.n_user_groups)
            self.after(cells)


def _check_grouped_params(model: Any) -> None:
    if model.rule != "direct":
        raise ValueError(
            "groups: HCP calibrates by groups with rule='direct' only (Proposition 1's "
            "plug-in level of rule='paper' has no per-cell guarantee to keep); use "
            "rule='direct' or fit without groups")
    if model.occupied_risk is not None:
        raise ValueError(
            "groups: not combined with occupied_risk (the per-scan gate is one risk-controlled "
            "threshold over whole scans, not a per-group quantile); use occupied_alpha")


def grouped_stages(model: Any, n_classes: int, n_user_groups: int, stage_classes: tuple,
                   size_margin: float):
    """The calibration stages of ``model`` (fitted parameters already set) with groups;
    ``stage_classes`` are HCP's geometric, node gate, semantic and size stages (this module
    imports nothing of :mod:`hcp.hierarchical`, which builds on it)."""
    _GeometricStage, _NodeGateStage, _SemanticStage, _SizeStage = stage_classes  # noqa: N806
    _check_grouped_params(model)
    params = model.get_params(deep=False)
    subs = []
    for _ in range(n_user_groups):
        sub = type(model)(**params)
        sub._start_fit(n_classes)
        subs.append(sub)
    members = [model, *subs]
    model._group_models = subs
    fit = _GroupFit(model, subs)
    yield FanOutStage([(m, _GeometricStage(member)) for m, member in enumerate(members)],
                      n_classes, n_user_groups, cell_counts=True, lenient_gates=True,
                      after=fit.after_gates)
    if model.gated_nodes_.size:
        yield FanOutStage([(m, _NodeGateStage(member)) for m, member in enumerate(members)],
                          n_classes, n_user_groups, after=fit.after_nodes)
    else:
        for member in members:
            member.node_gate_thresholds_ = None
    semantic = [_SemanticStage(member) for member in members]
    yield FanOutStage(list(enumerate(semantic)), n_classes, n_user_groups)
    sizes = [(m, _SizeStage(members[m], stage)) for m, stage in enumerate(semantic)
             if stage.size_candidates.size]
    if sizes:
        yield FanOutStage(sizes, n_classes, n_user_groups)
    entries = {m: stage.entries for m, stage in sizes}
    _store_group_state(model, subs, fit.cells, fit.gate_fallback)
    _warn_group_fallback(model, subs, semantic[1:], entries, size_margin)


class _GroupFit:
    """What the stages of a grouped fit hand on (plain attributes and bound methods, so the
    stages stay picklable for Dask workers): the cell counts, the gate cells that fall back,
    and the pooled gate thresholds copied into those cells."""

    def __init__(self, model: Any, subs: list):
        self.model, self.subs = model, subs
        self.cells: np.ndarray = np.zeros((0, 0), dtype=np.int64)
        self.gate_fallback: np.ndarray = np.zeros((0, 0), dtype=bool)

    def after_gates(self, cells: np.ndarray) -> None:
        model, rare = self.model, self.model.rare_classes_
        self.cells = cells
        ranks = np.stack([conformal_ranks(cells[rare, g], model.occupied_alpha_[rare])
                          for g in range(cells.shape[1])], axis=1)
        self.gate_fallback = np.zeros(cells.shape, dtype=bool)
        self.gate_fallback[rare] = ranks > cells[rare]
        for g, sub in enumerate(self.subs):
            fell = rare[self.gate_fallback[rare, g]]
            sub.occupied_thresholds_[fell] = model.occupied_thresholds_[fell]
            sub.n_calibration_ = int(cells[:, g].sum())

    def after_nodes(self, _cells: Any) -> None:
        for g, sub in enumerate(self.subs):
            fell = np.flatnonzero(self.gate_fallback[:, g])
            table = sub.node_gate_thresholds_
            assert table is not None  # a tree with gated nodes
            table[:, fell] = self.model.node_gate_thresholds_[:, fell]


def _store_group_state(model: Any, subs: list, cells: np.ndarray,
                       gate_fallback: np.ndarray) -> None:
    """The fitted group attributes from the group models and the cell counts."""
    model.group_counts_ = cells
    model.group_gate_fallback_ = gate_fallback
    model.group_fallback_ = _semantic_fallback(model, cells, gate_fallback)
    model.group_fitted_ = [_fitted_state(sub) for sub in subs]
    _store_group_tables(model, subs)


def _semantic_fallback(model: Any, cells: np.ndarray, gate_fallback: np.ndarray) -> np.ndarray:
    """Cells predicted by the pooled model: too few rows for the class's CCCP rank at α_y,
    or a rare class whose gate cell fell back."""
    alphas = np.where(model.background_, np.nan, model.alpha_)
    ranks = np.stack([conformal_ranks(cells[:, g], alphas) for g in range(cells.shape[1])],
                     axis=1)
    return (~model.background_[:, None] & (ranks > cells)) | gate_fallback


def _store_group_tables(model: Any, subs: list) -> None:
    """``group_thresholds_`` (the cells' direct-rule thresholds, the pooled one where the cell
    falls back) and ``group_occupied_thresholds_`` (each group's gate thresholds)."""
    fallback = model.group_fallback_
    model.group_thresholds_ = np.stack([sub.semantic_thresholds_ for sub in subs], axis=1)
    model.group_thresholds_ = np.where(fallback, model.semantic_thresholds_[:, None],
                                       model.group_thresholds_)
    model.group_occupied_thresholds_ = np.stack([sub.occupied_thresholds_ for sub in subs],
                                                axis=1)


def _fitted_state(sub: Any) -> dict:
    return {name: getattr(sub, name) for name in sub._fitted_attributes
            if name not in ("group_values_", "group_thresholds_", "group_counts_",
                            "group_fallback_", *GROUP_EXTRA_ATTRIBUTES)}


def _warn_group_fallback(model: Any, subs: list, semantic: list, entries: dict,
                         size_margin: float) -> None:
    """One warning naming every (class, group) cell that does not use its own direct-rule
    threshold, and why."""
    from hcp.quantile import minimum_calibration_size

    values = model.group_values_
    cells, gate_fallback, fallback = (model.group_counts_, model.group_gate_fallback_,
                                      model.group_fallback_)
    reasons = []
    for y, g in np.argwhere(fallback).tolist():
        n = int(cells[y, g])
        if gate_fallback[y, g]:
            needed = minimum_calibration_size(float(model.occupied_alpha_[y]))
            why = f"gate level alpha_o {float(model.occupied_alpha_[y]):.4g} needs {needed}"
        else:
            needed = minimum_calibration_size(float(model.alpha_[y]))
            why = f"target {1 - float(model.alpha_[y]):.4g} needs {needed}"
        reasons.append(f"class {y} in group {int(values[g])} ({n} rows, {why}): too few "
                       "rows, uses the model calibrated without groups")
    for g, (sub, stage) in enumerate(zip(subs, semantic, strict=True)):
        for y in stage.unreached.tolist():
            if fallback[y, g]:
                continue
            n = int(sub.occupied_hits_[y] + sub.occupied_misses_[y])
            reasons.append(f"class {y} in group {int(values[g])} (gate recall "
                           f"{sub.occupied_hits_[y] / max(n, 1):.4g} on {n} rows, target "
                           f"{1 - float(model.alpha_[y]):.4g}): unattainable through the "
                           "gate, calibrated without it in this group")
        for y, (inside, without) in entries.get(g + 1, {}).items():
            if fallback[y, g]:
                continue
            reasons.append(f"class {y} in group {int(values[g])} ({inside} set entries "
                           f"through the gate, {without} without, more than {size_margin:g} "
                           "times): calibrated without the gate in this group")
    if reasons:
        shown = "; ".join(reasons[:8])
        more = f"; and {len(reasons) - 8} more" if len(reasons) > 8 else ""
        warnings.warn(f"HierarchicalConformalClassifier: {shown}{more} (see group_fallback_, "
                      "group_gate_fallback_ and each group's fallback_classes_)",
                      UserWarning, stacklevel=7)


def group_guarantees(model: Any) -> list[str]:
    """The voxel statements of a model fitted with groups, per class (and rare-class gate):
    which groups calibrate it on their own rows, and which use the fit without groups."""
    values = model.group_values_
    listed = lambda mask: [int(v) for v in values[mask]]  # noqa: E731
    out = []
    subs = group_models(model)
    for y in np.flatnonzero(~model.background_).tolist():
        target = 1 - float(model.alpha_[y])
        own = ~model.group_fallback_[y]
        without_gate = np.array([y in set(sub.fallback_classes_.tolist()) for sub in subs])
        ungated = listed(own & without_gate)
        text = (f"class {y}: P(y in set | voxel of class y in group g) >= {target:.4g} for "
                f"groups {listed(own)} (one conformal step on the group's rows through the "
                "group's gate" + (f"; without the gate in groups {ungated}" if ungated else "")
                + ")")
        if (~own).any():
            text += (f"; groups {listed(~own)} have too few rows and use the fit without "
                     f"groups (P(y in set | voxel of class y) >= {target:.4g} over all groups)")
        out.append(text)
    for y in model.rare_classes_.tolist():
        own = ~model.group_gate_fallback_[y]
        out.append(f"class {y}: P(group g's gate flags a voxel of class y in group g) >= "
                   f"{1 - float(model.occupied_alpha_[y]):.4g} for groups {listed(own)} "
                   "(voxel quantile of the gate in the group)"
                   + (f"; groups {listed(~own)} use the gate without groups" if (~own).any()
                      else ""))
    return out


def group_models(model: Any) -> list:
    """The fitted group models (rebuilt from ``group_fitted_`` after loading)."""
    subs = getattr(model, "_group_models", None)
    if subs is None:
        subs = [_rebuild(model, state) for state in model.group_fitted_]
        model._group_models = subs
    return subs


def _rebuild(model: Any, state: dict) -> Any:
    sub = type(model)(**model.get_params(deep=False))
    derived = sub._check_params(model.n_classes_)
    for name, value in derived.items():
        setattr(sub, name, value)
    for name, value in state.items():
        setattr(sub, name, value)
    sub.fallback_classes_ = np.flatnonzero(~np.isnan(sub.fallback_thresholds_))
    return sub


def group_set_builder(model: Any, dtype: np.dtype, position: int):
    """Sets of the rows of group ``values[position]``: the group model's, with the pooled
    model's column for every class whose cell falls back."""
    build = group_models(model)[position]._set_builder(dtype)
    pooled_columns = np.flatnonzero(model.group_fallback_[:, position])
    if not pooled_columns.size:
        return lambda block: build(block)
    pooled = model._set_builder(dtype)

    def with_pooled(block: np.ndarray) -> np.ndarray:
        sets = build(block)
        sets[:, pooled_columns] = pooled(block)[:, pooled_columns]
        return sets

    return with_pooled


def group_occupied_builder(model: Any, dtype: np.dtype, position: int):
    """Group ``values[position]``'s gate."""
    return group_models(model)[position]._occupied_builder(dtype)


def check_hcp_group_state(model: Any, fitted: dict, derived: dict) -> None:
    """Loading: the group attributes are all null, or consistent with each other, with the
    pooled state and, per group, with the checks of a fit without groups."""
    from hcp._groups import GROUP_ATTRIBUTES, saved_group_values, saved_with_groups
    from hcp.persistence import check_same, saved_array

    if not saved_with_groups(fitted, (*GROUP_ATTRIBUTES, *GROUP_EXTRA_ATTRIBUTES)):
        return
    _check_grouped_params(model)
    k = fitted["n_classes_"]
    values = saved_group_values(fitted)
    n_groups = values.shape[0]
    shape = (k, n_groups)
    cells = saved_array(fitted["group_counts_"], "group_counts_", "iu", shape)
    if (cells < 0).any():
        raise ValueError("fitted.group_counts_: a count is negative")
    if int(cells.sum()) != fitted["n_calibration_"]:
        raise ValueError(f"fitted.group_counts_: sums to {int(cells.sum())}, but "
                         f"fitted.n_calibration_ is {fitted['n_calibration_']}")
    pooled_total = fitted["occupied_hits_"] + fitted["occupied_misses_"]
    check_same(np.where(fitted["background_"], 0, cells.sum(axis=1)), pooled_total,
               "group_counts_ (summed over groups)", "the pooled hit and miss counts")
    states = fitted["group_fitted_"]
    if not isinstance(states, list) or len(states) != n_groups or not all(
            isinstance(state, dict) for state in states):
        raise ValueError(f"fitted.group_fitted_: expected a list of {n_groups} objects (one "
                         "fitted state per group)")
    rare = derived["rare_classes_"]
    gate_ranks = np.stack([conformal_ranks(cells[rare, g], derived["occupied_alpha_"][rare])
                           for g in range(n_groups)], axis=1)
    gate_fallback = np.zeros(shape, dtype=bool)
    gate_fallback[rare] = gate_ranks > cells[rare]
    check_same(saved_array(fitted["group_gate_fallback_"], "group_gate_fallback_", "b", shape),
               gate_fallback, "group_gate_fallback_", "the saved group counts")
    fallback = _semantic_fallback(_Masks(fitted), cells, gate_fallback)
    check_same(saved_array(fitted["group_fallback_"], "group_fallback_", "b", shape),
               fallback, "group_fallback_", "the saved group counts and error rates")
    subs = []
    for g, raw in enumerate(states):
        subs.append(_checked_group_state(model, fitted, derived, raw, g, cells[:, g],
                                         gate_fallback[:, g]))
    stand_in = _Masks(fitted)
    stand_in.group_fallback_ = fallback
    _store_group_tables(stand_in, subs)
    check_same(saved_array(fitted["group_thresholds_"], "group_thresholds_", "f", shape,
                           nan=True, positive_inf=True), stand_in.group_thresholds_,
               "group_thresholds_", "the saved group states")
    check_same(saved_array(fitted["group_occupied_thresholds_"], "group_occupied_thresholds_",
                           "f", shape, nan=True, positive_inf=True),
               stand_in.group_occupied_thresholds_, "group_occupied_thresholds_",
               "the saved group states")
    fitted.update(group_values_=values, group_counts_=cells, group_gate_fallback_=gate_fallback,
                  group_fallback_=fallback, group_thresholds_=stand_in.group_thresholds_,
                  group_occupied_thresholds_=stand_in.group_occupied_thresholds_,
                  group_fitted_=[_fitted_state(sub) for sub in subs])


class _Masks:
    """The pooled attributes the group tables are computed from, out of a ``fitted`` dict."""

    group_fallback_: np.ndarray
    group_thresholds_: np.ndarray
    group_occupied_thresholds_: np.ndarray

    def __init__(self, fitted: dict):
        self.background_ = fitted["background_"]
        self.alpha_ = fitted["alpha_"]
        self.semantic_thresholds_ = fitted["semantic_thresholds_"]


def _checked_group_state(model: Any, fitted: dict, derived: dict, raw: dict, g: int,
                         cells: np.ndarray, gate_fallback: np.ndarray) -> Any:
    """One group's state, checked as a fit without groups on the group's rows is (a gate cell
    that fell back holds the pooled threshold instead of its own)."""
    from hcp.persistence import check_same

    sub = type(model)(**model.get_params(deep=False))
    expected = [name for name in sub._fitted_attributes if name not in (
        "group_values_", "group_thresholds_", "group_counts_", "group_fallback_",
        *GROUP_EXTRA_ATTRIBUTES)]
    if set(raw) != set(expected) - set(sub._optional_fitted_attributes) and set(raw) != set(
            expected):
        raise ValueError(f"fitted.group_fitted_[{g}]: expected the fields {sorted(expected)}")
    state: dict[str, Any] = {name: raw.get(name) for name in expected}
    where = f"group_fitted_[{g}]"
    for name in ("n_classes_", "n_calibration_"):
        if state[name] != (k := fitted["n_classes_"] if name == "n_classes_"
                           else int(cells.sum())):
            raise ValueError(f"fitted.{where}.{name}: expected {k}, got {state[name]!r}")
    check_same(np.asarray(state["classes_"]), np.asarray(fitted["classes_"]),
               f"{where}.classes_", "fitted.classes_")
    own = dict(derived)
    own["occupied_alpha_"] = derived["occupied_alpha_"].copy()
    try:
        sub._check_fitted_state(state, own, gate_patched=gate_fallback)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    total = state["occupied_hits_"] + state["occupied_misses_"]
    check_same(total, np.where(derived["background_"], 0, cells), f"{where}.occupied_hits_ + "
               "occupied_misses_", "fitted.group_counts_")
    fell = np.flatnonzero(gate_fallback)
    check_same(state["occupied_thresholds_"][fell], fitted["occupied_thresholds_"][fell],
               f"{where}.occupied_thresholds_ (gate cells that fell back)",
               "the pooled occupied_thresholds_")
    table, pooled_table = state["node_gate_thresholds_"], fitted["node_gate_thresholds_"]
    if table is not None and pooled_table is not None:
        check_same(table[:, fell], pooled_table[:, fell],
                   f"{where}.node_gate_thresholds_ (gate cells that fell back)",
                   "the pooled node_gate_thresholds_")
    for name, value in state.items():
        setattr(sub, name, value)
    return sub
