"""``hcp evaluate``: stream labelled scans and report CovGap, AvgSize, per-class coverage,
HCP's occupied recall, and the SSC metrics of the argmax predictions; with ``--headroom`` (HCP
calibrations), also the gate headroom of :func:`hcp.tradeoff.gate_headroom`."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import hcp
from hcp.cli._errors import CommandError
from hcp.cli._io import (
    from_json_floats,
    json_value,
    load_calibration,
    output_file,
    resolve_format,
    resolve_logits,
    sidecar_path,
    write_atomic,
)
from hcp.cli._options import add_data_options
from hcp.cli._scans import PairLoader, class_names, input_files, paired_scans, rows_of

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["CoverageCounts", "add_parser", "run"]

EXAMPLES = """\
examples:
  hcp evaluate --calibration calib/hcp.json --probs outputs/08 --labels sequences/08/voxels \\
      --csv report/hcp.csv --json report/hcp.json
"""


def add_parser(commands: Any, common: argparse.ArgumentParser) -> None:
    """Register ``evaluate`` on the ``hcp`` subparsers."""
    evaluate = commands.add_parser(
        "evaluate", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXAMPLES, help="coverage, set size and SSC metrics on labelled scans",
        description="Stream labelled scans and report CovGap, AvgSize, per-class coverage, "
                    "occupied recall (HCP) and SSC IoU / mIoU.",
    )
    evaluate.add_argument("--calibration", required=True, metavar="FILE",
                          help="calibration JSON from 'hcp calibrate'")
    add_data_options(evaluate, labels=True, format_required=False)
    evaluate.add_argument("--empty-class", type=int, metavar="N",
                          help="index of the empty class (default: from the calibration)")
    evaluate.add_argument("--csv", metavar="FILE", help="write the per-class table as CSV")
    evaluate.add_argument("--json", metavar="FILE", help="write summary and table as JSON")
    evaluate.add_argument("--headroom", action="store_true",
                          help="HCP calibrations: also print the gate headroom per occupied "
                               "alpha (how much of CCCP's set mass lies outside the gate, the "
                               "most HCP can save); holds every scored voxel in memory")
    evaluate.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run ``hcp evaluate``; returns the exit status."""
    import pandas as pd  # here, not at the top: `hcp --help` must not pay for pandas
    from tqdm.auto import tqdm

    from hcp.occ import SSCMetrics

    model, config = load_calibration(args.calibration)
    args.format = resolve_format(args, config)
    logits = resolve_logits(args, config)
    pairs, data_format = paired_scans(args)
    csv_path, json_path = _report_paths(args, input_files(pairs))
    n_classes = int(model.n_classes_)
    empty_class = _empty_class(args, config, model, data_format.empty_class)
    if not 0 <= empty_class < n_classes:
        raise CommandError(f"--empty-class: {empty_class} is outside 0..{n_classes - 1}")
    targets = _target_alpha(model, config, empty_class)
    is_hcp = isinstance(model, hcp.HierarchicalConformalClassifier)
    if args.headroom and not is_hcp:
        raise CommandError("--headroom: needs an HCP calibration (its rare classes and gate)")
    kept: list = []  # --headroom: the scored rows and labels of every scan

    # One pass: each scan's sets, added to running counts.
    counts = CoverageCounts(n_classes, empty_class)
    ssc = SSCMetrics(n_classes, empty_class=empty_class)
    geometry = np.zeros(4, dtype=np.int64)  # HCP occupied-vs-empty TP, FP, FN, TN
    load = PairLoader(data_format, logits, n_classes, f"the calibration {args.calibration}")
    for item in tqdm(pairs, desc="evaluating", unit="scan", disable=args.quiet):
        scan_id = item[0]
        probs, labels = load(item)
        rows = rows_of(scan_id, probs, labels)
        try:
            sets = model.predict_set(rows.rows)
            occupied = model.predict_occupied(rows.rows) if is_hcp else None
        except (ValueError, TypeError) as error:
            raise type(error)(f"scan {scan_id} ({item[1]}): {error}") from None
        counts.update(sets, rows.labels, occupied)
        if args.headroom:
            kept.append((np.array(rows.rows), np.array(rows.labels)))
        ssc.update(np.argmax(rows.rows, axis=1), rows.labels)
        if occupied is not None:
            truly = rows.labels != empty_class
            geometry += [np.count_nonzero(occupied & truly),
                         np.count_nonzero(occupied & ~truly),
                         np.count_nonzero(~occupied & truly),
                         np.count_nonzero(~occupied & ~truly)]

    # The per-class table and the summary.
    ssc_result = ssc.compute()
    class_cov = counts.class_coverage()
    target_cov = 1.0 - targets
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_size = np.where(counts.support > 0,
                             counts.size_by_class / counts.support.astype(np.float64), np.nan)
    table = pd.DataFrame({
        "class": np.arange(n_classes), "name": class_names(args.format, n_classes),
        "support": counts.support, "target_coverage": target_cov, "coverage": class_cov,
        "gap": np.abs(class_cov - target_cov), "mean_set_size": mean_size,
    })
    if is_hcp:
        # Of the empty class's voxels, "called occupied" is a false-positive rate, not a
        # recall: its row shows "-" here and the rate is in the HCP summary line.
        recall = counts.occupied_recall()
        recall[empty_class] = np.nan
        table["occupied_recall"] = recall
    table["iou"] = ssc_result["class_iou"]
    table["precision"] = ssc_result["class_precision"]
    table["recall"] = ssc_result["class_recall"]
    summary: dict[str, Any] = {
        "method": type(model).__name__, "n_scans": len(pairs), "n_voxels": counts.n_rows,
        "empty_class": empty_class,
        "coverage_gap": counts.coverage_gap(targets),
        "average_set_size": counts.average_set_size(), "coverage": counts.coverage(),
        "ssc": {key: ssc_result[key] for key in ("iou", "precision", "recall", "miou")},
    }
    if is_hcp:
        summary["hcp_geometry"] = _geometry(*(int(v) for v in geometry))
    headroom = _headroom(model, kept) if args.headroom else None
    if headroom is not None:
        summary["gate_headroom"] = {
            "table": {column: json_value(np.asarray(headroom[column]))
                      for column in headroom.columns},
            "rare_vs_empty_auc": {str(c): value for c, value in
                                  headroom.attrs["rare_vs_empty_auc"].items()},
            "cccp_average_set_size": headroom.attrs["cccp_average_set_size"],
            "unattainable_classes": {str(c): value for c, value in
                                     headroom.attrs["unattainable_classes"].items()},
            "cccp_mass_unattainable": headroom.attrs["cccp_mass_unattainable"],
        }

    # Report.
    if not args.quiet:
        _print_evaluation(summary, table)
        if headroom is not None:
            _print_headroom(headroom)
    if csv_path is not None:
        write_atomic(csv_path, table.to_csv(index=False).encode())
    if json_path is not None:
        payload = {"summary": json_value(summary),
                   "classes": {column: json_value(np.asarray(table[column]))
                               if table[column].dtype.kind == "f" else table[column].tolist()
                               for column in table.columns},
                   "config": config}
        write_atomic(json_path, (json.dumps(payload, indent=2, allow_nan=False) + "\n").encode())
    return 0


def _report_paths(args: argparse.Namespace, scan_files: list[tuple[str, Path]]
                  ) -> tuple[Path | None, Path | None]:
    """``--csv`` and ``--json`` checked before any scan is read: neither may be an input (the
    calibration, its sidecar, a scan) nor the other report."""
    inputs = [("the calibration", Path(args.calibration)),
              ("the calibration's sidecar", sidecar_path(args.calibration)),
              ("the calibration's sidecar", sidecar_path(os.path.realpath(args.calibration))),
              *scan_files]
    csv_path = None if not args.csv else output_file(args.csv, "--csv", inputs)
    if args.json:
        others = inputs if csv_path is None else [*inputs, ("the --csv report", csv_path)]
        return csv_path, output_file(args.json, "--json", others)
    return csv_path, None


def _empty_class(args: argparse.Namespace, config: dict | None, model: Any,
                 format_default: int) -> int:
    """``--empty-class``, else the sidecar's, else HCP's background, else the format's."""
    if args.empty_class is not None:
        return args.empty_class
    if config is not None and "empty_class" in config:
        return int(config["empty_class"])
    if isinstance(model, hcp.HierarchicalConformalClassifier):
        return int(np.flatnonzero(model.background_)[0])
    return format_default


def _target_alpha(model: Any, config: dict | None, empty_class: int) -> np.ndarray:
    """Per-class target error rates of the evaluation (NaN for the empty class)."""
    if config is not None and "target_alpha" in config:
        targets = from_json_floats(config["target_alpha"])
    elif isinstance(model, hcp.SplitConformalClassifier):
        targets = np.full(model.n_classes_, float(model.alpha))
    else:
        targets = np.asarray(model.alpha_, dtype=np.float64).copy()
    if targets.shape != (model.n_classes_,):
        raise CommandError(
            f"target alpha: expected {model.n_classes_} entries, got {targets.shape[0]}"
        )
    targets[empty_class] = np.nan
    return targets


class CoverageCounts:
    """Running counts behind CovGap, AvgSize, class coverage and occupied recall.

    Sums over scans, so the results equal :mod:`hcp.metrics` on all rows concatenated.

    Examples
    --------
    >>> counts = CoverageCounts(3, empty_class=0)
    >>> sets = np.array([[True, False, False], [False, True, True]])
    >>> counts.update(sets, np.array([0, 2]))
    >>> counts.average_set_size(), counts.class_coverage().tolist()
    (1.0, [1.0, nan, 1.0])
    """

    def __init__(self, n_classes: int, empty_class: int):
        self.n_classes, self.empty_class = n_classes, empty_class
        self.occupied_columns = np.arange(n_classes) != empty_class
        self.support = np.zeros(n_classes, dtype=np.int64)
        self.hits = np.zeros(n_classes, dtype=np.int64)
        self.size_by_class = np.zeros(n_classes, dtype=np.int64)
        self.occupied_hits = np.zeros(n_classes, dtype=np.int64)
        self.n_rows = 0

    def update(self, sets: np.ndarray, labels: np.ndarray,
               occupied: np.ndarray | None = None) -> None:
        """Add one scan's ``(n, K)`` sets, ``(n,)`` labels and, for HCP, occupied mask."""
        k = self.n_classes
        covered = sets[np.arange(labels.shape[0]), labels]
        sizes = sets[:, self.occupied_columns].sum(axis=1, dtype=np.int64)
        self.support += np.bincount(labels, minlength=k)
        self.hits += np.bincount(labels[covered], minlength=k)
        self.size_by_class += np.bincount(labels, weights=sizes, minlength=k).astype(np.int64)
        if occupied is not None:
            self.occupied_hits += np.bincount(labels[occupied], minlength=k)
        self.n_rows += int(labels.shape[0])

    def _per_class(self, hits: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.support > 0, hits / self.support.astype(np.float64), np.nan)

    def class_coverage(self) -> np.ndarray:
        """``c_y`` (NaN for classes without rows)."""
        return self._per_class(self.hits.astype(np.float64))

    def occupied_recall(self) -> np.ndarray:
        """Fraction of rows labelled y predicted occupied (NaN without rows)."""
        return self._per_class(self.occupied_hits.astype(np.float64))

    def coverage_gap(self, target_alpha: np.ndarray) -> float:
        """Mean over the occupied classes present of ``|c_y - (1 - α_y)|``."""
        per_class = self.class_coverage()
        keep = self.occupied_columns & ~np.isnan(per_class)
        if not keep.any():
            return float("nan")
        return float(np.mean(np.abs(per_class[keep] - (1.0 - target_alpha[keep]))))

    def average_set_size(self) -> float:
        """Mean over all rows of the set size without the empty class."""
        if self.n_rows == 0:
            return float("nan")
        return float(self.size_by_class.sum() / self.n_rows)

    def coverage(self) -> float:
        """Marginal coverage."""
        return float(self.hits.sum() / self.n_rows) if self.n_rows else float("nan")


def _geometry(tp: int, fp: int, fn: int, tn: int) -> dict[str, float]:
    """HCP's occupied-vs-empty decision against the labels (positive = occupied)."""

    def ratio(a: int, b: int) -> float:
        return a / b if b > 0 else 0.0

    return {"iou": ratio(tp, tp + fp + fn), "precision": ratio(tp, tp + fp),
            "recall": ratio(tp, tp + fn), "false_positive_rate": ratio(fp, fp + tn),
            "tp": tp, "fp": fp, "fn": fn, "tn": tn}


def _headroom(model: Any, kept: list) -> pd.DataFrame:
    """:func:`hcp.tradeoff.gate_headroom` on every scored row, with the model's gate setup."""
    from hcp.tradeoff import gate_headroom

    if not kept:
        raise CommandError("--headroom: no voxels were scored")
    rows = np.concatenate([part[0] for part in kept])
    labels = np.concatenate([part[1] for part in kept])
    return gate_headroom(rows, labels, rare_classes=model.rare_classes_, alpha=model.alpha_,
                         empty_class=np.flatnonzero(model.background_).tolist(),
                         geometric_score=model.geometric_score, epsilon=model.epsilon)


def _print_headroom(table: pd.DataFrame) -> None:
    print(f"gate headroom (CCCP AvgSize {table.attrs['cccp_average_set_size']:.4f} on these "
          "voxels; HCP can save at most the CCCP set mass outside its gate):")
    print(table.to_string(index=False, float_format=lambda value: f"{value:.4f}"))
    aucs = ", ".join(f"class {c}: geometric {v['geometric']:.4f}, p_y {v['probability']:.4f}"
                     for c, v in table.attrs["rare_vs_empty_auc"].items())
    print(f"rare-vs-empty AUC: {aucs}")
    unattainable = table.attrs["unattainable_classes"]
    if unattainable:
        names = ", ".join(f"class {c} ({v['rows']} rows, needs {v['rows_needed']})"
                          for c, v in unattainable.items())
        print(f"unattainable targets (in every CCCP set): {names}; they fill "
              f"{table.attrs['cccp_mass_unattainable']:.4f} of CCCP's set mass, which "
              "rule='paper' with unattainable='keep' would confine to the gate (no guarantee "
              "for them) and the default direct rule keeps")


def _print_evaluation(summary: dict, table: pd.DataFrame) -> None:
    ssc = summary["ssc"]
    lines = [
        f"{summary['method']}: {summary['n_scans']} scan(s), {summary['n_voxels']} voxels "
        f"scored (empty class {summary['empty_class']})",
        f"CovGap {summary['coverage_gap']:.4f}   AvgSize {summary['average_set_size']:.4f}   "
        f"coverage {summary['coverage']:.4f}",
        f"SSC (argmax): IoU {ssc['iou']:.4f}  precision {ssc['precision']:.4f}  "
        f"recall {ssc['recall']:.4f}  mIoU {ssc['miou']:.4f}",
    ]
    if "hcp_geometry" in summary:
        geo = summary["hcp_geometry"]
        lines.append(f"HCP occupied vs empty: IoU {geo['iou']:.4f}  precision "
                     f"{geo['precision']:.4f}  recall {geo['recall']:.4f}  false-positive "
                     f"rate {geo['false_positive_rate']:.4f} (empty voxels called occupied)")
    print("\n".join(lines))
    print(table.to_string(index=False, float_format=lambda value: f"{value:.4f}", na_rep="-"))
