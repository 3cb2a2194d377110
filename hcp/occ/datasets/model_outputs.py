"""Model output files: per-scan ``(K, X, Y, Z)`` probability volumes, and scan pairing.

A model's outputs are stored one file per scan: a ``.npy`` holding the ``(K, X, Y, Z)``
float16/float32/float64 array (read memory-mapped, so streaming over many scans does not
load them whole), or a ``.npz`` with a ``probs`` or ``logits`` array (or a single array).
:func:`pair_scans` matches those files with the label files of a dataset by scan id.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from hcp.occ.datasets._binary import PathLike, reading
from hcp.occ.grid import softmax

__all__ = ["list_scans", "pair_scans", "read_label_array", "read_probabilities",
           "write_probabilities"]

_FLOAT_DTYPES = (np.float16, np.float32, np.float64)


def _check_volume(array: np.ndarray, source: str) -> None:
    if array.ndim != 4:
        raise ValueError(f"{source}: expected a (K, X, Y, Z) array, got shape {array.shape}")
    if array.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{source}: dtype {array.dtype} is not float16, float32 or float64")


def read_probabilities(
    path: PathLike, *, logits: bool | None = None, mmap: bool = True
) -> np.ndarray:
    """Read one scan's ``(K, X, Y, Z)`` probabilities from a ``.npy`` or ``.npz`` file.

    Parameters
    ----------
    path : path
        ``.npy`` with one array, or ``.npz`` with an array named ``probs`` or ``logits``
        (exactly one of them), or a single array of any name.
    logits : bool or None, default None
        Whether the stored values are logits, to be turned into probabilities with a softmax
        over the class axis. None decides from the ``.npz`` key (``logits`` -> True, anything
        else -> False); a ``.npy`` is then probabilities.
    mmap : bool, default True
        Memory-map a ``.npy`` (read-only) instead of loading it. Ignored for ``.npz`` (zip
        members cannot be mapped) and when a softmax has to be computed.

    Returns
    -------
    ndarray of shape (K, X, Y, Z)
        The stored dtype for probabilities (a read-only memory map for ``.npy`` with
        ``mmap=True``); float32 (float64 for float64 input) after a softmax. Values and row
        sums are not checked here; the conformal estimators check the rows they use.

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> logit_volume = np.zeros((2, 1, 1, 1), dtype=np.float32)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = os.path.join(folder, "000000.npz")
    ...     np.savez(path, logits=logit_volume)
    ...     read_probabilities(path).ravel().tolist()
    [0.5, 0.5]
    """
    file_path = Path(path)
    suffix = file_path.suffix.lower()
    if suffix == ".npy":
        with reading(file_path):
            array = np.load(file_path, mmap_mode="r" if mmap else None, allow_pickle=False)
        is_logits = bool(logits)
    elif suffix == ".npz":
        with reading(file_path), np.load(file_path, allow_pickle=False) as archive:
            names = list(archive.files)
            named = [name for name in ("probs", "logits") if name in names]
            if len(named) == 2:
                raise ValueError(f"{file_path}: holds both 'probs' and 'logits'; keep one")
            if named:
                key = named[0]
            elif len(names) == 1:
                key = names[0]
            else:
                raise ValueError(
                    f"{file_path}: expected an array named 'probs' or 'logits' or a single "
                    f"array, found {sorted(names)}"
                )
            array = archive[key]
        is_logits = (key == "logits") if logits is None else bool(logits)
    else:
        raise ValueError(f"{file_path}: unsupported suffix {suffix!r}, expected .npy or .npz")
    _check_volume(array, str(file_path))
    if is_logits:
        return softmax(array, axis=0)
    return array


def read_label_array(path: PathLike) -> np.ndarray:
    """Read an integer ``(X, Y, Z)`` label volume saved as ``.npy`` (any integer dtype).

    A malformed file (empty, truncated, not numpy, a header claiming more data than the file
    holds) or an array of another shape or dtype is a ``ValueError`` naming the file.

    Examples
    --------
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = os.path.join(folder, "000000.npy")
    ...     np.save(path, np.zeros((2, 1, 1), dtype=np.uint8))
    ...     read_label_array(path).shape
    (2, 1, 1)
    """
    file_path = Path(path)
    with reading(file_path):
        labels = np.load(file_path, allow_pickle=False)
    if labels.ndim != 3 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(
            f"{file_path}: expected an integer (X, Y, Z) label array, got {labels.dtype} of "
            f"shape {labels.shape}"
        )
    return labels


def write_probabilities(path: PathLike, probs: np.ndarray, *, compressed: bool = False) -> None:
    """Write a ``(K, X, Y, Z)`` probability volume for :func:`read_probabilities`.

    A ``.npy`` path stores the array as it is (memory-mappable); a ``.npz`` path stores it
    under the key ``probs`` (zip-compressed with ``compressed=True``).
    """
    array = np.asarray(probs)
    _check_volume(array, "probs")
    file_path = Path(path)
    suffix = file_path.suffix.lower()
    if suffix == ".npy":
        np.save(file_path, array, allow_pickle=False)
    elif suffix == ".npz":
        save = np.savez_compressed if compressed else np.savez
        with open(file_path, "wb") as handle:
            save(handle, probs=array)
    else:
        raise ValueError(f"{file_path}: unsupported suffix {suffix!r}, expected .npy or .npz")


def _default_scan_id(relative: Path) -> str:
    """Scan id of a file: its path under the folder, without the last suffix."""
    return relative.with_suffix("").as_posix()


def list_scans(
    folder: PathLike,
    pattern: str = "*.npy",
    *,
    recursive: bool = False,
    scan_id: Callable[[Path], str] | None = None,
) -> dict[str, Path]:
    """Find the files of a folder and key them by scan id, sorted by id.

    Parameters
    ----------
    folder : path
        Folder to search.
    pattern : str, default ``"*.npy"``
        Glob pattern of the files (e.g. ``"*.label"``, ``"*/*/labels.npz"``).
    recursive : bool, default False
        Match ``pattern`` in every subfolder too (``rglob``).
    scan_id : callable, optional
        Turns a file's path relative to ``folder`` into its scan id. Default: the relative
        path without its last suffix (``"000005.label"`` -> ``"000005"``). For Occ3D's
        ``<scene>/<token>/labels.npz`` use ``lambda p: p.parent.as_posix()``.

    Returns
    -------
    dict of str to Path
        Scan id -> file, in sorted id order.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     for name in ("000005.label", "000000.label", "notes.txt"):
    ...         _ = (Path(folder) / name).write_bytes(b"")
    ...     list(list_scans(folder, "*.label"))
    ['000000', '000005']
    """
    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"folder: {root} is not a directory")
    to_id = scan_id or _default_scan_id
    files = root.rglob(pattern) if recursive else root.glob(pattern)
    found: dict[str, Path] = {}
    for file_path in files:
        if not file_path.is_file():
            continue
        key = to_id(file_path.relative_to(root))
        if key in found:
            raise ValueError(
                f"folder: scan id {key!r} comes from both {found[key]} and {file_path}"
            )
        found[key] = file_path
    return dict(sorted(found.items()))


def pair_scans(
    prob_folder: PathLike,
    label_folder: PathLike,
    *,
    prob_pattern: str = "*.npy",
    label_pattern: str = "*.label",
    recursive: bool = False,
    prob_scan_id: Callable[[Path], str] | None = None,
    label_scan_id: Callable[[Path], str] | None = None,
) -> list[tuple[str, Path, Path]]:
    """Pair probability files with label files by scan id; every id must be in both.

    Returns
    -------
    list of (scan_id, prob_path, label_path)
        Sorted by scan id.

    Raises
    ------
    ValueError
        When the folders do not hold the same scan ids; the message lists the ids without a
        label file and those without a probability file (the first 20 of each).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     for name in ("probs/000000.npy", "labels/000000.label"):
    ...         (Path(folder) / name).parent.mkdir(exist_ok=True)
    ...         _ = (Path(folder) / name).write_bytes(b"")
    ...     [scan for scan, _, _ in pair_scans(Path(folder, "probs"), Path(folder, "labels"))]
    ['000000']
    """
    probs = list_scans(prob_folder, prob_pattern, recursive=recursive, scan_id=prob_scan_id)
    labels = list_scans(label_folder, label_pattern, recursive=recursive, scan_id=label_scan_id)
    without_label = sorted(set(probs) - set(labels))
    without_probs = sorted(set(labels) - set(probs))
    if without_label or without_probs:
        raise ValueError(
            f"prob_folder {prob_folder} and label_folder {label_folder} do not match: "
            f"{len(without_label)} scan(s) without a label file {without_label[:20]}, "
            f"{len(without_probs)} scan(s) without a probability file {without_probs[:20]}"
        )
    return [(key, probs[key], labels[key]) for key in probs]
