"""Building prediction sets from thresholds without a float64 copy of the probabilities.

For the LAC score a label is kept iff ``1 - float64(p) <= t``. That condition is monotone in p
(float64 subtraction rounds monotonically), so for every input dtype there is a smallest
representable value ``p_min(t)`` that passes it, and ``p >= p_min(t)`` in the input's own dtype
decides exactly the same sets in one read of the array. :func:`lac_floors` finds ``p_min`` by a
bisection over the dtype's values in order (their bit patterns read as ordered integers): at
most 16, 32 or 64 halvings for float16, float32 or float64, whatever the threshold — a
threshold of 1.0, reached whenever a calibration probability is below ~1e-16, costs no more
than any other.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp._validation import BLOCK_ROWS

_UNSIGNED = {2: np.uint16, 4: np.uint32, 8: np.uint64}


def ordered_keys(values: np.ndarray) -> np.ndarray:
    """Unsigned integers in the order of the (non-NaN) float values: -inf < ... < -0 < +0 < ...
    < +inf map to consecutive keys (the package's one order-preserving float key: the LAC
    floors' bisection and the streaming radix selection use it)."""
    unsigned = _UNSIGNED[values.dtype.itemsize]
    bits = values.view(unsigned)
    sign = unsigned(1) << unsigned(8 * values.dtype.itemsize - 1)
    return np.where((bits & sign) != 0, ~bits, bits | sign).astype(unsigned, copy=False)


def values_of_keys(keys: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Inverse of :func:`ordered_keys`."""
    unsigned = keys.dtype.type
    sign = unsigned(1) << unsigned(8 * dtype.itemsize - 1)
    bits = np.where((keys & sign) != 0, keys ^ sign, ~keys).astype(unsigned, copy=False)
    return bits.view(dtype)


def _passes(values: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    return 1.0 - values.astype(np.float64) <= thresholds


def lac_floors(thresholds: Any, dtype: Any) -> np.ndarray:
    """Per-class probability floors: for each threshold ``t``, the smallest value ``v`` of
    ``dtype`` (float16, float32 or float64) with ``1 - float64(v) <= t``.

    ``t = +inf`` gives ``-inf`` (every value passes); a ``t`` that not even ``+inf`` passes
    (``t = -inf``) gives ``+inf``, which no finite probability reaches. Exact for every
    threshold, computed by a bisection of at most ``8 * itemsize`` steps over all thresholds at
    once.

    Examples
    --------
    >>> lac_floors([0.25, 1.0], np.float64).tolist()
    [0.75, -1.1102230246251565e-16]
    >>> lac_floors([np.inf, -np.inf], np.float32).tolist()
    [-inf, inf]
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64)):
        raise TypeError(f"dtype: expected float16, float32 or float64, got {dtype}")
    t = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    if t.ndim != 1:
        raise ValueError(f"thresholds: expected a scalar or a 1-D array, got shape {t.shape}")
    if np.isnan(t).any():
        index = int(np.flatnonzero(np.isnan(t))[0])
        raise ValueError(f"thresholds: NaN at index {index}")
    infinities = np.array([-np.inf, np.inf], dtype=dtype)
    low_key, high_key = ordered_keys(infinities)
    # Invariant: the answer lies in [low, high] and ``high`` passes (or nothing passes at all,
    # in which case ``high`` stays at +inf). Keys of NaN lie outside [-inf, +inf]: never probed.
    low = np.full(t.shape, low_key)
    high = np.full(t.shape, high_key)
    one = low.dtype.type(1)
    for _ in range(8 * dtype.itemsize):
        open_ = low < high
        if not open_.any():
            break
        middle = low + (high - low) // low.dtype.type(2)
        passes = _passes(values_of_keys(middle, dtype), t)
        high = np.where(open_ & passes, middle, high)
        low = np.where(open_ & ~passes, middle + one, low)
    return values_of_keys(high, dtype)


def lac_probability_floor(threshold: float, dtype: Any) -> np.floating:
    """Smallest value ``v`` of ``dtype`` with ``1 - float64(v) <= threshold`` (one threshold of
    :func:`lac_floors`).

    Examples
    --------
    >>> float(lac_probability_floor(0.25, np.dtype(np.float64)))
    0.75
    >>> bool(lac_probability_floor(np.inf, np.dtype(np.float32)) == -np.inf)
    True
    """
    return lac_floors(np.array([threshold], dtype=np.float64), dtype)[0]


class FloorComparison:
    """``block >= floors`` per column, for row blocks of one dtype, optionally into ``out``.

    numpy broadcasts a ``(1, K)`` row of floors along rows with an inner loop of length K, which
    is slow for short rows (K = 20: ~2x a contiguous comparison). A C-contiguous block is
    compared instead as one flat array against the floors repeated row after row; the
    comparisons are the same, element for element, so the result is identical. Other layouts
    (strided views, e.g. the rows of a ``(K, V)`` volume's transpose) are broadcast as usual.

    Examples
    --------
    >>> compare = FloorComparison(np.array([0.5, 0.25], dtype=np.float32))
    >>> compare(np.array([[0.5, 0.5], [0.75, 0.125]], dtype=np.float32)).tolist()
    [[True, True], [True, False]]
    """

    def __init__(self, floors: np.ndarray, block_rows: int = BLOCK_ROWS):
        self.floors = np.asarray(floors)
        self.row = self.floors[None, :]
        self.block_rows = block_rows
        self._tiled: np.ndarray | None = None

    def _tile(self, rows: int) -> np.ndarray:
        if self._tiled is None or self._tiled.shape[0] < rows * self.floors.shape[0]:
            self._tiled = np.tile(self.floors, max(rows, self.block_rows))
        return self._tiled[: rows * self.floors.shape[0]]

    def __call__(self, block: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        if out is None:
            out = np.empty(block.shape, dtype=bool)
        if block.dtype != self.floors.dtype or not (
            block.flags.c_contiguous and out.flags.c_contiguous
        ):
            return np.greater_equal(block, self.row, out=out)
        np.greater_equal(block.reshape(-1), self._tile(block.shape[0]), out=out.reshape(-1))
        return out


class RowFill:
    """Set every row of a boolean block to one row ``pattern`` (a flat copy of the pattern
    repeated, for C-contiguous blocks; numpy's broadcast copy of a short row is several times
    slower).

    Examples
    --------
    >>> out = np.zeros((2, 3), dtype=bool)
    >>> RowFill(np.array([True, False, False]))(out).tolist()
    [[True, False, False], [True, False, False]]
    """

    def __init__(self, pattern: np.ndarray, block_rows: int = BLOCK_ROWS):
        self.pattern = np.asarray(pattern, dtype=bool)
        self.block_rows = block_rows
        self._tiled: np.ndarray | None = None

    def __call__(self, out: np.ndarray) -> np.ndarray:
        if not out.flags.c_contiguous:
            out[...] = self.pattern
            return out
        size = out.shape[0] * self.pattern.shape[0]
        if self._tiled is None or self._tiled.shape[0] < size:
            self._tiled = np.tile(self.pattern, max(out.shape[0], self.block_rows))
        out.reshape(-1)[...] = self._tiled[:size]
        return out
