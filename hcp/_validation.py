"""Input validation shared by every public entry point (one place, as in scikit-learn)."""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

from hcp._param_checks import (  # noqa: F401  (re-exported: one import site for all checks)
    _first_index,
    _is_bool,
    _show,
    check_alpha,
    check_class_alpha,
    check_class_index,
    check_class_set,
    check_flag,
    check_integer,
    check_n_classes,
    check_random_state,
    check_real,
    check_score_params,
    check_sets,
)

#: Row-sum tolerance per input dtype: float16 softmax outputs only carry ~3 decimal digits.
SUM_TOLERANCE = {np.dtype(np.float16): 1e-2, np.dtype(np.float32): 1e-3, np.dtype(np.float64): 1e-6}

#: Row-sum tolerance for float32 rows that hold bfloat16 values (a torch bfloat16 tensor comes in
#: as float32, see :func:`as_numpy`): bfloat16 carries 8 significant bits against float16's 11.
BFLOAT16_SUM_TOLERANCE = 2e-2

_FLOAT_TYPES = (np.float16, np.float32, np.float64)


#: Rows per block of the whole package's numpy work (validation, scoring, set building): a
#: block of float32 rows of 20 classes (~1.3 MB) is still in cache when it is scored right
#: after being checked, and it is also the most rows one BLAS matrix-vector product gets —
#: OpenBLAS runs larger products on several threads, whose wake-up costs milliseconds per call
#: on shared cores (benchmarks/bench_core.py), so row sums stay on the calling thread.
BLOCK_ROWS = 16384


def _row_sums(array: np.ndarray) -> np.ndarray:
    """Row sums in one pass; NaN/inf anywhere in a row make its sum non-finite.

    float32/float64 use a BLAS matrix-vector product with a ones vector (several times faster
    than ``sum(axis=1)`` on short rows), in blocks of :data:`BLOCK_ROWS` rows; its
    rounding error (~K·eps) is far below the tolerance.
    """
    if array.dtype == np.float16:
        return array.sum(axis=1, dtype=np.float32)
    ones = np.ones(array.shape[1], dtype=array.dtype)
    if array.shape[0] <= BLOCK_ROWS:
        return array @ ones
    sums = np.empty(array.shape[0], dtype=array.dtype)
    for start in range(0, array.shape[0], BLOCK_ROWS):
        np.matmul(array[start : start + BLOCK_ROWS], ones,
                  out=sums[start : start + BLOCK_ROWS])
    return sums


_FLOAT16_FINITE_MAX_BITS = 0x7BFF  # bit pattern of the largest finite float16 (65504)
_FLOAT16_SCALE = np.float32(2.0**112)


def _float16_row_sums(bits: np.ndarray) -> np.ndarray:
    """Row sums (float32) of float16 rows given as their bit patterns.

    ``bits << 13`` read as float32 is the float16 value times 2^-112 exactly (subnormals
    included); a BLAS product with a ones vector sums it, in blocks of :data:`BLOCK_ROWS`
    rows — several times faster than numpy's float16 reductions, which convert element by
    element. The sums are exact for non-negative finite rows; a row with a negative entry (the
    sign bit lands in the exponent) or a NaN or infinite one (exponent 31) sums to at least
    2^16, so it fails every row-sum check."""
    n_rows, n_columns = bits.shape
    ones = np.ones(n_columns, dtype=np.float32)
    sums = np.empty(n_rows, dtype=np.float32)
    # one widened block, reused, in the rows' own layout (F for the class planes of a scan)
    shape = (min(BLOCK_ROWS, n_rows), n_columns)
    f_ordered = bits.flags.f_contiguous and not bits.flags.c_contiguous
    widened = np.empty(shape, dtype=np.uint32, order="F" if f_ordered else "C")
    for start in range(0, n_rows, BLOCK_ROWS):
        block = bits[start : start + BLOCK_ROWS]
        work = widened[: block.shape[0]]
        work[...] = block  # a plain cast, then the shift in place
        work <<= 13
        np.matmul(work.view(np.float32), ones, out=sums[start : start + BLOCK_ROWS])
    sums *= _FLOAT16_SCALE
    return sums


def check_calibration_rows(n_rows: int, name: str) -> None:
    """Refuse a calibration on no rows: every threshold would be +inf, every set every label,
    which is never what a caller whose data were all ignored or filtered out meant."""
    if n_rows == 0:
        raise ValueError(f"{name}: no calibration rows (calibration needs at least one row "
                         "with a label; were they all ignored or filtered out?)")


def as_numpy(value: Any, name: str) -> np.ndarray:
    """``value`` as a numpy array: the one place where foreign arrays (torch tensors) come in.

    A torch tensor is detected by duck typing (torch is never imported here). Float tensors of a
    dtype numpy lacks (bfloat16, the float8 types) are widened to float32, which holds each of
    their values exactly.
    """
    if hasattr(value, "detach") and hasattr(value, "numpy"):
        if getattr(getattr(value, "device", None), "type", None) == "meta":
            raise ValueError(f"{name}: a tensor on the 'meta' device holds no values; create "
                             "it on a real device (e.g. 'cpu')")
        tensor = value.detach().cpu()
        try:
            return tensor.numpy()
        except TypeError:
            if not tensor.is_floating_point():
                raise TypeError(
                    f"{name}: tensor dtype {tensor.dtype} has no numpy equivalent"
                ) from None
            return tensor.float().numpy()
    return np.asarray(value)


def as_probability_array(probabilities: Any, name: str = "probabilities") -> np.ndarray:
    """Convert to a ``(n, K)`` float array (no copy for float16/32/64) and check its shape.

    The values are checked by :func:`check_probability_values`; :func:`check_probabilities`
    does both. Torch tensors are accepted (:func:`as_numpy`).
    """
    array = as_numpy(probabilities, name)
    if array.dtype == object or not (
        np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
    ):
        raise TypeError(f"{name}: expected a real-valued array, got dtype {array.dtype}")
    if array.dtype not in _FLOAT_TYPES:
        array = array.astype(np.float64)
    if array.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D array (n, K), got shape {array.shape}")
    if array.shape[1] < 2:
        raise ValueError(f"{name}: expected at least 2 classes, got shape {array.shape}")
    return array


def _rows_hold_bfloat16(rows: np.ndarray) -> np.ndarray:
    """Per row, whether every float32 value is a bfloat16 value (its low 16 bits are zero)."""
    bits = np.ascontiguousarray(rows).view(np.uint32)
    return ~np.any(bits & np.uint32(0xFFFF), axis=1)


_FLOAT16_NEGATIVE_ZERO_BITS = 0x8000


def check_probability_values(block: np.ndarray, name: str = "probabilities", offset: int = 0):
    """Check rows for NaN/inf, negative entries and sums off 1; ``offset`` shifts the row
    numbers in error messages (for blocks of a larger array).

    Whether a row passes depends on that row alone, never on the rows beside it: every
    float16 row is summed the same way (a -0.0 counts as +0.0 rather than sending the block to
    another summation order), and the bfloat16 tolerance applies to each float32 row whose
    own values are all bfloat16 values.
    """
    if block.shape[0] == 0:
        return
    if block.dtype == np.float16:
        bits = block.view(np.uint16)
        if bits.max() > _FLOAT16_FINITE_MAX_BITS:  # a NaN, an infinity, a negative or -0.0
            bits = np.where(bits == _FLOAT16_NEGATIVE_ZERO_BITS, np.uint16(0), bits)
            if bits.max() > _FLOAT16_FINITE_MAX_BITS:
                _refuse_bad_entries(block, None, np.isfinite(block), name, offset)
        _check_row_sums(_float16_row_sums(bits), block, name, offset)
        return
    row_sums = _row_sums(block)
    bad = ~np.isfinite(row_sums)
    if bad.any():  # the first such row with a non-finite entry (else its sum overflowed)
        rows = np.flatnonzero(bad)
        _refuse_bad_entries(block, rows, np.isfinite(block[rows]), name, offset)
    if block.min() < 0:
        _refuse_bad_entries(block, None, None, name, offset)
    _check_row_sums(row_sums, block, name, offset)


def _refuse_bad_entries(block: np.ndarray, rows: np.ndarray | None, finite: np.ndarray | None,
                        name: str, offset: int) -> None:
    """Raise for the first non-finite entry (``finite`` False over ``block[rows]``, or over
    the whole block when ``rows`` is None), else for the most negative one, if any."""
    if finite is not None and not finite.all():
        at = np.unravel_index(_first_index(~finite), finite.shape)
        row = int(at[0]) if rows is None else int(rows[at[0]])
        col = int(at[1])
        raise ValueError(
            f"{name}: non-finite value {block[row, col]} at row {row + offset}, column {col}"
        )
    if rows is not None:
        return
    row, col = (int(i) for i in np.unravel_index(int(np.argmin(block)), block.shape))
    if block[row, col] < 0:
        raise ValueError(
            f"{name}: negative probability {block[row, col]} at row {row + offset}, "
            f"column {col}"
        )


def row_sum_margin(dtype: Any, n_columns: int) -> float:
    """How far a fast row sum (BLAS, in any order) may lie from the exact one: sums within
    this of a tolerance boundary are decided on a sum in one fixed order instead.

    Any order of adding ``K`` non-negative values of sum at most ~2 errs by at most
    ``K · u · 2`` (``u``: the unit roundoff of the accumulation, float32 for float16 and
    float32 rows); twice that covers the fixed-order float64 sum's own error too.
    """
    unit = 2.0**-53 if np.dtype(dtype) == np.float64 else 2.0**-24
    return 4.0 * n_columns * unit


def _ordered_row_sums(rows: np.ndarray) -> np.ndarray:
    """Float64 sums of each row's values added left to right (exact for float16 rows)."""
    total = np.zeros(rows.shape[0], dtype=np.float64)
    for column in range(rows.shape[1]):  # a loop over the K classes, vectorized over rows
        total += rows[:, column]
    return total


def _off_rows(row_sums: np.ndarray, block: np.ndarray, tol: Any) -> np.ndarray:
    """Rows whose sum is off 1 by more than ``tol`` (a scalar, or one per row), each decided
    on its own values: a fast sum near the boundary is replaced by the fixed-order sum, so the
    decision never depends on the summation order BLAS picked for the block (its layout, its
    size, the row's position)."""
    deviation = np.abs(row_sums - 1.0)
    off = deviation > tol
    near = np.abs(deviation - tol) <= row_sum_margin(block.dtype, block.shape[1])
    if near.any():
        rows = np.flatnonzero(near)
        row_tol = tol if np.ndim(tol) == 0 else np.asarray(tol)[rows]
        off[rows] = np.abs(_ordered_row_sums(block[rows]) - 1.0) > row_tol
    return off


def _check_row_sums(row_sums: np.ndarray, block: np.ndarray, name: str, offset: int) -> None:
    tol = np.full(1, SUM_TOLERANCE[block.dtype])
    off = _off_rows(row_sums, block, tol[0])
    if off.any() and block.dtype == np.float32:
        # a row of bfloat16 values (a widened bfloat16 tensor) gets bfloat16's tolerance
        rows = np.flatnonzero(off)
        tol = np.where(_rows_hold_bfloat16(block[rows]), BFLOAT16_SUM_TOLERANCE, tol[0])
        off[rows] = _off_rows(row_sums[rows], block[rows], tol)
        tol = tol[off[rows]]
    if off.any():
        row = _first_index(off)
        raise ValueError(
            f"{name}: row {row + offset} sums to {row_sums[row]:.6g}, expected 1 ± {tol[0]:g}"
        )


def check_probabilities(probabilities: Any, name: str = "probabilities") -> np.ndarray:
    """Validate a ``(n, K)`` array of probability rows and return it without copying.

    float16/32/64 are kept as given (scores are computed in float64 later); other real dtypes
    are converted to float64. Torch tensors are accepted.

    Raises
    ------
    TypeError
        If the input is not numeric.
    ValueError
        Wrong dimensionality, fewer than 2 classes, NaN/inf, negative entries, or a row whose
        sum is off 1 by more than the dtype's tolerance (:data:`SUM_TOLERANCE`).
    """
    array = as_probability_array(probabilities, name)
    check_probability_values(array, name)
    return array


def validated_blocks(
    array: np.ndarray, name: str = "probabilities", block_rows: int = BLOCK_ROWS,
    check: bool = True,
):
    """Yield ``(rows, block)`` slices of a probability array, each checked just before use
    (``check=False`` for an array already checked)."""
    for start in range(0, array.shape[0], block_rows):
        rows = slice(start, min(start + block_rows, array.shape[0]))
        block = array[rows]
        if check:
            check_probability_values(block, name, offset=start)
        yield rows, block


def check_labels(
    labels: Any, n_classes: int, n_rows: int | None = None, name: str = "y"
) -> np.ndarray:
    """Validate integer class labels in ``0..n_classes-1`` and return them as an int64 array."""
    array = as_numpy(labels, name)
    if array.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array of labels, got shape {array.shape}")
    if array.dtype == object and all(
        isinstance(v, numbers.Integral) and not _is_bool(v) for v in array.tolist()
    ):
        # Python ints too large for int64 (e.g. 10**20): check the range on the ints themselves.
        outside = [i for i, v in enumerate(array.tolist()) if not 0 <= v < n_classes]
        if outside:
            raise ValueError(f"{name}: value {array[outside[0]]} at index {outside[0]} is outside "
                             f"0..{n_classes - 1}")
        array = array.astype(np.int64)
    if array.size and not np.issubdtype(array.dtype, np.integer):
        if not (np.issubdtype(array.dtype, np.floating) and np.all(np.isfinite(array))
                and np.all(array == np.round(array))):
            raise TypeError(f"{name}: expected integer class labels, got dtype {array.dtype}")
    if n_rows is not None and array.shape[0] != n_rows:
        raise ValueError(
            f"{name}: has {array.shape[0]} labels but the probabilities have {n_rows} rows"
        )
    if array.size:
        # Checked before any cast, so that a value such as 1e20 is reported as itself.
        out_of_range = (array < 0) | (array >= n_classes)
        if out_of_range.any():
            index = _first_index(out_of_range)
            hint = " (255 = ignore must be masked out before calibration)" if (
                array[index] == 255
            ) else ""
            raise ValueError(
                f"{name}: value {_show(array[index])} at index {index} is outside "
                f"0..{n_classes - 1}{hint}"
            )
    return array.astype(np.int64, copy=False)


def check_estimator_classes(classes: Any, n_columns: int, name: str) -> np.ndarray:
    """Validate a base estimator's ``classes_``: 1-D, distinct, one per probability column."""
    array = as_numpy(classes, "estimator.classes_")
    if array.ndim != 1:
        raise ValueError(f"estimator.classes_: expected a 1-D array, got shape {array.shape}")
    if array.shape[0] != n_columns:
        raise ValueError(
            f"estimator.classes_: has {array.shape[0]} classes but {name} has {n_columns} columns"
        )
    try:
        distinct = np.unique(array)
    except TypeError:
        raise TypeError("estimator.classes_: labels must be mutually comparable") from None
    if distinct.shape[0] != array.shape[0]:
        raise ValueError(f"estimator.classes_: repeated label in {array.tolist()}")
    return array


def map_labels(labels: Any, classes: np.ndarray, n_rows: int, name: str = "y") -> np.ndarray:
    """Column index in ``classes`` (any order, e.g. ``[2, 0, 1]``) of each label, int64."""
    y = as_numpy(labels, name)
    if y.ndim != 1 or y.shape[0] != n_rows:
        raise ValueError(f"{name}: expected {n_rows} labels, got shape {y.shape}")
    if y.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(classes, kind="stable")
    ordered = classes[order]
    try:
        position = np.clip(np.searchsorted(ordered, y), 0, ordered.shape[0] - 1)
        known = ordered[position] == y
    except (TypeError, np.exceptions.DTypePromotionError):
        raise TypeError(
            f"{name}: labels of dtype {y.dtype} cannot be compared with estimator.classes_ "
            f"of dtype {classes.dtype}"
        ) from None
    known = np.asarray(known, dtype=bool)
    if known.shape != y.shape:
        known = np.zeros(y.shape, dtype=bool)
    if not known.all():
        first = _first_index(~known)
        raise ValueError(
            f"{name}: label {_show(y[first])} at index {first} is not among estimator.classes_ "
            f"{classes.tolist()}"
        )
    return order[position].astype(np.int64)
