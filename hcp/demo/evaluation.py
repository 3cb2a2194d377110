"""The demo's measurements: SSC metrics, SCP / CCCP / HCP on voxel rows, the two sweeps."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from hcp import (
    ClassConditionalConformalClassifier,
    HierarchicalConformalClassifier,
    SplitConformalClassifier,
)
from hcp.alpha import marginal_alpha, scaled_error_alpha
from hcp.metrics import average_set_size, coverage_gap, report
from hcp.occ.synthetic import CLASS_NAMES
from hcp.tradeoff import geometric_tradeoff, geometry_scores

__all__ = [
    "VoxelRows",
    "split_scenes",
    "ssc_row",
    "MethodResult",
    "conformal_methods",
    "scale_sweep",
    "voxel_split_rows",
    "tradeoff_table",
    "no_cp_geometry",
]

N_CLASSES = len(CLASS_NAMES)


@dataclass
class VoxelRows:
    """Calibration and test rows of one model: probabilities and labels of the seen voxels.

    ``test_frames[i]`` is the validation frame of test row block ``i``; ``test_offsets`` has
    one more entry than ``test_frames`` (rows of block i are ``offsets[i]:offsets[i+1]``).
    """

    calibration_probabilities: np.ndarray
    calibration_labels: np.ndarray
    test_probabilities: np.ndarray
    test_labels: np.ndarray
    test_frames: np.ndarray
    test_offsets: np.ndarray


def split_scenes(n_scenes: int, calibration_fraction: float, seed: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Random scene split: ``round(fraction × n)`` calibration scenes, the rest test (sorted).

    Examples
    --------
    >>> cal, test = split_scenes(10, 0.3, seed=0)
    >>> len(cal), len(test), sorted(cal.tolist() + test.tolist()) == list(range(10))
    (3, 7, True)
    """
    n_cal = int(round(calibration_fraction * n_scenes))
    if not 0 < n_cal < n_scenes:
        raise ValueError(
            f"calibration_fraction: {calibration_fraction} of {n_scenes} scenes leaves no "
            "calibration or no test scene"
        )
    order = np.random.default_rng([int(seed), 0xCA1]).permutation(n_scenes)
    return np.sort(order[:n_cal]), np.sort(order[n_cal:])


def ssc_row(name: str, result: dict, pgc: bool, pss: bool) -> dict:
    """One row of Table 1: geometry IoU / precision / recall, mIoU and per-class IoU (in %)."""
    row = {"model": name, "PGC": pgc, "PSS": pss, "IoU": 100 * result["iou"],
           "Precision": 100 * result["precision"], "Recall": 100 * result["recall"],
           "mIoU": 100 * result["miou"]}
    for index in range(1, N_CLASSES):
        row[CLASS_NAMES[index]] = 100 * float(result["class_iou"][index])
    return row


@dataclass
class MethodResult:
    """CovGap, AvgSize and the per-class coverage table of one CP method on the test rows."""

    name: str
    model: str
    covgap: float
    avgsize: float
    table: pd.DataFrame
    estimator: object
    sets: np.ndarray | None = None


def _rare_present(labels: np.ndarray, rare_classes: Sequence[int]) -> list[int]:
    counts = np.bincount(labels, minlength=N_CLASSES)
    return [int(c) for c in rare_classes if counts[c] > 0]


def _hcp(alpha: np.ndarray, rare: list[int], rule: str, score: str, epsilon: float
         ) -> HierarchicalConformalClassifier:
    return HierarchicalConformalClassifier(alpha=alpha, rare_classes=rare, occupied_alpha=rule,
                                           geometric_score=score, epsilon=epsilon)


def _fit_quietly(estimator, probabilities, labels, caught: list[str]):
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always", UserWarning)
        estimator.fit(probabilities, labels)
    caught.extend(str(r.message) for r in records)
    return estimator


def conformal_methods(rows: VoxelRows, alpha: np.ndarray, rare_classes: Sequence[int],
                      rule: str, epsilon: float, model: str, keep_sets: bool = False,
                      methods: Sequence[str] = ("SCP", "CCCP", "HCP"),
                      hcp_name: str = "HCP") -> tuple[list[MethodResult], dict]:
    """Calibrate SCP, CCCP and HCP at per-class targets ``alpha`` and score them on the test.

    SCP gets the single ``marginal_alpha`` of the targets over the calibration rows of the
    occupied classes; CCCP gets ``alpha`` per class (the empty class's entry included); HCP
    gets ``alpha`` with ``rare_classes`` and the ``rule`` for their occupied α.
    Returns the results and notes (SCP's α, HCP's unattainable-class warnings, rare classes).
    """
    cal_p, cal_y = rows.calibration_probabilities, rows.calibration_labels
    test_p, test_y = rows.test_probabilities, rows.test_labels
    rare = _rare_present(cal_y, rare_classes)
    if not rare:
        names = ", ".join(CLASS_NAMES[c] for c in rare_classes)
        raise ValueError(
            f"rare_classes: no calibration voxel of {names}; HCP needs at least one "
            "(use more validation scenes)")
    scp_alpha = marginal_alpha(alpha, cal_y, N_CLASSES, exclude=0)
    notes: dict = {"scp_alpha": scp_alpha, "rare_classes": rare, "warnings": []}
    results = []
    for method in methods:
        if method == "SCP":
            estimator = SplitConformalClassifier(alpha=scp_alpha)
        elif method == "CCCP":
            estimator = ClassConditionalConformalClassifier(alpha=alpha)
        else:
            estimator = _hcp(alpha, rare, rule, "kl", epsilon)
        _fit_quietly(estimator, cal_p, cal_y, notes["warnings"])
        sets = estimator.predict_set(test_p)
        occupied = estimator.predict_occupied(test_p) if method == "HCP" else None
        table = report(sets, test_y, alpha, occupied=occupied, class_names=CLASS_NAMES)
        table.insert(2, "calibration_support", np.bincount(cal_y, minlength=N_CLASSES))
        if method == "HCP":
            table["semantic_alpha"] = estimator.semantic_alpha_
            table["occupied_alpha"] = estimator.occupied_alpha_
        results.append(MethodResult(
            name=hcp_name if method == "HCP" else method, model=model,
            covgap=coverage_gap(sets, test_y, alpha), avgsize=average_set_size(sets),
            table=table, estimator=estimator, sets=sets if keep_sets else None))
    return results, notes


def voxel_split_rows(rows: VoxelRows, calibration_fraction: float, seed: int) -> VoxelRows:
    """The same voxels pooled and split at random by voxel instead of by scene.

    Voxels of one scene are correlated, so with a handful of scenes the coverage of a scene
    split scatters more than a binomial model allows; a voxel split makes calibration and test
    rows exchangeable, the setting of the coverage guarantee.
    """
    probabilities = np.concatenate([rows.calibration_probabilities, rows.test_probabilities])
    labels = np.concatenate([rows.calibration_labels, rows.test_labels])
    order = np.random.default_rng([int(seed), 0x70C]).permutation(labels.size)
    n_cal = int(round(calibration_fraction * labels.size))
    cal, test = np.sort(order[:n_cal]), np.sort(order[n_cal:])
    return VoxelRows(probabilities[cal], labels[cal], probabilities[test], labels[test],
                     np.zeros(0, dtype=np.int64), np.array([0, test.size]))


def scale_sweep(rows: VoxelRows, scales: Sequence[float], rare_classes: Sequence[int],
                rule: str, epsilon: float, progress_wrap=iter) -> pd.DataFrame:
    """Figure 5: CovGap and AvgSize of SCP / CCCP / HCP for each λ of ``α_y = λ × error``."""
    records = []
    for scale in progress_wrap(scales):
        alpha = scaled_error_alpha(rows.calibration_probabilities, rows.calibration_labels,
                                   scale=scale)
        results, _ = conformal_methods(rows, alpha, rare_classes, rule, epsilon, model="base")
        for result in results:
            records.append({"scale": scale, "method": result.name, "CovGap": result.covgap,
                            "AvgSize": result.avgsize})
    return pd.DataFrame(records)


def tradeoff_table(rows: VoxelRows, rare_classes: Sequence[int], targets: Sequence[float],
                   epsilon: float, model: str) -> pd.DataFrame:
    """Figure 4: geometry IoU against occupied recall of each rare class, three scores."""
    tables = []
    for rare in _rare_present(rows.calibration_labels, rare_classes):
        table = geometric_tradeoff(rows.calibration_probabilities, rows.calibration_labels,
                                   rows.test_probabilities, rows.test_labels, rare_class=rare,
                                   targets=targets, epsilon=epsilon)
        table.insert(0, "rare_class", CLASS_NAMES[rare])
        table.insert(0, "model", model)
        tables.append(table)
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


def no_cp_geometry(rows: VoxelRows, rare_classes: Sequence[int]) -> dict:
    """Geometry IoU of the argmax on the test rows and its occupied recall per rare class."""
    predicted = np.argmax(rows.test_probabilities, axis=1) != 0
    truth = rows.test_labels != 0
    result = {"iou": geometry_scores(predicted, truth)["iou"]}
    for rare in rare_classes:
        in_class = rows.test_labels == rare
        result[CLASS_NAMES[rare]] = float(predicted[in_class].mean()) if in_class.any() \
            else float("nan")
    return result

