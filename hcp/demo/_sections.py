"""Shared by the demo's per-scan and label-tree sections: their result type, the checks of
their inputs (rows, targets, rare classes, class names) and the per-scan blocks of the rows."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from hcp import HierarchicalConformalClassifier

__all__ = ["Section", "scan_index", "per_scan_miss_rates"]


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


def _fit(model: HierarchicalConformalClassifier, probabilities, labels, notes: list[str],
         label: str) -> HierarchicalConformalClassifier:
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always", UserWarning)
        model.fit(probabilities, labels)
    notes.extend(f"{label}: {record.message}" for record in records)
    return model


# -- the per-scan section ------------------------------------------------------------------
