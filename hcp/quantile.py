"""The conformal quantile: the one definition every estimator, stream and cluster uses.

For ``n`` calibration scores and error rate ``alpha`` the rank is
``k = ceil((n + 1) * (1 - alpha))``. If ``k > n`` (which includes ``n == 0``) the threshold is
``+inf``; otherwise it is the k-th smallest score. A label is in the prediction set iff its
score is ``<= threshold``.

The rank is computed in exact integer arithmetic on the decimal that ``alpha`` stands for
(the shortest decimal that round-trips to its float64 value, ``repr(alpha)``): ``alpha=0.1``
means exactly 1/10, so ``n = 9`` gives ``k = 9`` and not the ``k = 10`` that a float product
``10 * 0.9000000000000000222`` would round up to on some platforms and dtypes.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Any

import numpy as np

from hcp._array_api import foreign_namespace, sorted_group_counts, sorted_kth_smallest_by_group
from hcp._validation import check_alpha

__all__ = [
    "conformal_rank",
    "conformal_ranks",
    "conformal_quantile",
    "class_conditional_quantiles",
    "kth_smallest_by_group",
    "minimum_calibration_size",
    "coverage_lower_bounds",
]


def _alpha_fraction(alpha: float) -> Fraction:
    return Fraction(repr(float(alpha)))


def conformal_rank(n: int, alpha: float) -> int:
    """Rank ``k = ceil((n + 1)(1 - alpha))`` of the conformal order statistic, computed exactly.

    Parameters
    ----------
    n : int
        Number of calibration scores (``>= 0``).
    alpha : float
        Error rate in (0, 1), read as the decimal ``repr(alpha)`` denotes.

    Returns
    -------
    int
        The rank; a value ``> n`` means the threshold is ``+inf``.

    Examples
    --------
    >>> conformal_rank(9, 0.1), conformal_rank(99, 0.1), conformal_rank(1000, 0.05)
    (9, 90, 951)
    """
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    fraction = 1 - _alpha_fraction(check_alpha(alpha))
    numerator = (int(n) + 1) * fraction.numerator
    return -(-numerator // fraction.denominator)


def conformal_ranks(counts: Any, alphas: Any) -> np.ndarray:
    """Vector of :func:`conformal_rank` for per-group counts and error rates.

    ``alphas`` entries that are NaN give rank 0 (the group is not calibrated).

    Examples
    --------
    >>> conformal_ranks([9, 0, 99], [0.1, 0.1, 0.2]).tolist()
    [9, 1, 80]
    """
    counts = np.asarray(counts, dtype=np.int64)
    alphas = np.broadcast_to(np.asarray(alphas, dtype=np.float64), counts.shape)
    # A loop over groups (classes), never over rows: exact rational arithmetic per group.
    pairs = zip(counts.tolist(), alphas.tolist(), strict=True)
    return np.array(
        [0 if np.isnan(a) else conformal_rank(c, a) for c, a in pairs], dtype=np.int64
    )


def minimum_calibration_size(alpha: float) -> int:
    """Smallest number of calibration scores whose conformal threshold at ``alpha`` is finite.

    ``k = ceil((n + 1)(1 - alpha)) <= n`` holds iff ``(n + 1)(1 - alpha) <= n`` (``n`` is an
    integer), i.e. ``n >= (1 - alpha) / alpha``; computed exactly on the decimal ``alpha``.

    Examples
    --------
    >>> minimum_calibration_size(0.1), minimum_calibration_size(0.05), minimum_calibration_size(0.3)
    (9, 19, 3)
    """
    fraction = _alpha_fraction(check_alpha(alpha))
    ratio = (1 - fraction) / fraction
    return -(-ratio.numerator // ratio.denominator)


def coverage_lower_bounds(counts: Any, alphas: Any, delta: float = 0.05) -> np.ndarray:
    """Calibration-conditional coverage bounds: with probability ``1 - delta`` over the
    calibration data, the coverage of a conformal threshold is at least this.

    With ``n`` exchangeable calibration scores (no ties) and rank ``k = ceil((n + 1)(1 - alpha))
    <= n``, the coverage of the k-th smallest score is ``Beta(k, n + 1 - k)`` distributed (the
    distribution function of the scores, evaluated at their k-th order statistic); the bound is
    its ``delta``-quantile. Ties only raise coverage. A rank above ``n`` gives a threshold of
    ``+inf`` and coverage 1. NaN ``alphas`` give NaN.

    Examples
    --------
    >>> coverage_lower_bounds([99, 5, 1000], [0.1, 0.1, 0.1]).round(3).tolist()
    [0.847, 1.0, 0.884]
    """
    from scipy.stats import beta

    check_alpha(delta, "delta")
    counts = np.asarray(counts, dtype=np.int64)
    alphas = np.broadcast_to(np.asarray(alphas, dtype=np.float64), counts.shape)
    ranks = conformal_ranks(counts, alphas)
    bounds = np.full(counts.shape, np.nan)
    calibrated = ~np.isnan(alphas)
    bounds[calibrated & (ranks > counts)] = 1.0
    finite = calibrated & (ranks <= counts)
    k = ranks[finite]
    bounds[finite] = beta.ppf(delta, k, counts[finite] + 1 - k)
    return bounds


def _as_scores(scores: Any, name: str = "scores") -> np.ndarray:
    array = np.asarray(scores)
    if array.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating) and not np.issubdtype(array.dtype, np.integer):
        raise TypeError(f"{name}: expected real numbers, got dtype {array.dtype}")
    array = array.astype(np.float64, copy=False)
    if array.size and np.isnan(array).any():
        index = int(np.flatnonzero(np.isnan(array))[0])
        raise ValueError(f"{name}: NaN at index {index}")
    return array


def conformal_quantile(scores: Any, alpha: float) -> float:
    """Conformal threshold of ``scores`` at error rate ``alpha``: the k-th smallest or ``+inf``.

    Examples
    --------
    >>> conformal_quantile([0.3, 0.1, 0.2, 0.5], 0.5)  # k = ceil(5 * 0.5) = 3
    0.3
    >>> conformal_quantile([0.3, 0.1], 0.1)  # k = 3 > n
    inf
    """
    values = _as_scores(scores)
    k = conformal_rank(values.shape[0], alpha)
    if k > values.shape[0]:
        return float("inf")
    return float(np.partition(values, k - 1)[k - 1])


def _group_dtype(n_groups: int) -> type:
    # numpy's stable sort is a radix sort for 8/16-bit integers: grouping costs O(n).
    if n_groups <= 256:
        return np.uint8
    if n_groups <= 65536:
        return np.uint16
    return np.int64


def kth_smallest_by_group(
    scores: np.ndarray,
    groups: np.ndarray | None,
    ranks: np.ndarray,
    n_groups: int,
    counts: np.ndarray | None = None,
) -> np.ndarray:
    """k-th smallest score within each group, in one grouping pass.

    Parameters
    ----------
    scores : (m,) float64
        Scores; rows with a negative group are ignored.
    groups : (m,) int or None
        Group of each row in ``0..n_groups-1`` (negative = not used); ``None`` puts every row
        in group 0.
    ranks : (n_groups,) int
        1-based rank wanted per group; a rank above the group's count gives ``+inf``, a rank of 0
        gives NaN (the group is not calibrated).
    n_groups : int
        Number of groups.
    counts : (n_groups,) int, optional
        Rows per group, if the caller has already counted them.

    Returns
    -------
    (n_groups,) float64

    Examples
    --------
    >>> kth_smallest_by_group(np.array([.5, .1, .4, .2]), np.array([0, 1, 0, 1]),
    ...                       np.array([2, 3]), 2).tolist()
    [0.5, inf]

    Scores (and groups) of another Array API namespace — a torch tensor on its device — are
    selected where they live, with the same float64 values.
    """
    if foreign_namespace(scores) is not None:
        if counts is None:
            counts = (np.array([scores.shape[0]] + [0] * (n_groups - 1), dtype=np.int64)
                      if groups is None else sorted_group_counts(groups, n_groups))
        return sorted_kth_smallest_by_group(scores, groups, ranks, n_groups,
                                            np.asarray(counts, dtype=np.int64))
    ranks = np.asarray(ranks, dtype=np.int64)
    result = np.full(n_groups, np.nan)
    if n_groups == 0:
        return result
    if groups is None:
        counts = np.zeros(n_groups, dtype=np.int64)
        counts[0] = scores.shape[0]
    else:
        groups = np.asarray(groups)
        # Counts that add up to every row leave no negative group: no pass to look for one.
        if counts is None or int(np.sum(counts)) != groups.shape[0]:
            used = groups >= 0
            if not used.all():
                scores, groups = scores[used], groups[used]
        if counts is None:
            counts = np.bincount(groups, minlength=n_groups)[:n_groups]
    counts = np.asarray(counts, dtype=np.int64)
    result[ranks > counts] = np.inf
    wanted = np.flatnonzero((ranks >= 1) & (ranks <= counts))
    if wanted.size == 0:
        return result
    if groups is None or n_groups == 1:
        result[0] = np.partition(scores, ranks[0] - 1)[ranks[0] - 1]
        return result
    largest = int(np.argmax(counts))
    if 2 * counts[largest] > scores.shape[0]:
        # One group holds most rows (the empty class of occupancy data): select its score
        # among all rows with the others' set to +inf (ranks never exceed the group's count,
        # so the k-th smallest is one of its own), and group only the remaining rows.
        mine = groups == largest
        if largest in wanted:
            k = ranks[largest] - 1
            result[largest] = np.partition(np.where(mine, scores, np.inf), k)[k]
        wanted = wanted[wanted != largest]
        if wanted.size == 0:
            return result
        others = np.flatnonzero(~mine)
        scores, groups = scores[others], groups[others]
        counts = counts.copy()
        counts[largest] = 0
    order = np.argsort(groups.astype(_group_dtype(n_groups), copy=False), kind="stable")
    grouped = scores[order]
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    # Loop over groups (classes), never rows: each segment is partitioned once.
    for g in wanted:
        segment = grouped[starts[g] : starts[g] + counts[g]]
        result[g] = np.partition(segment, ranks[g] - 1)[ranks[g] - 1]
    return result


def class_conditional_quantiles(
    scores: Any, labels: Any, alpha: Any, n_classes: int
) -> np.ndarray:
    """Per-class conformal thresholds: the rule of :func:`conformal_quantile` within each class.

    Parameters
    ----------
    scores : (n,) array
        Score of each calibration row's true label.
    labels : (n,) int array
        True labels in ``0..n_classes-1``.
    alpha : float or (n_classes,) array
        Error rate per class.
    n_classes : int
        Number of classes K.

    Returns
    -------
    (n_classes,) float64
        ``+inf`` for a class with too few (or no) calibration rows.

    Examples
    --------
    >>> class_conditional_quantiles([.1, .2, .3, .9], [0, 0, 0, 1], 0.25, 3).tolist()
    [0.3, inf, inf]
    """
    from hcp._validation import check_class_alpha, check_labels

    values = _as_scores(scores)
    y = check_labels(labels, n_classes, values.shape[0], name="labels")
    alphas = check_class_alpha(alpha, n_classes)
    counts = np.bincount(y, minlength=n_classes)
    return kth_smallest_by_group(values, y, conformal_ranks(counts, alphas), n_classes)
