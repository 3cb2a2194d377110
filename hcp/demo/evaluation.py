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
from hcp.alpha import class_error_rates, marginal_alpha, scaled_error_alpha
from hcp.metrics import average_set_size, coverage_gap, report
from hcp.occ.synthetic import CLASS_NAMES
from hcp.quantile import conformal_ranks
from hcp.tradeoff import geometric_tradeoff, geometry_scores

__all__ = [
    "VoxelRows",
    "SceneRows",
    "split_scenes",
    "iid_covgap_floor",
    "ssc_row",
    "MethodResult",
    "non_vacuous_classes",
    "coverage_gap_over",
    "scp_alpha",
    "conformal_methods",
    "scale_sweep",
    "occupied_alpha_sweep",
    "voxel_split_rows",
    "tradeoff_table",
    "no_cp_geometry",
]

N_CLASSES = len(CLASS_NAMES)


@dataclass
class VoxelRows:
    """Calibration and test rows of one model: probabilities and labels of the seen voxels.

    ``test_frames[i]`` is the validation frame of test row block ``i``; ``test_offsets`` has
    one more entry than ``test_frames`` (rows of block i are ``offsets[i]:offsets[i+1]``);
    ``calibration_frames`` and ``calibration_offsets`` are the same for the calibration rows.
    ``*_index`` is each row's flat voxel index in its volume, ``*_visible`` whether the input
    camera sees that voxel (False: occluded, labelled from the drive only). A voxel split has
    no frames: one block per side.
    """

    calibration_probabilities: np.ndarray
    calibration_labels: np.ndarray
    calibration_index: np.ndarray
    calibration_visible: np.ndarray
    test_probabilities: np.ndarray
    test_labels: np.ndarray
    test_index: np.ndarray
    test_visible: np.ndarray
    test_frames: np.ndarray
    test_offsets: np.ndarray
    calibration_frames: np.ndarray
    calibration_offsets: np.ndarray


@dataclass
class SceneRows:
    """The scored voxels of every validation scene of one model, pooled once and split many
    times: rows of scene ``i`` are ``offsets[i]:offsets[i+1]``.

    Examples
    --------
    >>> rows = SceneRows(np.full((3, 2), 0.5), np.array([0, 1, 1]), np.arange(3),
    ...                  np.ones(3, bool), np.array([0, 1, 3]))
    >>> split = rows.split(np.array([1]), np.array([0]))
    >>> split.calibration_labels.tolist(), split.test_labels.tolist()
    ([1, 1], [0])
    """

    probabilities: np.ndarray
    labels: np.ndarray
    index: np.ndarray
    visible: np.ndarray
    offsets: np.ndarray

    @classmethod
    def from_parts(cls, parts: dict) -> SceneRows:
        """Pool per-scene lists ``parts["p" | "y" | "i" | "v"]`` (scene order)."""
        counts = [len(y) for y in parts["y"]]
        return cls(np.concatenate(parts["p"]), np.concatenate(parts["y"]),
                   np.concatenate(parts["i"]), np.concatenate(parts["v"]),
                   np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))

    def split(self, calibration_scenes: np.ndarray, test_scenes: np.ndarray) -> VoxelRows:
        """The rows of ``calibration_scenes`` and of ``test_scenes`` (each in scene order)."""
        counts = np.diff(self.offsets)
        sides = []
        for scenes in (np.sort(calibration_scenes), np.sort(test_scenes)):
            chosen = np.zeros(counts.size, dtype=bool)
            chosen[scenes] = True
            mask = np.repeat(chosen, counts)
            offsets = np.concatenate([[0], np.cumsum(counts[scenes])]).astype(np.int64)
            sides.append((self.probabilities[mask], self.labels[mask], self.index[mask],
                          self.visible[mask], scenes.astype(np.int64), offsets))
        (cp, cy, ci, cv, cf, co), (tp, ty, ti, tv, tf, to) = sides
        return VoxelRows(cp, cy, ci, cv, tp, ty, ti, tv, tf, to, cf, co)


def iid_covgap_floor(calibration_counts, test_counts, alpha, draws: int = 4000,
                     seed: int = 0, empty_class: int = 0) -> float:
    """The CovGap an exactly calibrated class-conditional method shows from finite counts alone.

    For class y with n_y calibration and m_y test rows, the coverage of a conformal threshold
    at level α_y is Beta(k, n_y + 1 − k) with k = ceil((n_y + 1)(1 − α_y)) (1 when k > n_y:
    the threshold is +inf), and the test coverage is Binomial(m_y, that) / m_y. The floor is
    the mean, over the classes CovGap averages (occupied, present in the test rows, finite
    α_y), of E|coverage − (1 − α_y)|, estimated from ``draws`` seeded Monte Carlo draws.

    Examples
    --------
    >>> round(iid_covgap_floor([10**6, 10**6], [10**6, 10**6], [0.1, 0.1]), 3)
    0.0
    >>> iid_covgap_floor([0, 20], [0, 10], [0.1, 0.1]) > 0.05
    True
    """
    n = np.asarray(calibration_counts, dtype=np.int64)
    m = np.asarray(test_counts, dtype=np.int64)
    target = 1.0 - np.asarray(alpha, dtype=np.float64)
    if not n.shape == m.shape == target.shape or n.ndim != 1:
        raise ValueError(f"calibration_counts, test_counts, alpha: expected three (K,) arrays, "
                         f"got shapes {n.shape}, {m.shape}, {target.shape}")
    if (n < 0).any() or (m < 0).any():
        raise ValueError("calibration_counts, test_counts: expected counts >= 0")
    classes = np.flatnonzero((m > 0) & np.isfinite(target) & (np.arange(n.size) != empty_class))
    if classes.size == 0:
        return float("nan")
    n, m, target = n[classes], m[classes], target[classes]
    ranks = conformal_ranks(n, 1.0 - target)
    finite = ranks <= n
    rng = np.random.default_rng([int(seed), 0xF1])
    # Beta(k, n + 1 - k) where the threshold is finite; coverage 1 where it is +inf
    a = np.where(finite, ranks, 1).astype(np.float64)
    b = np.where(finite, n + 1 - ranks, 1).astype(np.float64)
    covered = np.where(finite, rng.beta(a, b, size=(int(draws), classes.size)), 1.0)
    observed = rng.binomial(m, covered) / m
    return float(np.abs(observed - target).mean(axis=0).mean())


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
    covgap_non_vacuous: float
    avgsize: float
    table: pd.DataFrame
    estimator: object
    sets: np.ndarray | None = None
    occupied: np.ndarray | None = None


def _rare_present(labels: np.ndarray, rare_classes: Sequence[int]) -> list[int]:
    counts = np.bincount(labels, minlength=N_CLASSES)
    return [int(c) for c in rare_classes if counts[c] > 0]


def _fit_quietly(estimator, probabilities, labels, caught: list[str]):
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always", UserWarning)
        estimator.fit(probabilities, labels)
    caught.extend(str(r.message) for r in records)
    return estimator


def non_vacuous_classes(probabilities: np.ndarray, labels: np.ndarray) -> list[int]:
    """Occupied classes whose target is not vacuous: the argmax gets some calibration voxel
    of the class right (error rate < 1), so ``α_y = λ × error`` is below λ.

    A class the network never predicts gets ``α_y = λ`` (0.86: a target coverage of 0.14)
    whatever the method does; such targets say nothing about the network.

    Examples
    --------
    >>> P = np.array([[0.9, 0.1, 0.0], [0.2, 0.8, 0.0], [0.6, 0.1, 0.3]])
    >>> non_vacuous_classes(P, np.array([0, 1, 2]))
    [1]
    """
    errors = class_error_rates(probabilities, labels)
    return [int(c) for c in range(1, probabilities.shape[1])
            if np.isfinite(errors[c]) and errors[c] < 1]


def coverage_gap_over(table: pd.DataFrame, classes: Sequence[int]) -> float:
    """CovGap restricted to ``classes`` (those present in the test rows of ``table``)."""
    part = table.iloc[list(classes)]
    part = part[part["support"] > 0]
    return float(np.mean(np.abs(part["coverage"] - part["target_coverage"]))) if len(part) \
        else float("nan")


def scp_alpha(alpha: np.ndarray, calibration_labels: np.ndarray) -> float:
    """SCP's single α: ``Σ_y π_y α_y`` over ALL classes of the calibration voxels.

    SCP calibrates on every voxel, so the average runs over the same population: the empty
    class's own λ-target included (DESIGN.md, rule (b)).
    """
    return marginal_alpha(alpha, calibration_labels, N_CLASSES)


def conformal_methods(rows: VoxelRows, alpha: np.ndarray, rare_classes: Sequence[int],
                      rule, epsilon: float, model: str, non_vacuous: Sequence[int],
                      methods: Sequence[str] = ("SCP", "CCCP", "HCP", "HCP even"),
                      names: dict | None = None, tables: bool = True
                      ) -> tuple[list[MethodResult], dict]:
    """Calibrate SCP, CCCP and HCP at per-class targets ``alpha`` and score them on the test.

    SCP gets :func:`scp_alpha`; CCCP gets ``alpha`` per class (the empty class's entry
    included); "HCP" gets ``alpha`` with ``rare_classes`` and the occupied-α ``rule`` of the
    rare classes (the estimator's default ``rule="direct"``), "HCP paper" the same with
    ``rule="paper", unattainable="keep"`` (Algorithm 1), "HCP even" the default rule with the
    even split ``1 - α_o = sqrt(1 - α_y)``. ``names`` renames
    methods in the results (e.g. ``{"HCP": "HCP*"}``). Returns the results and notes (SCP's
    α, HCP's unattainable-class warnings, the rare classes used). ``tables=False`` keeps
    only the three numbers of each method (no per-class table, sets or estimator), the same
    numbers at a fraction of the time and memory.
    """
    names = {} if names is None else names
    cal_p, cal_y = rows.calibration_probabilities, rows.calibration_labels
    test_p, test_y = rows.test_probabilities, rows.test_labels
    rare = _rare_present(cal_y, rare_classes)
    if not rare:
        listed = ", ".join(CLASS_NAMES[c] for c in rare_classes)
        raise ValueError(
            f"rare_classes: no calibration voxel of {listed}; HCP needs at least one "
            "(use more validation scenes)")
    single = scp_alpha(alpha, cal_y)
    notes: dict = {"scp_alpha": single, "rare_classes": rare, "warnings": []}
    results = []
    for method in methods:
        if method == "SCP":
            estimator = SplitConformalClassifier(alpha=single)
        elif method == "CCCP":
            estimator = ClassConditionalConformalClassifier(alpha=alpha)
        else:
            paper = {"rule": "paper", "unattainable": "keep"} if method == "HCP paper" else {}
            estimator = HierarchicalConformalClassifier(
                alpha=alpha, rare_classes=rare,
                occupied_alpha="even" if method == "HCP even" else rule,
                geometric_score="kl", epsilon=epsilon, **paper)
        caught: list[str] = []
        _fit_quietly(estimator, cal_p, cal_y, caught)
        if method == "HCP":
            notes["warnings"].extend(caught)
        sets = estimator.predict_set(test_p)
        if not tables:
            counts = np.bincount(test_y, minlength=N_CLASSES)
            coverage = np.bincount(test_y, weights=sets[np.arange(test_y.size), test_y],
                                   minlength=N_CLASSES) / np.maximum(counts, 1)
            present = [c for c in non_vacuous if counts[c] > 0]
            results.append(MethodResult(
                name=names.get(method, method), model=model,
                covgap=coverage_gap(sets, test_y, alpha),
                covgap_non_vacuous=float(np.mean(np.abs(coverage[present] - (
                    1 - np.asarray(alpha)[present])))) if present else float("nan"),
                avgsize=average_set_size(sets), table=pd.DataFrame(), estimator=None,
                occupied=estimator.predict_occupied(test_p) if method == "HCP" else None))
            del sets
            continue
        occupied = estimator.predict_occupied(test_p) if method.startswith("HCP") else None
        table = report(sets, test_y, alpha, occupied=occupied, class_names=CLASS_NAMES)
        table.insert(2, "calibration_support", np.bincount(cal_y, minlength=N_CLASSES))
        if method.startswith("HCP"):
            table["semantic_alpha"] = estimator.semantic_alpha_
            table["occupied_alpha"] = estimator.occupied_alpha_
        results.append(MethodResult(
            name=names.get(method, method), model=model,
            covgap=coverage_gap(sets, test_y, alpha),
            covgap_non_vacuous=coverage_gap_over(table, non_vacuous),
            avgsize=average_set_size(sets), table=table, estimator=estimator, sets=sets,
            occupied=occupied))
    return results, notes


def voxel_split_rows(rows: VoxelRows, calibration_fraction: float, seed: int) -> VoxelRows:
    """The same voxels pooled and split at random by voxel instead of by scene.

    Voxels of one scene are correlated, so with a handful of scenes the coverage of a scene
    split scatters more than a binomial model allows; a voxel split makes calibration and test
    rows exchangeable, the setting of the coverage guarantee.
    """
    n = rows.calibration_labels.size + rows.test_labels.size
    order = np.random.default_rng([int(seed), 0x70C]).permutation(n)
    n_cal = int(round(calibration_fraction * n))
    cal = np.zeros(n, dtype=bool)
    cal[order[:n_cal]] = True
    test = ~cal
    sides = []
    for name in ("probabilities", "labels", "index", "visible"):
        pooled = np.concatenate([getattr(rows, f"calibration_{name}"),
                                 getattr(rows, f"test_{name}")])
        sides.append((pooled[cal], pooled[test]))
        del pooled
    (cp, tp), (cy, ty), (ci, ti), (cv, tv) = sides
    return VoxelRows(cp, cy, ci, cv, tp, ty, ti, tv,
                     np.zeros(0, dtype=np.int64), np.array([0, n - n_cal]),
                     np.zeros(0, dtype=np.int64), np.array([0, n_cal]))


def scale_sweep(rows: VoxelRows, scales: Sequence[float], rare_classes: Sequence[int],
                rule, epsilon: float, non_vacuous: Sequence[int],
                progress_wrap=iter) -> pd.DataFrame:
    """Figure 5: CovGap and AvgSize of SCP / CCCP / HCP for each λ of ``α_y = λ × error``."""
    records = []
    for scale in progress_wrap(scales):
        alpha = scaled_error_alpha(rows.calibration_probabilities, rows.calibration_labels,
                                   scale=scale)
        results, _ = conformal_methods(rows, alpha, rare_classes, rule, epsilon, model="base",
                                       non_vacuous=non_vacuous,
                                       methods=("SCP", "CCCP", "HCP"))
        for result in results:
            records.append({"scale": scale, "method": result.name, "CovGap": result.covgap,
                            "CovGap_non_vacuous": result.covgap_non_vacuous,
                            "AvgSize": result.avgsize})
    return pd.DataFrame(records)


def occupied_alpha_sweep(rows: VoxelRows, alpha: np.ndarray, rare_classes: Sequence[int],
                         targets: Sequence[float], epsilon: float,
                         non_vacuous: Sequence[int]) -> pd.DataFrame:
    """The α_o trade-off: full HCP at each occupied-recall target ``1 - α_o`` of the rare
    classes (the same for each), at the Table 2 targets ``alpha``.

    Per target: the achieved occupied recall of each rare class, the share of test voxels the
    gate flags, the gate's geometry IoU, AvgSize, CovGap (all classes and non-vacuous ones)
    and the coverage of each rare class.
    """
    rare = _rare_present(rows.calibration_labels, rare_classes)
    truth = rows.test_labels != 0
    records = []
    for target in targets:
        results, _ = conformal_methods(rows, alpha, rare, 1.0 - target, epsilon, model="base",
                                       non_vacuous=non_vacuous, methods=("HCP",))
        result = results[0]
        record = {"target_recall": float(target), "occupied_alpha": 1.0 - float(target),
                  "flagged": float(result.occupied.mean()),
                  "gate_iou": geometry_scores(result.occupied, truth)["iou"],
                  "AvgSize": result.avgsize, "CovGap": result.covgap,
                  "CovGap_non_vacuous": result.covgap_non_vacuous}
        for c in rare:
            record[f"recall_{CLASS_NAMES[c]}"] = float(result.table["occupied_recall"].iloc[c])
            record[f"coverage_{CLASS_NAMES[c]}"] = float(result.table["coverage"].iloc[c])
        records.append(record)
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



def range_mask(grid_shape: tuple[int, int, int], distance: float, voxel_size: float
               ) -> np.ndarray:
    """VoxFormer's crop of the volume at range ``distance``: x from the grid's first plane
    forward to ``distance``, y the central band of width ``distance``, every z; (X, Y, Z) bool.

    Examples
    --------
    >>> mask = range_mask((64, 64, 8), 12.8, 0.8)
    >>> int(mask.sum()) == 16 * 16 * 8, bool(mask[0, 32, 0]), bool(mask[16, 32, 0])
    (True, True, False)
    """
    x_size, y_size, z_size = grid_shape
    depth = min(x_size, int(round(distance / voxel_size)))
    half = min(y_size, int(round(distance / voxel_size))) // 2
    mask = np.zeros(grid_shape, dtype=bool)
    mask[:depth, y_size // 2 - half:y_size // 2 + half] = True
    return mask


def coverage_by_range(results: Sequence[MethodResult], rows: VoxelRows, alpha: np.ndarray,
                      ranges: Sequence[float], grid_shape: tuple[int, int, int],
                      voxel_size: float) -> pd.DataFrame:
    """Coverage of the occupied test voxels, CovGap and AvgSize of each method, by range."""
    records = []
    occupied = rows.test_labels != 0
    for distance in ranges:
        inside = range_mask(grid_shape, distance, voxel_size).reshape(-1)[rows.test_index]
        for result in results:
            sets = result.sets[inside]
            labels = rows.test_labels[inside]
            hit = sets[np.arange(labels.size), labels]
            records.append({
                "model": result.model, "method": result.name, "range_m": float(distance),
                "voxels": int(inside.sum()), "occupied_voxels": int((occupied & inside).sum()),
                "occupied_coverage": float(hit[labels != 0].mean()) if (labels != 0).any()
                else float("nan"),
                "CovGap": coverage_gap(sets, labels, alpha),
                "AvgSize": average_set_size(sets)})
    return pd.DataFrame(records)


def coverage_by_visibility(results: Sequence[MethodResult], rows: VoxelRows, alpha: np.ndarray
                           ) -> pd.DataFrame:
    """The same numbers over the test voxels the input camera sees and those it does not."""
    records = []
    for name, mask in (("visible", rows.test_visible), ("occluded", ~rows.test_visible)):
        for result in results:
            sets = result.sets[mask]
            labels = rows.test_labels[mask]
            hit = sets[np.arange(labels.size), labels]
            records.append({
                "model": result.model, "method": result.name, "voxels_seen": name,
                "voxels": int(mask.sum()), "occupied_share": float((labels != 0).mean())
                if labels.size else float("nan"),
                "occupied_coverage": float(hit[labels != 0].mean()) if (labels != 0).any()
                else float("nan"),
                "CovGap": coverage_gap(sets, labels, alpha) if labels.size else float("nan"),
                "AvgSize": average_set_size(sets) if labels.size else float("nan")})
    return pd.DataFrame(records)
