"""Grid adapters: turn ``(K, X, Y, Z)`` volumes into calibration rows and back.

A model for semantic occupancy emits one probability (or logit) volume of shape
``(K, X, Y, Z)`` per scan and the dataset gives a label volume of shape ``(X, Y, Z)``. The
conformal core works on ``(n, K)`` rows. :func:`grid_to_rows` keeps the voxels that count
(label not ``ignore_index``, ``valid`` true), remembers their flat C-order indices, and
:func:`rows_to_grid` scatters per-row results (labels, set sizes, packed sets, or whole
``(n, K)`` rows) back into a volume.

One contract for every input, numpy arrays and torch tensors (any device) or other Array API
arrays alike, with the same errors: volumes and logits are float16, float32 or float64 (a
tensor may also be bfloat16, which numpy lacks); labels are integers in ``0..K-1`` or
``ignore_index``; ``valid`` is bool; a voxel index given to :func:`rows_to_grid` holds each
voxel at most once, in any order, inside the grid; a fill value must be representable in the
values' dtype exactly. Device inputs give results of their own namespace on their device.
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import numpy as np

from hcp._array_api import (
    device_of,
    foreign_namespace,
    from_numpy,
    namespace_of,
    scatter_rows,
    to_numpy,
)

__all__ = ["GridRows", "PlaneBuffer", "check_labels", "grid_to_rows", "rows_to_grid", "softmax"]

_FLOAT_DTYPES = (np.float16, np.float32, np.float64)


class GridRows(NamedTuple):
    """Rows taken from a voxel volume, with where they came from.

    Attributes
    ----------
    rows : ndarray of shape (n, K)
        C-contiguous probability rows, one per kept voxel, in flat C order of the grid.
    labels : ndarray of shape (n,) or None
        Labels of the kept voxels (dtype of the input labels), ``None`` when no labels were
        given.
    index : ndarray of shape (n,), int64
        Flat C-order index of each kept voxel in the ``(X, Y, Z)`` grid, increasing; feed it
        to :func:`rows_to_grid` to put per-row values back.
    """

    rows: np.ndarray
    labels: np.ndarray | None
    index: np.ndarray  # type: ignore[assignment]  # a field named like tuple.index


def softmax(logits: np.ndarray, axis: int = 0) -> np.ndarray:
    """Turn logits into probabilities along ``axis``, without overflow.

    The maximum along ``axis`` is subtracted before exponentiating, so any finite logits
    work. float16 and float32 inputs are computed and returned in float32, float64 in
    float64 (float16 arithmetic would lose too much for small probabilities).

    Parameters
    ----------
    logits : ndarray of floats
        Finite logits; the class axis is ``axis`` (0 for ``(K, X, Y, Z)`` volumes, -1 for
        ``(n, K)`` rows).
    axis : int, default 0
        The class axis.

    Returns
    -------
    ndarray
        Probabilities of the same shape, summing to 1 along ``axis``.

    Examples
    --------
    >>> import numpy as np
    >>> p = softmax(np.array([[0.0, 1000.0], [0.0, 1000.0]]), axis=0)
    >>> p.tolist()
    [[0.5, 0.5], [0.5, 0.5]]
    >>> softmax(np.array([[0.0, np.log(3.0)]]), axis=1).round(3).tolist()
    [[0.25, 0.75]]
    """
    xp = foreign_namespace(logits)
    array = np.asarray(logits) if xp is None else logits
    _check_float_dtype(array.dtype, xp, "logits")
    if len(array.shape) == 0:
        raise ValueError("logits: expected at least one dimension, got a scalar")
    return _softmax(array, axis, np if xp is None else xp)


def _softmax(array: Any, axis: int, xp: Any) -> Any:
    """The softmax of :func:`softmax` in namespace ``xp`` (numpy or another Array API one):
    float64 work for float64 input, float32 otherwise; the same operations in the same order
    in every namespace."""
    work = xp.float64 if array.dtype == xp.float64 else xp.float32
    out = xp.astype(array, work, copy=True) if xp is not np else array.astype(work, copy=True)
    out -= xp.max(out, axis=axis, keepdims=True)
    out = np.exp(out, out=out) if xp is np else xp.exp(out)
    out /= xp.sum(out, axis=axis, keepdims=True)
    return out


#: The floating dtypes of every input: float16/32/64, and torch's bfloat16 (a tensor only;
#: numpy has no such dtype).
_DTYPE_NAMES = "float16, float32, float64 or (tensors) bfloat16"


def _check_float_dtype(dtype: Any, xp: Any, name: str) -> None:
    """Refuse a dtype outside :data:`_DTYPE_NAMES`, with the same message in every namespace."""
    if xp is None:
        allowed = dtype in _FLOAT_DTYPES
    else:
        allowed = any(hasattr(xp, kind) and dtype == getattr(xp, kind)
                      for kind in ("float16", "float32", "float64")) or (
            str(dtype) == "torch.bfloat16")
    if not allowed:
        raise TypeError(f"{name}: dtype {dtype} is not {_DTYPE_NAMES}")


def _check_volume(probs: Any, name: str, xp: Any = None) -> Any:
    """A ``(K, X, Y, Z)`` volume of a floating dtype (numpy, or an array of namespace ``xp``)."""
    array = np.asarray(probs) if xp is None else probs
    shape = tuple(array.shape)
    if len(shape) != 4:
        raise ValueError(f"{name}: expected shape (K, X, Y, Z), got {shape}")
    _check_float_dtype(array.dtype, xp, name)
    if shape[0] < 1:
        raise ValueError(f"{name}: class axis has length 0 in shape {shape}")
    return array


def _first_position(mask: np.ndarray) -> tuple[int, ...]:
    """Grid position of the first true entry of ``mask`` (C order)."""
    flat = int(np.argmax(mask.reshape(-1)))
    return tuple(int(i) for i in np.unravel_index(flat, mask.shape))


def check_labels(labels: np.ndarray, n_classes: int, ignore_index: int | None, name: str) -> None:
    """Raise unless ``labels`` is integer with values in ``0..n_classes-1`` or ``ignore_index``.

    Parameters
    ----------
    labels : ndarray of integers
        Labels of any shape.
    n_classes : int
        Number of classes K.
    ignore_index : int or None
        The one value outside ``0..K-1`` that is allowed (None: none is).
    name : str
        Argument name used in error messages.

    Examples
    --------
    >>> import numpy as np
    >>> check_labels(np.array([0, 1, 255]), 2, 255, "labels")
    >>> check_labels(np.array([0, 7]), 2, 255, "labels")
    Traceback (most recent call last):
    ...
    ValueError: labels: value 7 at position (1,) is outside 0..1 (and is not ignore_index 255)
    """
    if not np.issubdtype(labels.dtype, np.integer):
        raise TypeError(f"{name}: dtype {labels.dtype} is not an integer type")
    if labels.size == 0:
        return
    bad = (labels < 0) | (labels >= n_classes)
    if ignore_index is not None:
        bad &= labels != ignore_index
    if bad.any():
        position = _first_position(bad)
        suffix = f" (and is not ignore_index {ignore_index})" if ignore_index is not None else ""
        raise ValueError(
            f"{name}: value {int(labels[position])} at position {position} is outside "
            f"0..{n_classes - 1}{suffix}"
        )


def grid_to_rows(
    probs: np.ndarray,
    labels: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    *,
    logits: bool = False,
    ignore_index: int = 255,
    order: str = "C",
) -> GridRows:
    """Turn a ``(K, X, Y, Z)`` volume into ``(n, K)`` rows of the voxels that count.

    A voxel is kept when its label is not ``ignore_index`` (if ``labels`` is given) and
    ``valid`` is true there (if ``valid`` is given). The kept voxels are gathered with one
    strided copy straight into C-ordered rows (no per-class loop, no full-volume transpose),
    so the cost is proportional to the kept voxels. With ``logits=True`` the softmax is
    applied to the kept rows only.

    Parameters
    ----------
    probs : ndarray of shape (K, X, Y, Z), float16/32/64 (a tensor: also bfloat16)
        Probabilities (or logits with ``logits=True``); may be a memory map. Row sums are not
        checked here, the conformal estimators check them.
    labels : ndarray of shape (X, Y, Z), integer, optional
        Class per voxel, ``0..K-1`` or ``ignore_index``. Every voxel is checked, including
        invalid ones.
    valid : ndarray of shape (X, Y, Z), bool, optional
        False marks voxels to drop (e.g. SemanticKITTI ``.invalid`` inverted, Occ3D's camera
        mask).
    logits : bool, default False
        Treat ``probs`` as logits and return softmax rows (float32, or float64 for float64
        input).
    ignore_index : int, default 255
        Label value of voxels that are never calibrated on nor scored.
    order : {"C", "F"}, default "C"
        Memory layout of the rows. ``"F"`` gives the transpose of a C-contiguous ``(K, n)``
        array: the kept voxels are gathered one class plane at a time, which reads the volume
        in order and costs about 30 % less than gathering whole rows. The values are the
        same either way (with ``logits=True`` the softmax is taken on C-ordered rows).

    Returns
    -------
    GridRows
        ``(rows, labels, index)``: rows ``(n, K)`` in the input dtype (probabilities) or the
        softmax dtype (logits), labels ``(n,)`` or None, flat indices ``(n,)`` int64.

    Examples
    --------
    >>> import numpy as np
    >>> probs = np.zeros((2, 1, 1, 3), dtype=np.float32)
    >>> probs[0] = 0.25
    >>> probs[1] = 0.75
    >>> labels = np.array([[[1, 255, 0]]], dtype=np.uint8)
    >>> rows, kept_labels, index = grid_to_rows(probs, labels)
    >>> rows.tolist(), kept_labels.tolist(), index.tolist()
    ([[0.25, 0.75], [0.25, 0.75]], [1, 0], [0, 2])

    A torch tensor volume (any device) or another Array API array gives rows, labels and
    index of its own namespace on its device (with ``logits=True`` the softmax is the
    device's, whose ``exp`` may differ from numpy's in the last bit).
    """
    if order not in ("C", "F"):
        raise ValueError(f"order: expected 'C' or 'F', got {order!r}")
    return _grid_to_rows(probs, labels, valid, logits, ignore_index, order, None)


class PlaneBuffer:
    """Memory reused for the F-ordered rows of one scan after another.

    A fresh array of tens of MB per scan is mapped anew by the allocator and costs a page
    fault per 4 KiB on first write (about a quarter of a gather's time); reused memory does
    not. The rows of a scan are overwritten when the next scan is gathered into the buffer.
    """

    def __init__(self) -> None:
        self.memory: np.ndarray | None = None

    def take(self, columns: np.ndarray, index: np.ndarray) -> np.ndarray:
        """``np.take(columns, index, axis=1)`` as a C-contiguous ``(K, n)`` view of the buffer."""
        size = columns.shape[0] * index.shape[0]
        if self.memory is None or self.memory.dtype != columns.dtype or self.memory.size < size:
            self.memory = np.empty(size, dtype=columns.dtype)
        out = self.memory[:size].reshape(columns.shape[0], index.shape[0])
        # The indices are in range; mode="clip" spares numpy's buffered copy that "raise" makes.
        return np.take(columns, index, axis=1, out=out, mode="clip")


class _KeptVoxels(NamedTuple):
    columns: Any  # (K, V) class planes of the volume
    voxels: Any  # (n,) int64 flat indices of the kept voxels, ascending
    labels: Any  # (n,) their labels, or None
    everything: bool  # every voxel is kept


def _in_namespace(value: Any, xp: Any, device: Any) -> Any:
    """``value`` as an array of the volume's namespace (numpy: ``np.asarray``)."""
    if xp is None:
        return np.asarray(value)
    return value if foreign_namespace(value) is not None else from_numpy(
        np.asarray(value), xp, device)


def _kept_voxels(probs: Any, labels: Any, valid: Any, ignore_index: int) -> _KeptVoxels:
    """The checked volume's class planes and the voxels :func:`grid_to_rows` keeps, in the
    volume's namespace (numpy, or an Array API array on its device): one contract for both."""
    xp = foreign_namespace(probs)
    volume = _check_volume(probs, "probs", xp)
    space = namespace_of(volume)
    device = None if xp is None else device_of(volume)
    n_classes, grid_shape = int(volume.shape[0]), tuple(volume.shape[1:])
    n_voxels = int(np.prod(grid_shape))

    keep = None
    flat_labels = None
    if labels is not None:
        label_array = _in_namespace(labels, xp, device)
        if tuple(label_array.shape) != grid_shape:
            raise ValueError(
                f"labels: shape {tuple(label_array.shape)} does not match the grid "
                f"{grid_shape} of probs {tuple(volume.shape)}"
            )
        if xp is None:
            check_labels(label_array, n_classes, ignore_index, "labels")
        else:
            if not xp.isdtype(label_array.dtype, "integral"):
                raise TypeError(f"labels: dtype {label_array.dtype} is not an integer type")
            bad = (((label_array < 0) | (label_array >= n_classes))
                   & (label_array != ignore_index))
            if bool(xp.any(bad)):  # the numpy check names the first bad voxel
                check_labels(to_numpy(label_array), n_classes, ignore_index, "labels")
        flat_labels = space.reshape(label_array, (n_voxels,))
        keep = flat_labels != ignore_index
    if valid is not None:
        valid_array = _in_namespace(valid, xp, device)
        if valid_array.dtype != space.bool:
            raise TypeError(f"valid: dtype {valid_array.dtype} is not bool")
        if tuple(valid_array.shape) != grid_shape:
            raise ValueError(
                f"valid: shape {tuple(valid_array.shape)} does not match the grid "
                f"{grid_shape} of probs {tuple(volume.shape)}"
            )
        flat_valid = space.reshape(valid_array, (n_voxels,))
        keep = flat_valid if keep is None else (keep & flat_valid)

    if keep is None:
        index = space.arange(n_voxels, dtype=space.int64, device=device)
    elif xp is None:
        index = np.flatnonzero(keep).astype(np.int64, copy=False)  # numpy's fastest nonzero
    else:
        index = xp.astype(xp.nonzero(keep)[0], xp.int64)
    kept_labels = None if flat_labels is None else space.take(flat_labels, index)
    columns = space.reshape(volume, (n_classes, n_voxels))
    return _KeptVoxels(columns, index, kept_labels, keep is None)


def _grid_to_rows(probs: Any, labels: Any, valid: Any, logits: bool, ignore_index: int,
                  order: str, buffer: PlaneBuffer | None) -> GridRows:
    """:func:`grid_to_rows`; numpy F-ordered rows go into ``buffer`` if given."""
    columns, index, kept_labels, everything = _kept_voxels(probs, labels, valid, ignore_index)
    xp = foreign_namespace(columns)
    if xp is not None:  # one gather of the kept voxels where the volume lives
        rows = xp.take(xp.permute_dims(columns, (1, 0)), index, axis=0)
        return GridRows(_softmax(rows, 1, xp) if logits else rows, kept_labels, index)
    # (K, V) -> (V, K) is a free view; fancy indexing on its first axis gathers the kept
    # voxels straight into a C-contiguous (n, K) block: one pass over the kept bytes.
    if order == "F" and not logits:
        # One gather per class plane, each reading the plane in order.
        if buffer is not None:
            rows = buffer.take(columns, index).T
        else:
            rows = (np.take(columns, index, axis=1) if not everything
                    else np.array(columns)).T
    else:
        rows = columns.T[index] if not everything else np.ascontiguousarray(columns.T)
    if logits:
        rows = _softmax(rows, 1, np)
        if order == "F":
            rows = np.asfortranarray(rows)
    return GridRows(rows, kept_labels, index)


def _exact_fill(fill: float | int, dtype: np.dtype) -> np.generic:
    """``fill`` converted to ``dtype``, or ValueError when the conversion would change it."""
    fill_array = np.asarray(fill)
    if fill_array.ndim != 0:
        raise ValueError(f"fill: expected a scalar, got shape {fill_array.shape}")
    if np.issubdtype(dtype, np.floating) and np.isnan(fill_array.astype(np.float64)):
        return cast(np.generic, np.asarray(np.nan, dtype=dtype)[()])
    if not np.isfinite(fill_array.astype(np.float64)) and not np.issubdtype(dtype, np.floating):
        raise ValueError(f"fill: {fill!r} is not representable in dtype {dtype}")
    with np.errstate(all="ignore"):
        converted = fill_array.astype(dtype)
    if converted.astype(np.float64) != fill_array.astype(np.float64):
        raise ValueError(f"fill: {fill!r} is not representable in dtype {dtype}")
    return cast(np.generic, converted[()])


def rows_to_grid(
    values: np.ndarray,
    index: np.ndarray,
    grid_shape: tuple[int, ...],
    fill: float | int = 0,
) -> np.ndarray:
    """Scatter per-row values back into a voxel grid (the inverse of :func:`grid_to_rows`).

    Parameters
    ----------
    values : ndarray of shape (n,) or (n, K)
        One value per row (a label, a set size, a packed set, ...) or one row of K values.
    index : ndarray of shape (n,), integer
        Flat C-order voxel indices in ``0..X*Y*Z-1``, each at most once, in any order (as
        returned by :func:`grid_to_rows`: increasing). The same contract for numpy and for
        device arrays.
    grid_shape : tuple of int
        The ``(X, Y, Z)`` grid shape.
    fill : scalar, default 0
        Value of the voxels no row maps to; must be representable in ``values.dtype``
        exactly (e.g. 255 for uint8, NaN only for floats).

    Returns
    -------
    ndarray
        ``grid_shape`` for 1-D values, ``(K, *grid_shape)`` for ``(n, K)`` values, in the
        dtype of ``values``.

    Examples
    --------
    >>> import numpy as np
    >>> rows_to_grid(np.array([7, 9], dtype=np.uint8), np.array([0, 2]), (1, 3), fill=255)
    array([[  7, 255,   9]], dtype=uint8)
    >>> rows_to_grid(np.array([[0.1, 0.9]]), np.array([1]), (2,), fill=0.0).tolist()
    [[0.0, 0.1], [0.0, 0.9]]

    Device values (a torch tensor, …) give a grid of their namespace on their device.
    """
    xp = foreign_namespace(values)
    value_array = np.asarray(values) if xp is None else values
    space = namespace_of(value_array)
    device = None if xp is None else device_of(values)
    index_array = _in_namespace(index, xp, device)
    shape = tuple(int(s) for s in grid_shape)
    if any(s < 0 for s in shape):
        raise ValueError(f"grid_shape: negative extent in {shape}")
    n_voxels = int(np.prod(shape))
    value_shape = tuple(value_array.shape)
    if len(value_shape) not in (1, 2):
        raise ValueError(f"values: expected shape (n,) or (n, K), got {value_shape}")
    if len(index_array.shape) != 1 or not space.isdtype(index_array.dtype, "integral"):
        raise TypeError(
            f"index: expected a 1-D integer array, got shape {tuple(index_array.shape)} "
            f"and dtype {index_array.dtype}"
        )
    if index_array.shape[0] != value_shape[0]:
        raise ValueError(
            f"index: length {index_array.shape[0]} does not match values' "
            f"{value_shape[0]} rows"
        )
    index_array, value_array = _unique_index(index_array, value_array, n_voxels, shape, space)
    fill_value = _exact_fill(fill, np.dtype(to_numpy(value_array[0:0, ...]).dtype) if xp is not None
                             else value_array.dtype)
    if xp is None:  # numpy: C-ordered (K, X, Y, Z) grids written in place
        if len(value_shape) == 1:
            out = np.full(n_voxels, fill_value, dtype=value_array.dtype)
            out[index_array] = value_array
            return out.reshape(shape)
        out = np.full((value_shape[1], n_voxels), fill_value, dtype=value_array.dtype)
        out[:, index_array] = value_array.T
        return out.reshape((value_shape[1], *shape))
    grid = xp.full((n_voxels,) + value_shape[1:], fill_value.item(), dtype=values.dtype,
                   device=device)
    grid = scatter_rows(grid, index_array, value_array, xp)
    if len(value_shape) == 1:
        return xp.reshape(grid, shape)
    return xp.reshape(xp.permute_dims(grid, (1, 0)), (value_shape[1], *shape))


def _unique_index(index: Any, values: Any, n_voxels: int, shape: tuple[int, ...],
                  space: Any) -> tuple[Any, Any]:
    """Check the contract of a voxel index (numpy or any namespace alike): every entry in
    ``0..n_voxels-1`` and no entry twice, in any order. Returns the index and the values
    in increasing index order (unchanged when already increasing, as from
    :func:`grid_to_rows`)."""
    if index.shape[0] == 0:
        return index, values
    outside = (index < 0) | (index >= n_voxels)
    if bool(space.any(outside)):
        at = int(space.argmax(space.astype(outside, space.int8)))
        raise ValueError(
            f"index: value {int(index[at])} at position {at} is outside "
            f"0..{n_voxels - 1} for grid {shape}"
        )
    if bool(space.all(index[1:] > index[:-1])):
        return index, values
    order = space.argsort(index, stable=True)
    index = space.take(index, order)
    if bool(space.any(index[1:] == index[:-1])):
        raise ValueError("index: contains duplicate voxel indices")
    return index, space.take(values, order, axis=0)
