"""The demo's per-scan and label-tree sections: what a guarantee says about one scan, and what
a set says at a coarse node of SemanticKITTI's taxonomy.

Two sections, each a function of one model's :class:`hcp.demo.evaluation.VoxelRows`:

* :func:`risk_section` — the distribution over test scans of the geometric gate's per-scan
  miss rate of each rare class, under HCP's voxel-level gate (``occupied_alpha``: the pooled
  occupied recall is at least ``1 - α_o``, nothing per scan) and under conformal risk control
  (``occupied_risk``: the expected share of a scan's class voxels the gate misses is at most
  ``α_o``, over exchangeable scans). :func:`aggregate_risk` pools it over split seeds and
  :func:`plot_risk_per_scan` draws it.
* :func:`hcp.demo.label_tree.tree_section` — HCP with SemanticKITTI's label tree (a gate at
  every node with a rare class under it), node-level coverage
  (:func:`hcp.metrics.node_coverage`), leaf coverage against the targets, and how often the
  deepest sure node (``predict_node``) is a leaf, a coarse node or the root, beside the
  two-level HCP's sets.

Both return a :class:`Section`: a JSON-ready ``summary`` dict (no NaN: undefined numbers are
``None``) and a tidy ``table``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hcp import ConformalRiskControl, HierarchicalConformalClassifier
from hcp.demo._sections import (
    Section,
    _calibration_scans,
    _check_alpha,
    _check_rare,
    _check_rows,
    _check_target,
    _class_names,
    _fit,
    _number,
    _test_scans,
    per_scan_miss_rates,
    scan_index,
)
from hcp.occ.risk import GateMiss
from hcp.risk import LossCurves

__all__ = ["Section", "METHODS", "scan_index", "per_scan_miss_rates", "risk_section",
           "aggregate_risk", "plot_risk_per_scan"]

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
    >>> blocks = np.arange(0, 601, 30)  # 20 scans of 30 voxels on each side
    >>> rows = VoxelRows(P[:600], y[:600], index, visible, P[600:], y[600:], index, visible,
    ...                  test_frames=np.arange(20), test_offsets=blocks,
    ...                  calibration_frames=np.arange(20), calibration_offsets=blocks)
    >>> section = risk_section(rows, np.full(3, 0.2), [2], 0.1, class_names=["e", "a", "b"])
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
