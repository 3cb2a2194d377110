"""Finding, pairing and reading the scans: dataset formats, folders, per-scan checks."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import hcp.alpha
from hcp.cli._errors import CommandError
from hcp.occ import LazyScans, grid_to_rows
from hcp.occ.datasets import kitti360, nuscenes, semantickitti
from hcp.occ.datasets.model_outputs import pair_scans, read_label_array, read_probabilities

__all__ = ["FORMATS", "InputStates", "PairLoader", "argmax_error_counts", "check_class_count",
           "check_folder", "class_names", "input_files", "paired_scans", "prob_pattern",
           "rows_of"]


# -- dataset formats ------------------------------------------------------------------------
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
    "npy": _Format("*.npy", read_label_array, 0, None),
}


def class_names(data_format: str | None, n_classes: int) -> list[str]:
    """The format's class names when it has K of them, else ``"0" .. "K-1"``."""
    names = FORMATS[data_format].class_names if data_format in FORMATS else None
    if names is not None and len(names) == n_classes:
        return list(names)
    return [str(k) for k in range(n_classes)]


# -- folders --------------------------------------------------------------------------------
def check_folder(folder: str, option: str) -> Path:
    """``folder`` as a path, or a one-line error naming ``option`` when it is no folder."""
    path = Path(folder)
    if not path.is_dir():
        raise CommandError(f"{option}: folder {path} does not exist")
    return path


def prob_pattern(folder: Path, pattern: str | None, recursive: bool, option: str) -> str:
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


def paired_scans(args: argparse.Namespace) -> tuple[list[tuple[str, Path, Path]], _Format]:
    """``(scan id, probability file, label file)`` of ``--probs`` and ``--labels``, by id."""
    data_format = FORMATS[args.format]
    prob_folder = check_folder(args.probs, "--probs")
    label_folder = check_folder(args.labels, "--labels")
    pattern = prob_pattern(prob_folder, args.prob_pattern, data_format.recursive, "--probs")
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


def input_files(pairs: Sequence[tuple[str, Path, Path]]) -> list[tuple[str, Path]]:
    """``(what, path)`` of every probability and label file of ``pairs`` (outputs must not
    be any of them)."""
    return [(f"the {kind} file of scan {scan_id}", path) for scan_id, probs, labels in pairs
            for kind, path in (("probability", probs), ("label", labels))]


class InputStates:
    """Size, modification time and inode of input files, to refuse a run whose inputs changed
    while it read them (every read of a scan, the λ protocol's and the calibration passes',
    local or on Dask)."""

    def __init__(self, files: Sequence[tuple[str, Path]]):
        self.files = list(files)
        self.states = [self._state(path) for _, path in self.files]

    @staticmethod
    def _state(path: Path) -> tuple[int, int, int, int]:
        info = os.stat(path)
        return info.st_size, info.st_mtime_ns, info.st_ino, info.st_dev

    def check_unchanged(self) -> None:
        for (what, path), state in zip(self.files, self.states, strict=True):
            try:
                now = self._state(path)
            except OSError:
                now = None
            if now != state:
                raise CommandError(
                    f"{what} ({path}) changed while it was being calibrated on; nothing was "
                    "written (run again on inputs that stay unchanged)"
                )


# -- one scan -------------------------------------------------------------------------------
class PairLoader:
    """Load one paired scan, checking that the probabilities and labels fit together and, when
    ``n_classes`` is given, that the scan has that many classes (as the others)."""

    def __init__(self, data_format: _Format, logits: bool, n_classes: int | None = None,
                 source: str = "the first scan"):
        self.data_format = data_format
        self.logits = logits
        self.n_classes = n_classes
        self.source = source

    def __call__(self, item: tuple[str, Path, Path]) -> tuple[np.ndarray, np.ndarray]:
        scan_id, prob_path, label_path = item
        probs = read_probabilities(prob_path, logits=True if self.logits else None)
        check_class_count(scan_id, prob_path, probs, self.n_classes, self.source)
        labels = self.data_format.read_labels(label_path)
        if probs.shape[1:] != labels.shape:
            raise ValueError(
                f"scan {scan_id}: probabilities {prob_path} have grid {probs.shape[1:]} but "
                f"labels {label_path} have shape {labels.shape}"
            )
        return probs, labels


def check_class_count(scan_id: str, prob_path: Path, probs: np.ndarray,
                      n_classes: int | None, source: str) -> None:
    """Refuse a scan whose class count is not ``n_classes`` (checked before its labels are read,
    so that it is reported as that and not as a label out of range)."""
    if n_classes is not None and probs.shape[0] != n_classes:
        raise ValueError(
            f"scan {scan_id}: {prob_path} has {probs.shape[0]} classes, expected {n_classes} "
            f"(as {source})"
        )


def rows_of(scan_id: str, probs: np.ndarray, labels: np.ndarray | None):
    """:func:`hcp.occ.grid_to_rows`, its errors prefixed with the scan id."""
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
        rows = rows_of(scan_id, probs, labels)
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
    if support is None or errors is None:  # set together, by the first scan
        raise CommandError("no scans to calibrate on")
    return support, errors
