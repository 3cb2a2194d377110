"""Calibration rows kept as class planes and gathered only where a stage needs them.

A voxel scan holds its probabilities as ``K`` class planes, ``(K, V)``. Gathering the kept
voxels' ``(n, K)`` rows moves every kept byte once more, yet the first streaming pass of most
stages needs far less of them: every row's sum (to check it), the ``p_y`` of each row (the
float16 LAC codes of SCP, CCCP and HCP's semantic level) and the full rows of a few voxels only
(HCP's rare classes, or its non-background voxels). :class:`PlaneRows` answers exactly these
from the planes:

* :meth:`PlaneRows.check_values` — the row sums of every voxel, read plane after plane in
  cache-sized blocks straight off the volume; a kept row off ``1 ± tolerance``, or holding a
  negative or non-finite value, sends the rows through the ordinary check, which raises the
  same error as an in-memory ``fit``;
* :meth:`PlaneRows.label_codes` — one gather of ``p_y`` per row;
* ``rows[index]`` — the ``(m, K)`` rows of some kept voxels (one gather per class plane);
* :meth:`PlaneRows.materialize` — all rows, for stages that score every row.

Only float16 planes are kept this way (the storage the docs recommend); the bit-pattern row
sums below are exact conversions of float16 values.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hcp._validation import (
    SUM_TOLERANCE,
    _float16_row_sums,
    check_probability_values,
    row_sum_margin,
)

__all__ = ["PlaneRows", "plane_row_sums", "take_rows"]

#: Below this fraction of kept voxels the kept rows are gathered and checked instead: summing
#: every voxel of the planes then reads more than gathering the few kept ones.
_DENSE_FRACTION = 1.0 / 3.0


def plane_row_sums(planes: np.ndarray) -> np.ndarray:
    """Float32 sums over the class axis of ``(K, V)`` float16 planes, one per voxel.

    The sums of :func:`hcp._validation._float16_row_sums` over the voxels (each value widened
    exactly through its bit pattern, summed by BLAS in blocks). A voxel with a negative entry
    or a NaN or infinite one sums to at least 2^16: far off 1, so every such voxel fails a
    row-sum check.

    Examples
    --------
    >>> planes = np.array([[0.25, 0.5], [0.75, 0.5]], dtype=np.float16)
    >>> plane_row_sums(planes).tolist()
    [1.0, 1.0]
    >>> float(plane_row_sums(-planes)[0]) >= 2**16
    True
    """
    if planes.dtype != np.float16 or planes.ndim != 2:
        raise TypeError(f"planes: expected a (K, V) float16 array, got {planes.dtype} "
                        f"of shape {planes.shape}")
    # the validation's own widening and BLAS sum, over the voxels as F-ordered rows
    return _float16_row_sums(planes.view(np.uint16).T)


class PlaneRows:
    """The rows ``planes[:, index].T`` of ``(K, V)`` float16 class planes, gathered lazily.

    Parameters
    ----------
    planes : ndarray of shape (K, V), float16
        Class planes (e.g. a scan's volume reshaped, possibly a memory map).
    index : ndarray of shape (n,), int64
        The kept voxels, ascending.
    gather : callable, optional
        Returns all rows as an ``(n, K)`` array (the caller may reuse memory across scans);
        by default ``np.take(planes, index, axis=1).T``.

    Examples
    --------
    >>> planes = np.array([[0.25, 0.5, 1.0], [0.75, 0.5, 0.0]], dtype=np.float16)
    >>> rows = PlaneRows(planes, np.array([0, 2]))
    >>> rows.shape, rows[np.array([1])].tolist()
    ((2, 2), [[1.0, 0.0]])
    >>> rows.label_codes(np.array([1, 0])).view(np.float16).tolist()
    [0.75, 1.0]
    """

    def __init__(self, planes: np.ndarray, index: np.ndarray,
                 gather: Callable[[], np.ndarray] | None = None):
        if planes.dtype != np.float16 or planes.ndim != 2:
            raise TypeError(f"planes: expected a (K, V) float16 array, got {planes.dtype} "
                            f"of shape {planes.shape}")
        self.planes, self.index = planes, index
        self.shape = (int(index.shape[0]), int(planes.shape[0]))
        self.dtype = planes.dtype
        self._gather = gather
        self._rows: np.ndarray | None = None

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: np.ndarray) -> np.ndarray:
        """The ``(m, K)`` rows at ``rows`` (an integer or boolean index), F order: one
        gather per class plane, each reading its plane in order."""
        if self._rows is not None:
            return self._rows[rows]
        return np.take(self.planes, self.index[rows], axis=1, mode="clip").T

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        rows = self.materialize()
        if dtype is not None and np.dtype(dtype) != rows.dtype:
            return rows.astype(dtype)
        return rows.copy() if copy else rows

    def materialize(self) -> np.ndarray:
        """All ``(n, K)`` rows (gathered once, then kept)."""
        if self._rows is None:
            self._rows = (self._gather() if self._gather is not None
                          else np.take(self.planes, self.index, axis=1).T)
        return self._rows

    def label_codes(self, labels: np.ndarray) -> np.ndarray:
        """The float16 bit pattern (uint16) of ``p_y`` of each row, ``labels`` in ``0..K-1``."""
        if self._rows is None and self.planes.flags.c_contiguous:
            flat = self.planes.view(np.uint16).reshape(-1)
            position = labels.astype(np.intp)
            position *= self.planes.shape[1]
            position += self.index
            return np.take(flat, position, mode="clip")
        rows = self.materialize()
        return rows[np.arange(rows.shape[0]), labels].view(np.uint16)

    def check_values(self, name: str, offset: int = 0) -> None:
        """Raise like :func:`hcp._validation.check_probability_values` on the rows.

        With at least a third of the voxels kept, the sums of every voxel are read off the
        planes (:func:`plane_row_sums`) and only a row that fails them is looked at as a row;
        with fewer, the kept rows are gathered and checked.
        """
        n_rows, n_voxels = self.shape[0], self.planes.shape[1]
        if n_rows == 0:
            return
        if n_rows < _DENSE_FRACTION * n_voxels or not self.planes.flags.c_contiguous:
            check_probability_values(self.materialize(), name, offset)
            return
        sums = plane_row_sums(self.planes)[self.index]
        sums -= np.float32(1.0)
        tolerance = SUM_TOLERANCE[np.dtype(np.float16)]
        # within the margin of the boundary the ordinary check decides, on the row alone
        if np.any(np.abs(sums) > tolerance - row_sum_margin(np.float16, self.planes.shape[0])):
            # a bad row: the ordinary check finds it and words the error
            check_probability_values(self.materialize(), name, offset)


def take_rows(rows: np.ndarray | PlaneRows, index: np.ndarray) -> np.ndarray:
    """The rows at positions ``index`` (integers) of an ``(n, K)`` array or of
    :class:`PlaneRows`, as an array: ``np.take`` along the rows of a C-ordered array (several
    times faster than fancy indexing, ``rows[index]``, for short rows), along the columns of an
    F-ordered one (the rows of a volume's class planes; the result is F-ordered too).

    Examples
    --------
    >>> take_rows(np.arange(6).reshape(3, 2), np.array([2, 0])).tolist()
    [[4, 5], [0, 1]]
    """
    if isinstance(rows, PlaneRows):
        return rows[index]
    if rows.flags.c_contiguous:
        return np.take(rows, index, axis=0)
    if rows.flags.f_contiguous:  # columns contiguous: gathered column by column
        return np.take(rows.T, index, axis=1).T
    return rows[index]
