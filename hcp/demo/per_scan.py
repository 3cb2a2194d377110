"""The demo's per-scan and label-tree sections: what a guarantee says about one scan, and what
a set says at a coarse node of SemanticKITTI's taxonomy.

Two sections, each a function of one model's :class:`hcp.demo.evaluation.VoxelRows`:

* :func:`risk_section` — the distribution over test scans of the geometric gate's per-scan
  miss rate of each rare class, under HCP's voxel-level gate (``occupied_alpha``: the pooled
  occupied recall is at least ``1 - α_o``, nothing per scan) and under conformal risk control
  (``occupied_risk``: the expected share of a scan's class voxels the gate misses is at most
  ``α_o``, over exchangeable scans). :func:`aggregate_risk` pools it over split seeds and
  :func:`plot_risk_per_scan` draws it.
* :func:`tree_section` — HCP with SemanticKITTI's label tree (a gate at every node with a rare
  class under it), node-level coverage (:func:`hcp.metrics.node_coverage`), leaf coverage
  against the targets, and how often the deepest sure node (``predict_node``) is a leaf, a
  coarse node or the root, beside the two-level HCP's sets.

Both return a :class:`Section`: a JSON-ready ``summary`` dict (no NaN: undefined numbers are
``None``) and a tidy ``table``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from hcp import ConformalRiskControl, HierarchicalConformalClassifier, LabelTree
from hcp.metrics import average_set_size, class_coverage, coverage_gap, node_coverage
from hcp.occ.risk import GateMiss
from hcp.risk import LossCurves
from hcp.tree import NO_NODE, deepest_nodes

__all__ = ["Section", "METHODS", "scan_index", "per_scan_miss_rates", "risk_section",
           "aggregate_risk", "plot_risk_per_scan", "tree_section"]

#: The two gates of :func:`risk_section`: key in the summary -> label in the table and figure.
METHODS: dict[str, str] = {"voxel_gate": "voxel-level gate", "risk_control": "risk control"}

_STATEMENTS = {
    "voxel_gate": (
        "HCP with occupied_alpha: the pooled occupied recall of the class over exchangeable "
        "voxels is at least 1 - alpha_o; it says nothing about one scan, and the pool is "
        "dominated by the scans with many voxels of the class"),
    "risk_control": (
        "HCP with occupied_risk (conformal risk control over calibration scans): on a new scan "
        "exchangeable with them, the expected share of its class voxels the gate misses is at "
        "most alpha_o (a scan without the class has loss 0); an expectation over scans, not a "
        "bound on any one scan"),
}


class Section(NamedTuple):
    """What a section function returns: the ``summary`` dict (JSON-ready) and a tidy
    ``table`` (one CSV)."""

    summary: dict
    table: pd.DataFrame


# -- small helpers ---------------------------------------------------------------------------
def _number(value: Any) -> float | None:
    """A JSON number: ``None`` for NaN / inf / None."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _class_names(class_names: Sequence[str] | None, n_classes: int) -> list[str]:
    if class_names is None:
        from hcp.occ.synthetic import CLASS_NAMES

        if len(CLASS_NAMES) == n_classes:
            return list(CLASS_NAMES)
        return [f"class {c}" for c in range(n_classes)]
    names = [str(name) for name in class_names]
    if len(names) != n_classes:
        raise ValueError(f"class_names: {len(names)} names for {n_classes} classes")
    if len(set(names)) != len(names):
        raise ValueError(f"class_names: repeated name in {names}")
    return names


def _check_rows(rows: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    for name in ("calibration_probabilities", "calibration_labels", "test_probabilities",
                 "test_labels"):
        if not hasattr(rows, name):
            raise TypeError(f"rows: expected hcp.demo.evaluation.VoxelRows, missing {name!r}")
    cal_p, cal_y = np.asarray(rows.calibration_probabilities), np.asarray(rows.calibration_labels)
    test_p, test_y = np.asarray(rows.test_probabilities), np.asarray(rows.test_labels)
    if cal_p.ndim != 2 or test_p.ndim != 2 or cal_p.shape[1] != test_p.shape[1]:
        raise ValueError(f"rows: expected (n, K) probabilities with the same K, got calibration "
                         f"{cal_p.shape} and test {test_p.shape}")
    for name, p, y in (("calibration", cal_p, cal_y), ("test", test_p, test_y)):
        if y.shape != (p.shape[0],) or not np.issubdtype(y.dtype, np.integer):
            raise ValueError(f"rows.{name}_labels: expected {p.shape[0]} integer labels, got "
                             f"{y.dtype} of shape {y.shape}")
    return cal_p, cal_y.astype(np.int64), test_p, test_y.astype(np.int64), int(cal_p.shape[1])


def _check_alpha(alpha: Any, n_classes: int) -> np.ndarray:
    values = np.asarray(alpha, dtype=np.float64)
    if values.shape != (n_classes,):
        raise ValueError(f"alpha: expected one target error rate per class ({n_classes}), got "
                         f"shape {values.shape}")
    return values


def _check_rare(rare_classes: Any, n_classes: int) -> list[int]:
    if isinstance(rare_classes, int | np.integer):
        rare_classes = [rare_classes]
    rare = []
    for position, value in enumerate(rare_classes):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ValueError(f"rare_classes: entry {position} is {value!r}, expected a class "
                             "index")
        if not 1 <= int(value) < n_classes:
            raise ValueError(f"rare_classes: entry {position} is {int(value)}, expected an "
                             f"occupied class in 1..{n_classes - 1} (0 is empty)")
        rare.append(int(value))
    if not rare or len(set(rare)) != len(rare):
        raise ValueError(f"rare_classes: expected distinct class indices, got {rare}")
    return rare


def _check_target(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 1:
        raise ValueError(f"{name}: expected a number in (0, 1), got {value!r}")
    return float(value)


def scan_index(offsets: Any, n_rows: int, name: str = "offsets") -> np.ndarray:
    """The scan (block) of each row from block offsets: rows of block ``i`` are
    ``offsets[i]:offsets[i+1]``.

    ``offsets`` must be integers, start at 0, end at ``n_rows`` and not decrease (an empty
    block is a scan without rows).

    Examples
    --------
    >>> scan_index([0, 2, 2, 5], 5).tolist()
    [0, 0, 2, 2, 2]
    """
    values = np.asarray(offsets)
    if values.ndim != 1 or values.size < 2 or not np.issubdtype(values.dtype, np.integer):
        raise ValueError(f"{name}: expected at least two integer offsets (1-D), got "
                         f"{values.dtype} of shape {values.shape}")
    if values[0] != 0 or values[-1] != n_rows:
        raise ValueError(f"{name}: must start at 0 and end at the {n_rows} rows, got "
                         f"{int(values[0])} .. {int(values[-1])}")
    steps = np.diff(values)
    if (steps < 0).any():
        j = int(np.flatnonzero(steps < 0)[0])
        raise ValueError(f"{name}: decreases from {int(values[j])} at position {j} to "
                         f"{int(values[j + 1])}")
    return np.repeat(np.arange(steps.size), steps)


def _calibration_scans(rows: Any, calibration_offsets: Any, n_rows: int
                       ) -> tuple[np.ndarray, int]:
    own = getattr(rows, "calibration_offsets", None)
    if calibration_offsets is None:
        calibration_offsets = own
    elif own is not None and not np.array_equal(np.asarray(own), np.asarray(calibration_offsets)):
        raise ValueError("calibration_offsets: differ from rows.calibration_offsets")
    if calibration_offsets is None:
        raise ValueError("calibration_offsets: the calibration rows' scan blocks are needed "
                         "(pass calibration_offsets=..., or rows with calibration_offsets)")
    scans = scan_index(calibration_offsets, n_rows, "calibration_offsets")
    return scans, int(np.asarray(calibration_offsets).shape[0]) - 1


def _test_scans(rows: Any, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    offsets = getattr(rows, "test_offsets", None)
    if offsets is None:
        raise ValueError("rows.test_offsets: the test rows' scan blocks are needed")
    scans = scan_index(offsets, n_rows, "rows.test_offsets")
    frames = np.asarray(getattr(rows, "test_frames", np.arange(len(offsets) - 1)))
    if frames.shape != (len(offsets) - 1,):
        raise ValueError(f"rows.test_frames: {frames.shape[0] if frames.ndim else 0} frames for "
                         f"{len(offsets) - 1} test blocks (test_offsets); rows split by voxel "
                         "have no scans")
    return scans, frames


def per_scan_miss_rates(flagged: Any, labels: Any, scans: Any, target_class: int,
                        n_scans: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per scan: the voxels of ``target_class``, how many of them the gate leaves unflagged,
    and that share (0 for a scan without the class, as :mod:`hcp.occ.risk` defines the loss).

    Parameters
    ----------
    flagged : (n,) bool
        Whether the gate flags each row (``predict_occupied``).
    labels, scans : (n,) int
        Each row's class and scan ``0..n_scans-1``.

    Returns
    -------
    (voxels, missed) (n_scans,) int64 and miss_rate (n_scans,) float64

    Examples
    --------
    >>> voxels, missed, rate = per_scan_miss_rates([True, False, False, True], [6, 6, 0, 6],
    ...                                            [0, 0, 0, 2], 6, 3)
    >>> voxels.tolist(), missed.tolist(), rate.tolist()
    ([2, 0, 1], [1, 0, 0], [0.5, 0.0, 0.0])
    """
    flagged, labels, scans = (np.asarray(a) for a in (flagged, labels, scans))
    if not flagged.shape == labels.shape == scans.shape or flagged.ndim != 1:
        raise ValueError(f"flagged, labels, scans: expected three (n,) arrays, got shapes "
                         f"{flagged.shape}, {labels.shape}, {scans.shape}")
    in_class = labels == target_class
    voxels = np.bincount(scans[in_class], minlength=n_scans).astype(np.int64)
    missed = np.bincount(scans[in_class & ~flagged.astype(bool)],
                         minlength=n_scans).astype(np.int64)
    rate = np.divide(missed, voxels, out=np.zeros(n_scans), where=voxels > 0)
    return voxels, missed, rate


def _distribution(rates: np.ndarray, target: float) -> dict:
    """Mean, median, 90th percentile (numpy's linear interpolation) and the share of scans
    above ``target``; ``None`` without scans."""
    if rates.size == 0:
        return {"n_scans": 0, "mean": None, "median": None, "p90": None,
                "share_above_target": None}
    return {"n_scans": int(rates.size), "mean": float(rates.mean()),
            "median": float(np.median(rates)), "p90": float(np.quantile(rates, 0.9)),
            "share_above_target": float((rates > target).mean())}


def _empty_method(status: str, message: str | None) -> dict:
    return {"status": status, "message": message, "threshold": None,
            "fitted_occupied_alpha": None, "fitted_gate_scan_risk": None,
            "fitted_gate_scan_empirical_risk": None, "min_alpha": None, "model_statement": None,
            "pooled_miss_rate": None, "all_scans": _distribution(np.zeros(0), 0.0),
            "scans_with_class": _distribution(np.zeros(0), 0.0)}


def _gate_statement(model: HierarchicalConformalClassifier, target_class: int) -> str | None:
    """The fitted model's own statement about its gate and ``target_class``
    (:meth:`~hcp.HierarchicalConformalClassifier.guarantees`)."""
    statements = model.guarantees()
    head = f"class {target_class}: "
    for statement in statements["scan"] + statements["voxel"]:
        if statement.startswith(head) and "gate" in statement and "in set" not in statement:
            return statement
    return None


def _fit(model: HierarchicalConformalClassifier, probabilities, labels, notes: list[str],
         label: str) -> HierarchicalConformalClassifier:
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always", UserWarning)
        model.fit(probabilities, labels)
    notes.extend(f"{label}: {record.message}" for record in records)
    return model


# -- the per-scan section ------------------------------------------------------------------
def risk_section(rows: Any, alpha: Any, rare_classes: Sequence[int],
                 occupied_alpha: float = 0.1, *, epsilon: float = 1e-3,
                 calibration_offsets: Any = None, class_names: Sequence[str] | None = None,
                 model: str = "base", geometric_score: str = "kl") -> Section:
    """Per-scan gate miss rates of the rare classes: the voxel-level gate against risk control.

    Two HCP models are fitted on the calibration rows, both at the per-class targets ``alpha``
    with the rare classes present in calibration:

    * ``voxel_gate`` — ``occupied_alpha=α_o`` (Table 2's setting): the pooled occupied recall
      of each rare class is at least ``1 - α_o`` over exchangeable voxels;
    * ``risk_control`` — ``occupied_risk=α_o``, each rare class's gate chosen by conformal
      risk control (:class:`hcp.ConformalRiskControl`) over the calibration scans: the expected
      share of a new scan's class voxels the gate misses is at most ``α_o``.

    On each test scan, the miss rate of class ``c`` is the share of the scan's class-``c``
    voxels that the model's gate (``predict_occupied``: some rare class passes) leaves
    unflagged; a scan without class-``c`` voxels has miss rate 0, as the risk is defined. The
    gate flags a voxel when any rare class passes its threshold, so each class's miss rate is
    at most the one its own threshold certifies. The distribution is reported over all test
    scans (the population of the guarantee) and over the scans that hold the class.

    Parameters
    ----------
    rows : hcp.demo.evaluation.VoxelRows
        One model's calibration and test rows; ``test_offsets`` / ``test_frames`` give the
        test scans.
    alpha : (K,) float
        Per-class target error rates (Table 2's ``α_y``).
    rare_classes : sequence of int
        Occupied classes to report (the demo's person and bicyclist).
    occupied_alpha : float
        ``α_o``: the voxel gate's occupied α and the risk-control target alike.
    epsilon : float
        ε of the KL score.
    calibration_offsets : (n_calibration_scans + 1,) int, optional
        Block offsets of the calibration scans; by default ``rows.calibration_offsets``. Both
        given must agree.
    class_names : sequence of str, optional
        Default: the synthetic world's (SemanticKITTI's) names when K = 20.
    model : str
        Name of the model the rows come from (in the summary, table and figure).
    geometric_score : {"kl", "lac", "occupied"}
        The gate's score.

    Returns
    -------
    Section
        ``summary`` (``summary["risk"][family]`` of the demo)::

            {"model": str, "target": α_o, "geometric_score": str, "epsilon": float,
             "n_calibration_scans": int, "n_test_scans": int,
             "rare_classes": [int, ...],            # those asked for
             "statements": {"voxel_gate": str, "risk_control": str},
             "notes": [str, ...],                   # absent classes, refusals, fit warnings
             "classes": {name: {
                 "class_index": int,
                 "calibration_voxels": int, "test_voxels": int,
                 "calibration_scans_with_class": int, "test_scans_with_class": int,
                 "voxel_gate" | "risk_control": {
                     "status": "ok" | "absent_from_calibration" | "refused",
                     "message": str | None,          # why not "ok"
                     "threshold": float | None,      # the class's gate threshold q_o
                     "model_statement": str | None,  # the fitted model's words on its gate
                     "fitted_occupied_alpha": float | None,   # model.occupied_alpha_[c]:
                         # given (voxel gate) or the calibration voxels' miss rate (risk)
                     "fitted_gate_scan_risk": float | None,   # gate_scan_risk_[c] (risk):
                         # the certified (n R + 1)/(n + 1) <= α_o
                     "fitted_gate_scan_empirical_risk": float | None,  # R (risk)
                     "min_alpha": float | None,      # smallest certifiable α_o (risk)
                     "pooled_miss_rate": float | None,   # over all test voxels of the class
                     "all_scans" | "scans_with_class": {
                         "n_scans": int, "mean": float | None, "median": float | None,
                         "p90": float | None, "share_above_target": float | None}}}}}

        ``table`` (``risk_per_scan.csv``): one row per (class, method, test scan) with
        columns ``model, class, class_index, method, scan, scan_position, class_voxels,
        missed_voxels, miss_rate, above_target, target`` (``method`` as in :data:`METHODS`,
        ``scan`` the test frame, ``scan_position`` its block).

    Raises
    ------
    ValueError
        A rare class that is not an occupied class index, offsets that do not match the rows,
        ``alpha`` of the wrong length, ``occupied_alpha`` outside (0, 1).

    Examples
    --------
    >>> from hcp.demo.evaluation import VoxelRows
    >>> rng = np.random.default_rng(0)
    >>> y = rng.choice(3, size=1200, p=[0.7, 0.2, 0.1])
    >>> P = rng.dirichlet(np.ones(3), size=1200) * 0.4
    >>> P[np.arange(1200), y] += 0.6
    >>> index, visible = np.zeros(600, dtype=np.int64), np.ones(600, dtype=bool)
    >>> rows = VoxelRows(P[:600], y[:600], index, visible, P[600:], y[600:], index, visible,
    ...                  test_frames=np.arange(20), test_offsets=np.arange(0, 601, 30))
    >>> section = risk_section(rows, np.full(3, 0.2), [2], 0.1, class_names=["e", "a", "b"],
    ...                        calibration_offsets=np.arange(0, 601, 30))
    >>> section.summary["classes"]["b"]["risk_control"]["status"]
    'ok'
    >>> sorted(set(section.table["method"]))
    ['risk control', 'voxel-level gate']
    """
    cal_p, cal_y, test_p, test_y, k = _check_rows(rows)
    alpha = _check_alpha(alpha, k)
    rare = _check_rare(rare_classes, k)
    target = _check_target(occupied_alpha, "occupied_alpha")
    names = _class_names(class_names, k)
    cal_scans, n_cal_scans = _calibration_scans(rows, calibration_offsets, cal_y.shape[0])
    test_scans, frames = _test_scans(rows, test_y.shape[0])
    n_test_scans = int(frames.shape[0])
    notes: list[str] = []

    cal_counts = np.bincount(cal_y, minlength=k)
    present = [c for c in rare if cal_counts[c] > 0]
    for c in rare:
        if cal_counts[c] == 0:
            notes.append(f"{names[c]}: no calibration voxel; neither gate can be calibrated "
                         "on it")
        if not (test_y == c).any():
            notes.append(f"{names[c]}: no test voxel; its per-scan miss rate is 0 on every "
                         "test scan and the scans with the class are none")

    # Each rare class's per-scan gate curves, checked one class at a time: a class whose
    # target this many scans cannot certify is reported, the others keep their gate.
    gate_curves: dict[int, LossCurves] = {}
    refusals: dict[int, tuple[str, float]] = {}
    min_alphas: dict[int, float] = {}
    for c in present:
        rows_c = np.flatnonzero(cal_y == c)
        loss = GateMiss(c, geometric_score=geometric_score, epsilon=epsilon)
        scores = loss.scores(cal_p[rows_c], cal_y[rows_c])
        curves = LossCurves.from_miss_shares(scores, cal_scans[rows_c], n_cal_scans)
        try:
            min_alphas[c] = ConformalRiskControl(alpha=target).fit_curves(curves).min_alpha_
        except ValueError as error:
            n = curves.n_samples  # the adjusted risk at the largest threshold
            refusals[c] = (str(error), (n * float(curves.mean_losses()[-1]) + 1.0) / (n + 1))
            notes.append(f"{names[c]}: risk control refused: {error}")
            continue
        gate_curves[c] = curves

    models: dict[str, HierarchicalConformalClassifier | None] = {"voxel_gate": None,
                                                                 "risk_control": None}
    if present:
        models["voxel_gate"] = _fit(HierarchicalConformalClassifier(
            alpha=alpha, rare_classes=present, occupied_alpha=target,
            geometric_score=geometric_score, epsilon=epsilon), cal_p, cal_y, notes,
            "voxel gate")
    if gate_curves:
        if len(gate_curves) < len(present):
            notes.append("risk control: the gate is fitted on "
                         f"{[names[c] for c in gate_curves]} only (the others were refused)")
        scan_model = HierarchicalConformalClassifier(
            alpha=alpha, rare_classes=sorted(gate_curves), occupied_risk=target,
            geometric_score=geometric_score, epsilon=epsilon)
        scan_model.set_gate_curves(gate_curves)
        models["risk_control"] = _fit(scan_model, cal_p, cal_y, notes, "risk control")

    # Only the rare classes' test rows matter to their miss rates (rows are independent).
    rare_rows = np.flatnonzero(np.isin(test_y, rare))
    flagged = {key: m.predict_occupied(test_p[rare_rows]) for key, m in models.items()
               if m is not None}

    classes: dict[str, dict] = {}
    records: list[pd.DataFrame] = []
    for c in rare:
        in_cal = cal_y == c
        entry: dict[str, Any] = {
            "class_index": c,
            "calibration_voxels": int(cal_counts[c]),
            "test_voxels": int((test_y == c).sum()),
            "calibration_scans_with_class": int(np.unique(cal_scans[in_cal]).size),
            "test_scans_with_class": int(np.unique(test_scans[test_y == c]).size),
        }
        for key in METHODS:
            fitted = models[key]
            if c not in present:
                entry[key] = _empty_method("absent_from_calibration",
                                           f"no calibration voxel of {names[c]}")
                continue
            if key == "risk_control" and c in refusals:
                message, smallest = refusals[c]
                entry[key] = _empty_method("refused", message)
                entry[key]["min_alpha"] = _number(smallest)
                continue
            assert fitted is not None
            voxels, missed, rate = per_scan_miss_rates(
                flagged[key], test_y[rare_rows], test_scans[rare_rows], c, n_test_scans)
            holds = voxels > 0
            entry[key] = {
                "status": "ok", "message": None,
                "threshold": _number(fitted.occupied_thresholds_[c]),
                "model_statement": _gate_statement(fitted, c),
                "fitted_occupied_alpha": _number(fitted.occupied_alpha_[c]),
                "fitted_gate_scan_risk": _number(fitted.gate_scan_risk_[c]),
                "fitted_gate_scan_empirical_risk": _number(fitted.gate_scan_empirical_risk_[c]),
                "min_alpha": _number(min_alphas[c]) if key == "risk_control" else None,
                "pooled_miss_rate": _number(missed.sum() / voxels.sum()) if voxels.sum()
                else None,
                "all_scans": _distribution(rate, target),
                "scans_with_class": _distribution(rate[holds], target),
            }
            records.append(pd.DataFrame({
                "model": model, "class": names[c], "class_index": c, "method": METHODS[key],
                "scan": frames, "scan_position": np.arange(n_test_scans),
                "class_voxels": voxels, "missed_voxels": missed, "miss_rate": rate,
                "above_target": rate > target, "target": target}))
        classes[names[c]] = entry

    columns = ["model", "class", "class_index", "method", "scan", "scan_position",
               "class_voxels", "missed_voxels", "miss_rate", "above_target", "target"]
    table = pd.concat(records, ignore_index=True) if records else pd.DataFrame(columns=columns)
    summary = {
        "model": model, "target": target, "geometric_score": geometric_score,
        "epsilon": float(epsilon), "n_calibration_scans": n_cal_scans,
        "n_test_scans": n_test_scans, "rare_classes": rare, "statements": dict(_STATEMENTS),
        "notes": notes, "classes": classes,
    }
    return Section(summary, table)


def aggregate_risk(summaries: Sequence[dict]) -> dict:
    """Mean ± sample std over split seeds of :func:`risk_section` summaries (one per split).

    Returns ``{"n_splits": int, "model": str, "target": float, "classes": {name: {method:
    {"n_ok": int, "statuses": [str, ...], "mean_miss_rate": {"mean", "std"},
    "share_above_target": {"mean", "std"}, "share_above_target_with_class": {"mean", "std"},
    "pooled_miss_rate": {"mean", "std"}}}}}`` over the splits where the method's status is
    ``"ok"`` (``std`` is ``None`` with fewer than two such splits, every number ``None``
    without any).

    Examples
    --------
    >>> one = {"model": "m", "target": 0.1, "classes": {"p": {"voxel_gate": {
    ...     "status": "ok", "pooled_miss_rate": 0.1,
    ...     "all_scans": {"mean": 0.2, "share_above_target": 0.3},
    ...     "scans_with_class": {"share_above_target": 0.5}}}}}
    >>> two = {"model": "m", "target": 0.1, "classes": {"p": {"voxel_gate": {
    ...     "status": "ok", "pooled_miss_rate": 0.1,
    ...     "all_scans": {"mean": 0.4, "share_above_target": 0.5},
    ...     "scans_with_class": {"share_above_target": 0.7}}}}}
    >>> out = aggregate_risk([one, two])["classes"]["p"]["voxel_gate"]
    >>> round(out["mean_miss_rate"]["mean"], 6), round(out["mean_miss_rate"]["std"], 6)
    (0.3, 0.141421)
    """
    summaries = list(summaries)
    if not summaries:
        raise ValueError("summaries: expected at least one risk_section summary")
    for position, summary in enumerate(summaries[1:], start=1):
        if summary.get("target") != summaries[0].get("target") or set(
                summary.get("classes", {})) != set(summaries[0].get("classes", {})):
            raise ValueError(f"summaries: entry {position} has another target or other classes "
                             "than entry 0")

    def spread(values: list[float]) -> dict:
        if not values:
            return {"mean": None, "std": None}
        array = np.asarray(values, dtype=np.float64)
        return {"mean": float(array.mean()),
                "std": float(array.std(ddof=1)) if array.size > 1 else None}

    def values(parts: list[dict], outer: str, inner: str | None = None) -> list[float]:
        found = [p[outer] if inner is None else p[outer][inner] for p in parts]
        return [float(v) for v in found if v is not None]

    classes: dict[str, dict] = {}
    for name, first in summaries[0]["classes"].items():
        classes[name] = {}
        for key in METHODS:
            if key not in first:
                continue
            parts = [s["classes"][name][key] for s in summaries]
            ok = [p for p in parts if p["status"] == "ok"]
            classes[name][key] = {
                "n_ok": len(ok), "statuses": [p["status"] for p in parts],
                "mean_miss_rate": spread(values(ok, "all_scans", "mean")),
                "share_above_target": spread(values(ok, "all_scans", "share_above_target")),
                "share_above_target_with_class": spread(
                    values(ok, "scans_with_class", "share_above_target")),
                "pooled_miss_rate": spread(values(ok, "pooled_miss_rate")),
            }
    return {"n_splits": len(summaries), "model": summaries[0].get("model"),
            "target": summaries[0].get("target"), "classes": classes}


def plot_risk_per_scan(table: pd.DataFrame, path: Path | str, *, title: str | None = None
                       ) -> Path:
    """One panel per rare class: the empirical CDF over the test scans that hold the class of
    the gate's per-scan miss rate, for the voxel-level gate and for risk control, the target
    as a vertical line; the legend gives each method's mean over ALL test scans (the quantity
    risk control bounds, scans without the class at 0) and the share of scans above target.

    ``table`` is :func:`risk_section`'s for one model (or several of its split seeds
    concatenated: their scans are pooled). The figure is titled with ``title`` (default: the
    table's model). Returns ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    needed = {"class", "method", "miss_rate", "class_voxels", "target", "model"}
    missing = needed - set(table.columns)
    if missing:
        raise ValueError(f"table: missing columns {sorted(missing)} (expected risk_section's)")
    models = list(dict.fromkeys(table["model"].astype(str)))
    if len(models) > 1:
        raise ValueError(f"table: rows of several models {models}; draw one model per figure")
    classes = list(dict.fromkeys(table["class"]))
    n = max(len(classes), 1)
    figure, axes = plt.subplots(1, n, figsize=(5.6 * n, 4.8), squeeze=False)
    colors = {"voxel-level gate": "#d55e00", "risk control": "#0072b2"}
    for axis, name in zip(axes[0], classes, strict=False):
        part = table[table["class"] == name]
        target = float(part["target"].iloc[0])
        for method, color in colors.items():
            rows = part[part["method"] == method]
            if rows.empty:
                continue
            holding = np.sort(rows.loc[rows["class_voxels"] > 0, "miss_rate"].to_numpy())
            if holding.size == 0:
                continue
            ecdf = np.arange(1, holding.size + 1) / holding.size
            mean_all = float(rows["miss_rate"].mean())
            above = float((rows["miss_rate"] > target).mean())
            axis.step(np.r_[0.0, holding], np.r_[0.0, ecdf], where="post", color=color,
                      linewidth=2,
                      label=f"{method}: mean {mean_all:.3f} and {100 * above:.0f}% of "
                            f"scans above $\\alpha_o$, over all {len(rows)} test scans")
        axis.axvline(target, color="black", linestyle="--", linewidth=1.2,
                     label=f"target $\\alpha_o$ = {target:g}")
        n_scans = int(part.loc[part["method"] == part["method"].iloc[0], "class_voxels"]
                      .gt(0).sum())
        axis.set_title(f"{name} ({n_scans} test scans with the class)")
        axis.set_xlabel("gate miss rate of the scan (share of its voxels not flagged)")
        axis.set_ylabel("ECDF: share of the test scans with the class")
        axis.set_xlim(-0.02, 1.02)
        axis.set_ylim(0, 1.02)
        axis.grid(alpha=0.3)
        axis.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=8, frameon=False)
    if not classes:
        axes[0][0].text(0.5, 0.5, "no rare class was calibrated", ha="center", va="center")
        axes[0][0].set_axis_off()
    figure.suptitle(title if title is not None else
                    f"Per-scan gate miss rate of the rare classes, model {', '.join(models)}")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return path


# -- the label-tree section ------------------------------------------------------------------
def _default_tree() -> LabelTree:
    from hcp.occ.datasets import semantickitti

    return semantickitti.label_tree()


def _node_name(index: int, tree: LabelTree, names: Sequence[str]) -> str:
    if index == NO_NODE:
        return "(empty set)"
    if index < tree.n_classes:
        return names[index]
    return str(tree.node_id(index))


def _answers(nodes: np.ndarray, tree: LabelTree, background: np.ndarray,
             names: Sequence[str]) -> dict:
    """Where the deepest sure node lands: background leaf, occupied leaf, a coarse internal
    node, the root, or no node (an empty set)."""
    k = tree.n_classes
    n = int(nodes.shape[0])
    if n == 0:
        return {"n_rows": 0, "background_leaf": None, "occupied_leaf": None, "internal": None,
                "root": None, "empty_set": None, "by_node": {}}
    leaf = (nodes >= 0) & (nodes < k)
    background_leaf = leaf & background[np.clip(nodes, 0, k - 1)]
    root = nodes == tree.node_index(tree.root)
    values, counts = np.unique(nodes, return_counts=True)
    return {
        "n_rows": n,
        "background_leaf": float(background_leaf.mean()),
        "occupied_leaf": float((leaf & ~background_leaf).mean()),
        "internal": float(((nodes >= k) & ~root).mean()),
        "root": float(root.mean()),
        "empty_set": float((nodes == NO_NODE).mean()),
        "by_node": {_node_name(int(v), tree, names): float(c / n)
                    for v, c in zip(values.tolist(), counts.tolist(), strict=True)},
    }


def _node_targets(tree: LabelTree, alpha: np.ndarray, labels: np.ndarray,
                  background: np.ndarray) -> np.ndarray:
    """Per internal node, the coverage its leaves' targets imply: the support-weighted mean of
    ``1 - α_y`` over its leaves (a row is covered at the node when its class is kept, so the
    node inherits at least this); NaN for a node holding a background leaf (no target) or no
    test row."""
    k = tree.n_classes
    support = np.bincount(labels, minlength=k).astype(np.float64)
    membership = tree.membership
    weights = membership * support[None, :]
    targets = np.where(background, 0.0, 1.0 - np.nan_to_num(alpha, nan=0.0))
    totals = weights.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        implied = (weights @ targets) / totals
    holds_background = (membership & background[None, :]).any(axis=1)
    return np.where(holds_background | (totals == 0), np.nan, implied)


def tree_section(rows: Any, alpha: Any, rare_classes: Sequence[int], *,
                 tree: LabelTree | None = None, occupied_alpha: float = 0.1,
                 epsilon: float = 1e-3, class_names: Sequence[str] | None = None,
                 model: str = "base", geometric_score: str = "kl") -> Section:
    """HCP with a label tree against two-level HCP: node coverage, leaf coverage, and where
    the deepest sure node of a set lands.

    Both HCP models are fitted at ``alpha`` with the rare classes present in calibration at
    ``occupied_alpha`` (the direct rule). The tree model gates ``occupied`` and every node
    below it with a rare leaf (SemanticKITTI: ``human``); a class is kept only where every
    gate on its path passes, and each leaf keeps its class-conditional guarantee. If the
    estimator refuses the tree, the section says so (``status``) and reports the two-level
    model alone. The deepest sure node of a row is :func:`hcp.tree.deepest_nodes` of its set
    (what ``predict_node`` returns): a class for a one-class set, an internal node for a larger
    one, the root when the set spans ``empty`` and ``occupied``, and -1 (``empty_set``) for an
    empty set: a voxel the gate flagged whose classes all failed their thresholds.

    Parameters
    ----------
    rows : hcp.demo.evaluation.VoxelRows
    alpha : (K,) float
        Per-class target error rates.
    rare_classes : sequence of int
    tree : LabelTree, optional
        Default: SemanticKITTI's taxonomy (:func:`hcp.occ.datasets.semantickitti.label_tree`).
    occupied_alpha, epsilon, geometric_score
        HCP's gate, as in Table 2.
    class_names, model
        As for :func:`risk_section`.

    Returns
    -------
    Section
        ``summary`` (``summary["tree"][family]`` of the demo)::

            {"model": str, "status": "ok" | "refused", "message": str | None,
             "tree": {"internal_nodes": [str, ...], "depth": int, "spec": dict},
             "gated_nodes": [str, ...],             # the tree model's gates below the root
             "rare_classes": [int, ...], "occupied_alpha": float, "epsilon": float,
             "notes": [str, ...],
             "methods": {"HCP tree" | "HCP": {       # "HCP tree" absent when refused
                 "AvgSize": float, "CovGap": float,
                 "answers": ANSWERS, "rare_answers": {class name: ANSWERS}}},
             "avgsize_change": float | None,        # tree minus two-level
             "identical_sets_share": float | None,  # test rows with the same set
             "nodes": {node: {"depth", "n_leaves", "support", "coverage", "target_coverage",
                              "n_predicted", "precision", "two_level_coverage",
                              "two_level_n_predicted", "two_level_precision"}},
             "leaves": {class name: {"support", "coverage", "target_coverage",
                                     "two_level_coverage"}}}

            ANSWERS = {"n_rows": int, "background_leaf", "occupied_leaf", "internal", "root",
                       "empty_set": share of rows (float | None),
                       "by_node": {node or class name or "(empty set)": share}}

        ``target_coverage`` of a node is the support-weighted mean of its leaves' targets
        (``None`` for nodes holding the empty class, which has no target). ``table``
        (``tree_node_coverage.csv``): one row per (method, node) over internal nodes and
        leaves, columns ``model, method, kind, node, depth, n_leaves, support, coverage,
        target_coverage, n_predicted, precision``.

    Examples
    --------
    >>> from hcp.demo.evaluation import VoxelRows
    >>> rng = np.random.default_rng(0)
    >>> y = rng.choice(20, size=4000, p=np.r_[0.62, np.full(19, 0.02)])
    >>> P = rng.dirichlet(np.ones(20), size=4000) * 0.3
    >>> P[np.arange(4000), y] += 0.7
    >>> index, visible = np.zeros(2000, dtype=np.int64), np.ones(2000, dtype=bool)
    >>> rows = VoxelRows(P[:2000], y[:2000], index, visible, P[2000:], y[2000:], index,
    ...                  visible, test_frames=np.arange(4), test_offsets=np.arange(0, 2001, 500))
    >>> section = tree_section(rows, np.full(20, 0.1), [6, 7])
    >>> section.summary["gated_nodes"]
    ['occupied', 'human']
    >>> float(section.summary["nodes"]["human"]["support"]) > 0
    True
    """
    cal_p, cal_y, test_p, test_y, k = _check_rows(rows)
    alpha = _check_alpha(alpha, k)
    rare = _check_rare(rare_classes, k)
    target = _check_target(occupied_alpha, "occupied_alpha")
    names = _class_names(class_names, k)
    tree = _default_tree() if tree is None else tree
    if not isinstance(tree, LabelTree):
        raise TypeError(f"tree: expected a LabelTree, got {type(tree).__name__}")
    if tree.n_classes != k:
        raise ValueError(f"tree: has {tree.n_classes} classes, the rows {k}")
    notes: list[str] = []
    cal_counts = np.bincount(cal_y, minlength=k)
    present = [c for c in rare if cal_counts[c] > 0]
    for c in rare:
        if cal_counts[c] == 0:
            notes.append(f"{names[c]}: no calibration voxel; not a rare class of the gates")
    background = np.zeros(k, dtype=bool)
    background[0] = True
    base = {"model": model, "tree": {"internal_nodes": list(tree.internal_nodes),
                                     "depth": int(tree.depth), "spec": tree.to_dict()},
            "rare_classes": present, "occupied_alpha": target, "epsilon": float(epsilon),
            "notes": notes}
    columns = ["model", "method", "kind", "node", "depth", "n_leaves", "support", "coverage",
               "target_coverage", "n_predicted", "precision"]
    if not present:
        return Section({**base, "status": "refused", "gated_nodes": [],
                        "message": "no rare class has a calibration voxel: HCP cannot be "
                                   "calibrated",
                        "methods": {}, "avgsize_change": None, "identical_sets_share": None,
                        "nodes": {}, "leaves": {}}, pd.DataFrame(columns=columns))

    def hcp(with_tree: LabelTree | None) -> HierarchicalConformalClassifier:
        return HierarchicalConformalClassifier(
            alpha=alpha, rare_classes=present, occupied_alpha=target,
            geometric_score=geometric_score, epsilon=epsilon, tree=with_tree)

    two_level = _fit(hcp(None), cal_p, cal_y, notes, "HCP")
    status = "ok"
    tree_model: HierarchicalConformalClassifier | None = None
    message: str | None = None
    try:
        tree_model = _fit(hcp(tree), cal_p, cal_y, notes, "HCP tree")
    except ValueError as error:
        status, message = "refused", f"HCP with the tree was refused: {error}"
        notes.append(message)

    sets = {"HCP": two_level.predict_set(test_p)}
    if tree_model is not None:
        sets["HCP tree"] = tree_model.predict_set(test_p)
    methods: dict[str, dict] = {}
    tables: dict[str, pd.DataFrame] = {}
    coverages: dict[str, np.ndarray] = {}
    nodes_of: dict[str, np.ndarray] = {}
    for method in ("HCP tree", "HCP"):
        if method not in sets:
            continue
        nodes = deepest_nodes(sets[method], tree)
        nodes_of[method] = nodes
        methods[method] = {
            "AvgSize": float(average_set_size(sets[method])),
            "CovGap": _number(coverage_gap(sets[method], test_y, alpha)),
            "answers": _answers(nodes, tree, background, names),
            "rare_answers": {names[c]: _answers(nodes[test_y == c], tree, background, names)
                             for c in rare},
        }
        tables[method] = node_coverage(sets[method], test_y, tree)
        coverages[method] = class_coverage(sets[method], test_y)

    main = "HCP tree" if "HCP tree" in sets else "HCP"
    node_targets = _node_targets(tree, alpha, test_y, background)
    nodes_summary = {}
    for j, node in enumerate(tree.internal_nodes):
        row = tables[main].loc[node]
        entry = {"depth": int(row["depth"]), "n_leaves": int(row["n_leaves"]),
                 "support": int(row["support"]), "coverage": _number(row["coverage"]),
                 "target_coverage": _number(node_targets[j]),
                 "n_predicted": int(row["n_predicted"]), "precision": _number(row["precision"])}
        if main != "HCP":
            other = tables["HCP"].loc[node]
            entry.update(two_level_coverage=_number(other["coverage"]),
                         two_level_n_predicted=int(other["n_predicted"]),
                         two_level_precision=_number(other["precision"]))
        nodes_summary[node] = entry
    support = np.bincount(test_y, minlength=k)
    leaves_summary = {}
    for c in range(k):
        if background[c]:
            continue
        entry = {"support": int(support[c]), "coverage": _number(coverages[main][c]),
                 "target_coverage": _number(1.0 - alpha[c])}
        if main != "HCP":
            entry["two_level_coverage"] = _number(coverages["HCP"][c])
        leaves_summary[names[c]] = entry

    records = []
    for method, table in tables.items():
        nodes = nodes_of[method]
        frame = table.reset_index()
        frame.insert(0, "kind", "internal")
        frame["target_coverage"] = node_targets
        predicted = np.bincount(nodes[nodes >= 0], minlength=tree.n_nodes)[:k]
        right = np.bincount(nodes[(nodes >= 0) & (nodes < k) & (nodes == test_y)],
                            minlength=k)[:k]
        with np.errstate(invalid="ignore", divide="ignore"):
            leaf_frame = pd.DataFrame({
                "kind": "leaf", "node": names, "depth": tree.node_depths[:k], "n_leaves": 1,
                "support": support, "coverage": coverages[method],
                "target_coverage": np.where(background, np.nan, 1.0 - alpha),
                "n_predicted": predicted,
                "precision": np.where(predicted > 0, right / np.maximum(predicted, 1), np.nan)})
        part = pd.concat([frame, leaf_frame], ignore_index=True)
        part.insert(0, "method", method)
        part.insert(0, "model", model)
        records.append(part[columns])
    both = "HCP tree" in sets
    summary = {
        **base, "status": status, "message": message,
        "gated_nodes": _gated_names(tree_model) if tree_model is not None else [],
        "methods": methods,
        "avgsize_change": (methods["HCP tree"]["AvgSize"] - methods["HCP"]["AvgSize"])
        if both else None,
        "identical_sets_share": float((sets["HCP tree"] == sets["HCP"]).all(axis=1).mean())
        if both else None,
        "nodes": nodes_summary, "leaves": leaves_summary,
    }
    return Section(summary, pd.concat(records, ignore_index=True))


def _gated_names(model: HierarchicalConformalClassifier) -> list[str]:
    """The tree model's gated nodes: ``occupied`` (the top gate) and those below it."""
    tree = model.tree_
    top = [node for node in tree.children(tree.root)
           if not (isinstance(node, int) and model.background_[node])
           and not (isinstance(node, str) and model.background_[tree.leaves(node)].all())]
    return [str(node) for node in top] + [tree.internal_nodes[j] for j in model.gated_nodes_]
