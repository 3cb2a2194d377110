"""The ``hcp`` command line: calibrate, predict and evaluate on folders of occupancy scans.

Four subcommands (``hcp <command> --help`` shows examples for each):

* ``calibrate`` pairs probability files with label files by scan id, calibrates SCP, CCCP or
  HCP exactly while holding one scan at a time (:func:`hcp.occ.fit_stream`), and writes the
  calibration JSON plus a ``<name>.config.json`` sidecar recording the configuration used.
* ``predict`` writes each scan's prediction sets as a packed ``uint32`` grid (bit k = class k)
  and, for HCP, the occupied mask.
* ``evaluate`` streams labelled scans and reports CovGap, AvgSize, per-class coverage and
  occupied recall, and the SSC metrics of the argmax predictions.
* ``demo`` runs the end-to-end synthetic demo (:func:`hcp.demo.run_demo`).

Errors in the input (missing folders, unmatched scan ids, wrong shapes, bad α, ...) print one
line on stderr and exit with status 2; ``--verbose`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import pandas as pd

import hcp
from hcp.alpha import marginal_alpha_from_counts, scaled_error_alpha_from_counts
from hcp.hierarchical import GEOMETRIC_SCORE_NAMES
from hcp.occ import LazyScans, SSCMetrics, fit_stream, grid_to_rows, predict_scan
from hcp.occ.datasets import kitti360, nuscenes, semantickitti
from hcp.occ.datasets.model_outputs import list_scans, pair_scans, read_probabilities

__all__ = ["CommandError", "build_parser", "main", "sidecar_path"]

CONFIG_FORMAT = "hcp-cli-config"
CONFIG_VERSION = 1
MIN_ALPHA = 1e-4  # floor of the λ protocol, as in hcp.alpha.scaled_error_alpha
IGNORE_INDEX = 255


class CommandError(Exception):
    """A problem with the command's input, reported as one line (exit status 2)."""


# -- dataset formats ------------------------------------------------------------------------
def _read_npy_labels(path: Path) -> np.ndarray:
    labels = np.load(path, allow_pickle=False)
    if labels.ndim != 3 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(
            f"{path}: expected an integer (X, Y, Z) label array, got {labels.dtype} of shape "
            f"{labels.shape}"
        )
    return labels


def _with_invalid(reader: Callable[..., np.ndarray]) -> Callable[[Path], np.ndarray]:
    """Read a ``.label`` file, with the ``.invalid`` file beside it when there is one."""

    def read(path: Path) -> np.ndarray:
        invalid = path.with_suffix(".invalid")
        return reader(path, invalid if invalid.is_file() else None)

    return read


@dataclass(frozen=True)
class _Format:
    """How one dataset stores labels and how its scans are named."""

    label_pattern: str
    read_labels: Callable[[Path], np.ndarray]
    empty_class: int
    class_names: tuple[str, ...] | None
    recursive: bool = False
    label_scan_id: Callable[[Path], str] | None = None


FORMATS: dict[str, _Format] = {
    "semantickitti": _Format(
        "*.label", _with_invalid(semantickitti.read_labels), semantickitti.EMPTY_CLASS,
        semantickitti.CLASS_NAMES,
    ),
    "kitti360": _Format(
        "*.label", _with_invalid(kitti360.read_labels), kitti360.EMPTY_CLASS,
        kitti360.CLASS_NAMES,
    ),
    # Occ3D: gts/<scene>/<token>/labels.npz, id "<scene>/<token>"; probs <scene>/<token>.npy.
    "nuscenes": _Format(
        "labels.npz", nuscenes.read_labels, nuscenes.EMPTY_CLASS, nuscenes.CLASS_NAMES,
        recursive=True, label_scan_id=lambda relative: relative.parent.as_posix(),
    ),
    "npy": _Format("*.npy", _read_npy_labels, 0, None),
}

METHODS = ("scp", "cccp", "hcp")


# -- small helpers --------------------------------------------------------------------------
def sidecar_path(calibration: str | Path) -> Path:
    """Where the configuration sidecar of a calibration file lives (``calib.config.json``).

    Examples
    --------
    >>> sidecar_path("out/calib.json").as_posix()
    'out/calib.config.json'
    """
    path = Path(calibration)
    return path.with_name(path.stem + ".config.json")


def _check_folder(folder: str, option: str) -> Path:
    path = Path(folder)
    if not path.is_dir():
        raise CommandError(f"{option}: folder {path} does not exist")
    return path


def _prob_pattern(folder: Path, pattern: str | None, recursive: bool, option: str) -> str:
    """The probability file pattern: as given, else ``*.npy`` or, failing that, ``*.npz``."""
    glob = folder.rglob if recursive else folder.glob
    if pattern is not None:
        candidates = [pattern]
    else:
        candidates = ["*.npy", "*.npz"]
    for candidate in candidates:
        if any(path.is_file() for path in glob(candidate)):
            return candidate
    raise CommandError(f"{option}: no files matching {' or '.join(candidates)} in {folder}")


def _finite_or_none(values: Any) -> Any:
    """JSON-ready list: NaN becomes null, infinities the strings "inf" / "-inf"."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 0:
        return _finite_or_none(array[None])[0]
    out: list[Any] = []
    for value in array.tolist():
        if value != value:
            out.append(None)
        elif value in (np.inf, -np.inf):
            out.append("inf" if value > 0 else "-inf")
        else:
            out.append(value)
    return out


def _from_json_floats(values: Any) -> np.ndarray:
    """Inverse of :func:`_finite_or_none` (null -> NaN)."""
    if not isinstance(values, list):
        values = [values]
    return np.array(
        [np.nan if v is None else float(v) for v in values], dtype=np.float64
    )


def _class_names(data_format: str | None, n_classes: int) -> list[str]:
    names = FORMATS[data_format].class_names if data_format in FORMATS else None
    if names is not None and len(names) == n_classes:
        return list(names)
    return [str(k) for k in range(n_classes)]


def _parse_alpha(text: str, option: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CommandError(f"{option}: expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise CommandError(f"{option}: must lie strictly between 0 and 1, got {text}")
    return value


def _parse_classes(text: str, names: Sequence[str] | None, option: str) -> list[int]:
    """Comma-separated class indices or names (``6,7`` or ``person,bicyclist``)."""
    classes: list[int] = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            raise CommandError(f"{option}: empty entry in {text!r}")
        if item.lstrip("-").isdigit():
            classes.append(int(item))
        elif names is not None and item in names:
            classes.append(list(names).index(item))
        else:
            known = f" (known names: {', '.join(names)})" if names is not None else ""
            raise CommandError(f"{option}: {item!r} is not a class index or name{known}")
    return classes


# -- reading scans --------------------------------------------------------------------------
class _PairLoader:
    """Load one paired scan, checking that the probabilities and labels fit together."""

    def __init__(self, data_format: _Format, logits: bool):
        self.data_format = data_format
        self.logits = logits

    def __call__(self, item: tuple[str, Path, Path]) -> tuple[np.ndarray, np.ndarray]:
        scan_id, prob_path, label_path = item
        probs = read_probabilities(prob_path, logits=True if self.logits else None)
        labels = self.data_format.read_labels(label_path)
        if probs.shape[1:] != labels.shape:
            raise ValueError(
                f"scan {scan_id}: probabilities {prob_path} have grid {probs.shape[1:]} but "
                f"labels {label_path} have shape {labels.shape}"
            )
        return probs, labels


def _paired_scans(args: argparse.Namespace) -> tuple[list[tuple[str, Path, Path]], _Format]:
    data_format = FORMATS[args.format]
    prob_folder = _check_folder(args.probs, "--probs")
    label_folder = _check_folder(args.labels, "--labels")
    pattern = _prob_pattern(prob_folder, args.prob_pattern, data_format.recursive, "--probs")
    if not any(
        (label_folder.rglob if data_format.recursive else label_folder.glob)(
            data_format.label_pattern
        )
    ):
        raise CommandError(
            f"--labels: no {args.format} label files matching {data_format.label_pattern!r} "
            f"in {label_folder}"
        )
    pairs = pair_scans(
        prob_folder, label_folder, prob_pattern=pattern,
        label_pattern=data_format.label_pattern, recursive=data_format.recursive,
        label_scan_id=data_format.label_scan_id,
    )
    return pairs, data_format


def _rows_of(scan_id: str, probs: np.ndarray, labels: np.ndarray | None):
    try:
        return grid_to_rows(probs, labels)
    except (ValueError, TypeError) as error:
        raise type(error)(f"scan {scan_id}: {error}") from None


# -- the λ protocol from per-class argmax error counts --------------------------------------
def argmax_error_counts(scans: LazyScans, ids: Sequence[str],
                        progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per-class calibration rows and argmax errors, one scan in memory at a time.

    Returns
    -------
    (support, errors) : two (K,) int64 arrays
        Rows labelled y, and among them those whose argmax is not y.
    """
    from tqdm.auto import tqdm

    support = errors = None
    for scan_id, (probs, labels) in zip(
        ids, tqdm(scans, desc="argmax errors", unit="scan", disable=not progress), strict=True
    ):
        rows = _rows_of(scan_id, probs, labels)
        n_classes = rows.rows.shape[1]
        if support is None:
            support = np.zeros(n_classes, dtype=np.int64)
            errors = np.zeros(n_classes, dtype=np.int64)
        elif support.shape[0] != n_classes:
            raise ValueError(
                f"scan {scan_id}: has {n_classes} classes, earlier scans {support.shape[0]}"
            )
        scan_support, scan_errors = hcp.alpha.argmax_error_counts(rows.rows, rows.labels)
        support += scan_support
        errors += scan_errors
    if support is None:
        raise CommandError("no scans to calibrate on")
    return support, errors


# -- calibrate ------------------------------------------------------------------------------
def _check_method_options(args: argparse.Namespace) -> None:
    if args.method != "hcp":
        for option, value in (
            ("--rare-classes", args.rare_classes), ("--occupied-alpha", args.occupied_alpha),
            ("--geometric-score", args.geometric_score), ("--epsilon", args.epsilon),
        ):
            if value is not None:
                raise CommandError(f"{option}: only applies to --method hcp")
    elif args.rare_classes is None:
        raise CommandError("--rare-classes: required for --method hcp (e.g. 6,7)")


#: --occupied-alpha default: the estimator's. The even split is offered but is no default: under
#: the λ protocol a rare class the network gets wrong has a large α_y, the even split then gives
#: a large α_o, a narrow gate, and unattainable targets for the common classes.
DEFAULT_OCCUPIED_ALPHA = 0.1


def _occupied_alpha_rule(text: str | None) -> float | str:
    if text is None:
        return DEFAULT_OCCUPIED_ALPHA
    if text == "even":
        return "even"
    return _parse_alpha(text, "--occupied-alpha")


def _build_estimator(args, fit_alpha, empty_class: int, names, n_classes: int):
    if args.method == "scp":
        return hcp.SplitConformalClassifier(alpha=fit_alpha)
    if args.method == "cccp":
        return hcp.ClassConditionalConformalClassifier(alpha=fit_alpha)
    rare = _parse_classes(args.rare_classes, names, "--rare-classes")
    for value in rare:
        if not 0 <= value < n_classes or value == empty_class:
            raise CommandError(
                f"--rare-classes: {value} is not an occupied class (0..{n_classes - 1}, "
                f"empty class {empty_class})"
            )
    epsilon = 1e-3 if args.epsilon is None else args.epsilon
    if not epsilon > 0:
        raise CommandError(f"--epsilon: must be positive, got {epsilon}")
    return hcp.HierarchicalConformalClassifier(
        alpha=fit_alpha, rare_classes=rare,
        occupied_alpha=_occupied_alpha_rule(args.occupied_alpha), empty_class=empty_class,
        geometric_score=args.geometric_score or "kl", epsilon=epsilon,
    )


class _DaskEngine:
    """Calibration on Dask (``--dask-local N`` / ``--dask-scheduler ADDRESS``): the scans become
    Dask arrays read by the workers, and the λ counts and the exact fit run there."""

    def __init__(self, args: argparse.Namespace):
        if args.dask_local is not None and args.dask_local < 1:
            raise CommandError(f"--dask-local: needs at least 1 worker, got {args.dask_local}")
        try:
            import distributed

            from hcp.occ import distributed as hcp_distributed
        except ImportError:
            option = "--dask-local" if args.dask_local is not None else "--dask-scheduler"
            raise CommandError(f"{option}: needs Dask; pip install 'hcp[dask]'") from None
        self.module = hcp_distributed
        self.cluster = None
        if args.dask_local is not None:
            # Worker failures come back as this command's one-line error; the cluster's own
            # logging of them would repeat it with tracebacks.
            self.cluster = distributed.LocalCluster(
                n_workers=args.dask_local, threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.CRITICAL,
            )
            self.client = distributed.Client(self.cluster, set_as_default=False)
            self.description = f"dask, {args.dask_local} local worker process(es)"
        else:
            try:
                self.client = distributed.Client(args.dask_scheduler, set_as_default=False,
                                                 timeout=30)
            except OSError as error:
                raise CommandError(
                    f"--dask-scheduler: cannot reach {args.dask_scheduler} ({error})"
                ) from None
            self.description = f"dask, scheduler {args.dask_scheduler}"
        self.arrays: Any = None

    def load(self, pairs, loader) -> None:
        self.arrays = self.module.scan_arrays(pairs, loader)

    def argmax_error_counts(self) -> tuple[np.ndarray, np.ndarray]:
        return self.module.dask_argmax_error_counts(*self.arrays[:3], client=self.client)

    def fit(self, estimator, progress: bool):
        return self.module.fit_dask(estimator, *self.arrays[:3], client=self.client,
                                    progress=progress)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _cmd_calibrate(args: argparse.Namespace) -> int:
    _check_method_options(args)
    engine = None
    if args.dask_local is not None or args.dask_scheduler is not None:
        engine = _DaskEngine(args)
    try:
        return _calibrate(args, engine)
    finally:
        if engine is not None:
            engine.close()


def _calibrate(args: argparse.Namespace, engine: _DaskEngine | None) -> int:
    if args.alpha is not None:
        alpha = _parse_alpha(args.alpha, "--alpha")
    else:
        scale = _parse_alpha(args.scale, "--lambda")
    pairs, data_format = _paired_scans(args)
    empty_class = data_format.empty_class if args.empty_class is None else args.empty_class
    ids = [scan_id for scan_id, _, _ in pairs]
    scans = LazyScans(pairs, _PairLoader(data_format, args.logits))
    progress = not args.quiet

    first_probs, _ = scans.load(pairs[0])
    n_classes = int(first_probs.shape[0])
    del first_probs
    if not 0 <= empty_class < n_classes:
        raise CommandError(f"--empty-class: {empty_class} is outside 0..{n_classes - 1}")
    names = _class_names(args.format, n_classes)
    if engine is not None:
        engine.load(pairs, scans.load)

    protocol: dict[str, Any]
    if args.alpha is not None:
        fit_alpha: float | np.ndarray = alpha
        target_alpha = np.full(n_classes, alpha)
        protocol = {"kind": "fixed", "alpha": alpha}
    else:
        if engine is None:
            support, errors = argmax_error_counts(scans, ids, progress)
        else:
            support, errors = engine.argmax_error_counts()
        target_alpha = scaled_error_alpha_from_counts(support, errors, scale, MIN_ALPHA)
        protocol = {
            "kind": "lambda", "lambda": scale, "min_alpha": MIN_ALPHA,
            "rule": "alpha_y = lambda x (argmax error rate of class y on the calibration "
                    "scans), floored at min_alpha; a class without calibration voxels gets "
                    "alpha = lambda",
            "class_support": support.tolist(), "argmax_errors": errors.tolist(),
        }
        fit_alpha = target_alpha
        if args.method == "scp":
            if np.delete(support, empty_class).sum() == 0:
                raise CommandError("--lambda: the calibration scans hold no non-empty voxels")
            fit_alpha = marginal_alpha_from_counts(target_alpha, support, exclude=empty_class)
            protocol["scp_alpha"] = fit_alpha
            protocol["scp_alpha_rule"] = (
                "SCP has one alpha: the marginal error the per-class targets imply over the "
                "non-empty calibration voxels, sum_y pi_y alpha_y (hcp.alpha.marginal_alpha "
                "with exclude=empty_class)"
            )

    estimator = _build_estimator(args, fit_alpha, empty_class, names, n_classes)
    if engine is None:
        model = fit_stream(estimator, scans, progress=progress)
    else:
        model = engine.fit(estimator, progress)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(model.to_json())
    targets = target_alpha.astype(np.float64).copy()
    if args.method == "hcp":
        targets[empty_class] = np.nan  # HCP gives the empty class no target
    config: dict[str, Any] = {
        "format": CONFIG_FORMAT, "version": CONFIG_VERSION, "calibration": out.name,
        "method": args.method, "data_format": args.format, "logits": bool(args.logits),
        "probs": str(args.probs), "labels": str(args.labels),
        "engine": "stream (one process)" if engine is None else engine.description,
        "n_scans": len(pairs), "n_classes": n_classes, "n_calibration_rows":
        int(model.n_calibration_), "empty_class": empty_class, "class_names": names,
        "alpha_protocol": protocol, "target_alpha": _finite_or_none(targets),
        "fit_alpha": _finite_or_none(fit_alpha) if np.ndim(fit_alpha) else fit_alpha,
    }
    if args.method == "hcp":
        config["hcp"] = {
            "rare_classes": model.rare_classes_.tolist(),
            "geometric_score": model.geometric_score, "epsilon": model.epsilon,
            "occupied_alpha_rule": (
                "even: 1 - alpha_o = sqrt(1 - alpha_y) for each rare class"
                if model.occupied_alpha == "even" else f"fixed alpha_o = {model.occupied_alpha}"
            ),
            "occupied_alpha": _finite_or_none(model.occupied_alpha_),
            "occupied_alpha_note": "rare classes: the rule above; other occupied classes: "
                                   "their calibration miss rate of the geometric gate",
            "semantic_alpha": _finite_or_none(model.semantic_alpha_),
            "occupied_thresholds": _finite_or_none(model.occupied_thresholds_),
        }
    sidecar_path(out).write_text(json.dumps(config, indent=2, allow_nan=False) + "\n")
    if not args.quiet:
        what = f"alpha {alpha}" if args.alpha is not None else f"lambda {scale}"
        print(f"calibrated {args.method} ({what}) on {len(pairs)} scan(s), "
              f"{model.n_calibration_} voxels -> {out} (+ {sidecar_path(out).name})")
    return 0


# -- predict / evaluate ---------------------------------------------------------------------
def _load_calibration(path_text: str) -> tuple[Any, dict | None]:
    path = Path(path_text)
    if not path.is_file():
        raise CommandError(f"--calibration: file {path} does not exist")
    model = hcp.load_json(path.read_text())
    config = None
    side = sidecar_path(path)
    if side.is_file():
        config = json.loads(side.read_text())
        if config.get("format") != CONFIG_FORMAT:
            raise CommandError(f"{side}: not an hcp command-line configuration file")
    return model, config


def _resolve_format(args: argparse.Namespace, config: dict | None) -> str:
    if args.format is not None:
        return args.format
    if config is not None and config.get("data_format") in FORMATS:
        return config["data_format"]
    raise CommandError("--format: required (the calibration has no sidecar that names it)")


def _resolve_logits(args: argparse.Namespace, config: dict | None) -> bool:
    if args.logits:
        return True
    return bool(config.get("logits", False)) if config is not None else False


def _cmd_predict(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    model, config = _load_calibration(args.calibration)
    data_format = FORMATS[_resolve_format(args, config)]
    logits = _resolve_logits(args, config)
    prob_folder = _check_folder(args.probs, "--probs")
    pattern = _prob_pattern(prob_folder, args.prob_pattern, data_format.recursive, "--probs")
    scans = list_scans(prob_folder, pattern, recursive=data_format.recursive)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for scan_id, prob_path in tqdm(scans.items(), desc="predicting", unit="scan",
                                   disable=args.quiet):
        probs = read_probabilities(prob_path, logits=True if logits else None)
        try:
            packed, occupied = predict_scan(model, probs)
        except (ValueError, TypeError) as error:
            raise type(error)(f"scan {scan_id} ({prob_path}): {error}") from None
        target = out / f"{scan_id}_sets.npy"
        target.parent.mkdir(parents=True, exist_ok=True)
        np.save(target, packed)
        if occupied is not None:
            np.save(out / f"{scan_id}_occupied.npy", occupied)
    if not args.quiet:
        print(f"wrote prediction sets of {len(scans)} scan(s) to {out}")
    return 0


def _target_alpha(model: Any, config: dict | None, empty_class: int) -> np.ndarray:
    """Per-class target error rates of the evaluation (NaN for the empty class)."""
    if config is not None and "target_alpha" in config:
        targets = _from_json_floats(config["target_alpha"])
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


def _geometry(tp: int, fp: int, fn: int) -> dict[str, float]:
    def ratio(a: int, b: int) -> float:
        return a / b if b > 0 else 0.0

    return {"iou": ratio(tp, tp + fp + fn), "precision": ratio(tp, tp + fp),
            "recall": ratio(tp, tp + fn), "tp": tp, "fp": fp, "fn": fn}


def _json_value(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _finite_or_none(value)
    if isinstance(value, float | np.floating):
        return _finite_or_none(float(value))
    if isinstance(value, np.integer):
        return int(value)
    return value


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    model, config = _load_calibration(args.calibration)
    args.format = _resolve_format(args, config)
    logits = _resolve_logits(args, config)
    pairs, data_format = _paired_scans(args)
    n_classes = int(model.n_classes_)
    if args.empty_class is not None:
        empty_class = args.empty_class
    elif config is not None and "empty_class" in config:
        empty_class = int(config["empty_class"])
    elif isinstance(model, hcp.HierarchicalConformalClassifier):
        empty_class = int(np.flatnonzero(model.background_)[0])
    else:
        empty_class = data_format.empty_class
    if not 0 <= empty_class < n_classes:
        raise CommandError(f"--empty-class: {empty_class} is outside 0..{n_classes - 1}")
    targets = _target_alpha(model, config, empty_class)
    is_hcp = isinstance(model, hcp.HierarchicalConformalClassifier)

    counts = CoverageCounts(n_classes, empty_class)
    ssc = SSCMetrics(n_classes, empty_class=empty_class)
    geometry = np.zeros(3, dtype=np.int64)  # HCP occupied-vs-empty TP, FP, FN
    load = _PairLoader(data_format, logits)
    for item in tqdm(pairs, desc="evaluating", unit="scan", disable=args.quiet):
        scan_id = item[0]
        probs, labels = load(item)
        rows = _rows_of(scan_id, probs, labels)
        try:
            sets = model.predict_set(rows.rows)
            occupied = model.predict_occupied(rows.rows) if is_hcp else None
        except (ValueError, TypeError) as error:
            raise type(error)(f"scan {scan_id} ({item[1]}): {error}") from None
        counts.update(sets, rows.labels, occupied)
        ssc.update(np.argmax(rows.rows, axis=1), rows.labels)
        if occupied is not None:
            truly = rows.labels != empty_class
            geometry += [np.count_nonzero(occupied & truly),
                         np.count_nonzero(occupied & ~truly),
                         np.count_nonzero(~occupied & truly)]

    names = _class_names(args.format, n_classes)
    ssc_result = ssc.compute()
    class_cov = counts.class_coverage()
    target_cov = 1.0 - targets
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_size = np.where(counts.support > 0,
                             counts.size_by_class / counts.support.astype(np.float64), np.nan)
    table = pd.DataFrame({
        "class": np.arange(n_classes), "name": names, "support": counts.support,
        "target_coverage": target_cov, "coverage": class_cov,
        "gap": np.abs(class_cov - target_cov), "mean_set_size": mean_size,
    })
    if is_hcp:
        table["occupied_recall"] = counts.occupied_recall()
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
    _print_evaluation(summary, table)
    if args.csv:
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.csv, index=False)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        payload = {"summary": _json_value(summary),
                   "classes": {column: _json_value(np.asarray(table[column]))
                               if table[column].dtype.kind == "f" else table[column].tolist()
                               for column in table.columns},
                   "config": config}
        Path(args.json).write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")
    return 0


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
                     f"{geo['precision']:.4f}  recall {geo['recall']:.4f}")
    print("\n".join(lines))
    print(table.to_string(index=False, float_format=lambda value: f"{value:.4f}", na_rep="-"))


# -- demo -----------------------------------------------------------------------------------
def _cmd_demo(args: argparse.Namespace) -> int:
    try:
        from hcp.demo import run_demo
    except ImportError as error:
        raise CommandError(
            f"the demo is not available in this installation (importing hcp.demo.run_demo "
            f"failed: {error})"
        ) from None
    result = run_demo(args.out, quick=args.quick, seed=args.seed, progress=not args.quiet)
    if not args.quiet:
        print(f"demo written to {args.out}")
    del result
    return 0


# -- the parser -----------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line on stderr, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


_CALIBRATE_EXAMPLES = """\
examples:
  # HCP on SemanticKITTI, the paper's lambda protocol, person and bicyclist rare
  hcp calibrate --probs outputs/08 --labels sequences/08/voxels --format semantickitti \\
      --method hcp --lambda 0.86 --rare-classes person,bicyclist --out calib/hcp.json
  # class-conditional CP, one alpha for every class, logits stored as .npy
  hcp calibrate --probs outputs --labels labels --format npy --method cccp --alpha 0.1 \\
      --logits --out calib/cccp.json
  # the same HCP calibration on a running Dask cluster (same thresholds, hcp[dask] needed)
  hcp calibrate --probs outputs/08 --labels sequences/08/voxels --format semantickitti \
      --method hcp --lambda 0.86 --rare-classes person,bicyclist --out calib/hcp.json \
      --dask-scheduler tcp://10.0.0.5:8786

The sidecar <out stem>.config.json records the method, the alpha protocol, the resolved
per-class alpha, the occupied-alpha rule, (for scp with --lambda) SCP's single alpha and the
engine (one process, or Dask).
"""

_PREDICT_EXAMPLES = """\
examples:
  hcp predict --calibration calib/hcp.json --probs outputs/08 --out sets/08
  hcp predict --calibration calib/cccp.json --probs outputs --format npy --logits --out sets

Writes <id>_sets.npy (uint32 grid, bit k set = class k in the set) and, for HCP,
<id>_occupied.npy (bool grid). Read them back with hcp.occ.unpack_sets(np.load(path), K).
--format and --logits default to what the calibration's sidecar recorded.
"""

_EVALUATE_EXAMPLES = """\
examples:
  hcp evaluate --calibration calib/hcp.json --probs outputs/08 --labels sequences/08/voxels \\
      --csv report/hcp.csv --json report/hcp.json
"""

_DEMO_EXAMPLES = """\
examples:
  hcp demo --out demo_out --quick        # under a minute
  hcp demo --out demo_out --seed 1       # the full demo, a few minutes
"""


def build_parser() -> argparse.ArgumentParser:
    """The ``hcp`` argument parser (subcommands calibrate, predict, evaluate, demo).

    Examples
    --------
    >>> build_parser().parse_args(["demo", "--out", "d", "--quick"]).quick
    True
    """
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--verbose", action="store_true",
                        help="show the full traceback on errors")
    common.add_argument("--quiet", action="store_true",
                        help="no progress bars or summary lines")

    parser = _Parser(
        prog="hcp",
        description="Conformal prediction sets for semantic occupancy: calibrate SCP, CCCP or "
                    "HCP on folders of per-scan probability volumes, predict and evaluate.",
        epilog="run 'hcp <command> --help' for the options and examples of each command",
    )
    parser.add_argument("--version", action="version", version=f"hcp {hcp.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="command")
    raw = argparse.RawDescriptionHelpFormatter

    def data_options(sub: argparse.ArgumentParser, *, labels: bool, format_required: bool):
        sub.add_argument("--probs", required=True, metavar="DIR",
                         help="folder of (K, X, Y, Z) probability files, one per scan "
                              "(.npy, or .npz with 'probs' or 'logits')")
        if labels:
            sub.add_argument("--labels", required=True, metavar="DIR",
                             help="folder of label files (same scan ids as --probs)")
        sub.add_argument("--format", choices=sorted(FORMATS), required=format_required,
                         help="label format: semantickitti/kitti360 .label (+ .invalid beside "
                              "it), nuscenes <scene>/<token>/labels.npz (probs "
                              "<scene>/<token>.npy), npy (.npy arrays, 255 = ignore)")
        sub.add_argument("--prob-pattern", metavar="GLOB",
                         help="glob of the probability files (default *.npy, else *.npz)")
        sub.add_argument("--logits", action="store_true",
                         help="the files hold logits: apply a softmax over classes")

    calibrate = commands.add_parser(
        "calibrate", parents=[common], formatter_class=raw, epilog=_CALIBRATE_EXAMPLES,
        help="calibrate SCP, CCCP or HCP on labelled scans",
        description="Calibrate a conformal classifier on paired probability and label scans, "
                    "exactly, one scan in memory at a time.",
    )
    data_options(calibrate, labels=True, format_required=True)
    calibrate.add_argument("--method", choices=METHODS, required=True,
                           help="scp: split CP, cccp: class-conditional CP, hcp: hierarchical")
    level = calibrate.add_mutually_exclusive_group(required=True)
    level.add_argument("--alpha", metavar="A", help="one target error rate in (0, 1)")
    level.add_argument("--lambda", dest="scale", metavar="L",
                       help="per-class alpha_y = L x argmax error rate of class y, measured on "
                            "the calibration scans (the paper uses 0.86)")
    calibrate.add_argument("--rare-classes", metavar="LIST",
                           help="hcp: rare classes, indices or names (e.g. 6,7)")
    calibrate.add_argument("--occupied-alpha", metavar="A|even",
                           help="hcp: occupied error rate of the rare classes (default 0.1), "
                                "or 'even' (1 - alpha_o = sqrt(1 - alpha_y))")
    calibrate.add_argument("--geometric-score", choices=GEOMETRIC_SCORE_NAMES,
                           help="hcp: geometric score (default kl)")
    calibrate.add_argument("--epsilon", type=float, metavar="E",
                           help="hcp: epsilon of the kl reference (default 1e-3)")
    calibrate.add_argument("--empty-class", type=int, metavar="N",
                           help="index of the empty class (default: the format's, 0 or 17)")
    calibrate.add_argument("--out", default="calib.json", metavar="FILE",
                           help="calibration JSON to write (default calib.json)")
    engine = calibrate.add_mutually_exclusive_group()
    engine.add_argument("--dask-local", type=int, metavar="N",
                        help="calibrate on a local Dask cluster of N worker processes "
                             "(needs hcp[dask]); same thresholds as without")
    engine.add_argument("--dask-scheduler", metavar="ADDRESS",
                        help="calibrate on a running Dask cluster, e.g. tcp://10.0.0.5:8786; "
                             "the workers must read the same paths")
    calibrate.set_defaults(run=_cmd_calibrate)

    predict = commands.add_parser(
        "predict", parents=[common], formatter_class=raw, epilog=_PREDICT_EXAMPLES,
        help="write per-scan prediction sets", description="Write each scan's prediction sets.",
    )
    predict.add_argument("--calibration", required=True, metavar="FILE",
                         help="calibration JSON from 'hcp calibrate'")
    data_options(predict, labels=False, format_required=False)
    predict.add_argument("--out", required=True, metavar="DIR", help="output folder")
    predict.set_defaults(run=_cmd_predict)

    evaluate = commands.add_parser(
        "evaluate", parents=[common], formatter_class=raw, epilog=_EVALUATE_EXAMPLES,
        help="coverage, set size and SSC metrics on labelled scans",
        description="Stream labelled scans and report CovGap, AvgSize, per-class coverage, "
                    "occupied recall (HCP) and SSC IoU / mIoU.",
    )
    evaluate.add_argument("--calibration", required=True, metavar="FILE",
                          help="calibration JSON from 'hcp calibrate'")
    data_options(evaluate, labels=True, format_required=False)
    evaluate.add_argument("--empty-class", type=int, metavar="N",
                          help="index of the empty class (default: from the calibration)")
    evaluate.add_argument("--csv", metavar="FILE", help="write the per-class table as CSV")
    evaluate.add_argument("--json", metavar="FILE", help="write summary and table as JSON")
    evaluate.set_defaults(run=_cmd_evaluate)

    demo = commands.add_parser(
        "demo", parents=[common], formatter_class=raw, epilog=_DEMO_EXAMPLES,
        help="run the end-to-end synthetic demo",
        description="Train and calibrate on a synthetic driving world and write a report.",
    )
    demo.add_argument("--out", required=True, metavar="DIR", help="output folder")
    demo.add_argument("--quick", action="store_true", help="the small, fast configuration")
    demo.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (0)")
    demo.set_defaults(run=_cmd_demo)
    return parser


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hcp`` command line; returns the exit status (0 ok, 2 bad input).

    Examples
    --------
    >>> main(["demo", "--help"])  # doctest: +ELLIPSIS
    usage: hcp demo ...
    0
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    prog = f"hcp {args.command}"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        try:
            status = args.run(args)
        except (CommandError, ValueError, TypeError, OSError) as error:
            if args.verbose:
                raise
            _report_warnings(caught, prog)
            print(f"{prog}: error: {_one_line(error)}", file=sys.stderr)
            return 2
    _report_warnings(caught, prog)
    return status


def _report_warnings(caught: list, prog: str) -> None:
    for record in caught:
        print(f"{prog}: warning: {_one_line(record.message)}", file=sys.stderr)
    caught.clear()
