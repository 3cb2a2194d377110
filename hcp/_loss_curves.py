"""Loss curves of conformal risk control: one curve per calibration sample, exact sums.

:class:`LossCurves` holds the loss of each calibration sample at each candidate threshold
(a matrix, miss shares or miss counts), in the exact arithmetic :mod:`hcp.risk` decides with;
:func:`check_thresholds` checks a threshold grid.
"""

from __future__ import annotations

import math
import numbers
from fractions import Fraction
from typing import Any

import numpy as np

from hcp._validation import check_real

__all__ = ["LossCurves", "check_thresholds"]

_UNIT = 2.0**-53  # unit roundoff of float64


def _decimal(value: float) -> Fraction:
    """The decimal a float stands for (``0.1`` is exactly 1/10), as in :mod:`hcp.quantile`."""
    return Fraction(repr(float(value)))


def _round_up(value: float, digits: int = 4) -> float:
    """``value`` rounded up to ``digits`` significant digits (for messages that promise)."""
    if value <= 0 or not math.isfinite(value):
        return value
    scale = 10.0 ** (digits - 1 - math.floor(math.log10(value)))
    return math.ceil(value * scale * (1 - 1e-15)) / scale


def _as_real_array(value: Any, name: str, ndim: int) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype == np.bool_ or not (
        np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
    ):
        raise TypeError(f"{name}: expected real numbers, got dtype {array.dtype}")
    if array.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {array.shape}")
    return array.astype(np.float64, copy=False)


def check_thresholds(thresholds: Any, name: str = "thresholds") -> np.ndarray:
    """Validated float64 thresholds: 1-D, at least one, no NaN, strictly increasing."""
    values = _as_real_array(thresholds, name, 1)
    if values.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one threshold, got none")
    if np.isnan(values).any():
        raise ValueError(f"{name}: NaN at position {int(np.flatnonzero(np.isnan(values))[0])}")
    steps = np.diff(values)
    if (steps <= 0).any():
        j = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(
            f"{name}: must be strictly increasing; position {j + 1} is "
            f"{float(values[j + 1])!r} after {float(values[j])!r} at position {j}"
        )
    return values


def _check_bound(bound: Any) -> float:
    return check_real(bound, "bound", low=0, low_open=True)


def _check_losses(losses: Any, thresholds: np.ndarray, bound: float) -> np.ndarray:
    values = _as_real_array(losses, "losses", 2)
    n, m = values.shape
    if n == 0:
        raise ValueError("losses: no samples (expected an (n_samples, n_thresholds) matrix)")
    if m != thresholds.shape[0]:
        raise ValueError(
            f"losses: {m} columns but {thresholds.shape[0]} thresholds; expected one column "
            "per threshold"
        )
    bad = np.isnan(values)
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])
        raise ValueError(f"losses: NaN at sample {i}, threshold position {j}")
    outside = (values < 0) | (values > bound)
    if outside.any():
        i, j = (int(k) for k in np.argwhere(outside)[0])
        raise ValueError(
            f"losses: sample {i} has loss {float(values[i, j])!r} at threshold position {j}, "
            f"outside [0, bound={bound!r}]"
        )
    rising = np.diff(values, axis=1) > 0
    if rising.any():
        i, j = (int(k) for k in np.argwhere(rising)[0])
        raise ValueError(
            f"losses: sample {i} increases from {float(values[i, j])!r} at threshold "
            f"{float(thresholds[j])!r} (position {j}) to {float(values[i, j + 1])!r} at "
            f"{float(thresholds[j + 1])!r}; losses must be non-increasing in the threshold"
        )
    return values


class LossCurves:
    """Loss curves of ``n`` exchangeable samples on one increasing grid of thresholds.

    Three storages, one interface: a dense ``(n, m)`` matrix of losses
    (:meth:`from_matrix`), or *miss shares* — the share of a sample's items whose score exceeds
    the threshold, ``L_i(λ) = #{j in sample i : s_j > λ} / n_i`` (0 for a sample without items)
    — kept either as the items' scores, exact at every breakpoint (:meth:`from_miss_shares`),
    or as counts on a grid (:meth:`from_miss_shares` with ``thresholds``,
    :meth:`from_miss_counts`). Curves of the same grid concatenate (:meth:`concatenate`), so a
    stream or a cluster can build them piece by piece. :class:`ConformalRiskControl` reads them
    through :meth:`ConformalRiskControl.fit_curves`.

    Attributes
    ----------
    thresholds : (m,) float64
        Strictly increasing thresholds (a miss share's breakpoints: its distinct finite scores).
    n_samples : int
    n_items : (n,) int64 or None
        Items per sample for miss shares (None for a matrix).
    bound : float
        Largest possible loss (1 for miss shares).

    Examples
    --------
    >>> curves = LossCurves.from_miss_shares([0.2, 0.5, 0.9, 0.4], samples=[0, 0, 0, 2],
    ...                                      n_samples=3)
    >>> curves.thresholds.tolist()
    [0.2, 0.4, 0.5, 0.9]
    >>> curves.losses().round(3).tolist()  # sample 1 has no items: loss 0
    [[0.667, 0.667, 0.333, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]
    """

    def __init__(self, thresholds: np.ndarray, bound: float, *, matrix: np.ndarray | None = None,
                 counts: np.ndarray | None = None, n_items: np.ndarray | None = None,
                 scores: np.ndarray | None = None, offsets: np.ndarray | None = None):
        # Use the constructors: they validate; this stores.
        self.thresholds = thresholds
        self.bound = bound
        self._matrix, self._counts, self.n_items = matrix, counts, n_items
        self._scores, self._offsets = scores, offsets
        if matrix is not None:
            self.n_samples = int(matrix.shape[0])
        else:
            assert n_items is not None
            self.n_samples = int(n_items.shape[0])

    # -- constructors ------------------------------------------------------------------------
    @classmethod
    def from_matrix(cls, losses: Any, thresholds: Any, bound: float = 1.0) -> LossCurves:
        """Curves from an ``(n, m)`` loss matrix, column ``j`` at ``thresholds[j]`` (checked:
        no NaN, inside ``[0, bound]``, non-increasing along each row)."""
        bound = _check_bound(bound)
        grid = check_thresholds(thresholds)
        return cls(grid, bound, matrix=_check_losses(losses, grid, bound))

    @classmethod
    def from_miss_shares(cls, scores: Any, samples: Any, n_samples: int,
                         thresholds: Any = None) -> LossCurves:
        """Miss-share curves from item scores and the sample each item belongs to.

        Parameters
        ----------
        scores : (N,) float
            One score per item; an item is *missed* at threshold ``λ`` when its score exceeds
            ``λ``; ``+inf`` is an item missed at every threshold. NaN is refused.
        samples : (N,) int
            Sample of each item, ``0..n_samples-1``.
        n_samples : int
            Number of samples (those without items have loss 0 everywhere).
        thresholds : (m,) float, optional
            A grid; by default the distinct finite scores (the breakpoints of every curve: the
            exact curves, and the threshold :class:`ConformalRiskControl` picks is the same as
            over all real thresholds whenever it is not below the smallest score).

        Examples
        --------
        >>> c = LossCurves.from_miss_shares([0.3, 0.1], [0, 1], 2, thresholds=[0.0, 0.2, 0.4])
        >>> c.losses().tolist()
        [[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
        """
        from hcp._validation import check_integer

        n_samples = check_integer(n_samples, "n_samples", low=1)
        values = _as_real_array(scores, "scores", 1)
        if np.isnan(values).any():
            raise ValueError(f"scores: NaN at index {int(np.flatnonzero(np.isnan(values))[0])}")
        owners = np.asarray(samples)
        if owners.shape != values.shape or not (
            owners.size == 0 or np.issubdtype(owners.dtype, np.integer)
        ):
            raise ValueError(
                f"samples: expected {values.shape[0]} integer sample indices, got "
                f"{owners.dtype} of shape {owners.shape}"
            )
        owners = owners.astype(np.int64, copy=False)
        outside = (owners < 0) | (owners >= n_samples)
        if outside.any():
            index = int(np.flatnonzero(outside)[0])
            raise ValueError(
                f"samples: value {int(owners[index])} at index {index} is outside "
                f"0..{n_samples - 1}"
            )
        order = np.lexsort((values, owners))
        values, owners = values[order], owners[order]
        n_items = np.bincount(owners, minlength=n_samples).astype(np.int64)
        offsets = np.concatenate(([0], np.cumsum(n_items))).astype(np.int64)
        if thresholds is None:
            grid = np.unique(values[np.isfinite(values)])
            if grid.size == 0:
                raise ValueError(
                    "scores: no finite score, so no breakpoint to place a threshold at (pass "
                    "thresholds)"
                )
            return cls(grid, 1.0, n_items=n_items, scores=values, offsets=offsets)
        grid = check_thresholds(thresholds)
        return cls(grid, 1.0, counts=_grid_misses(values, offsets, grid), n_items=n_items)

    @classmethod
    def from_miss_counts(cls, misses: Any, n_items: Any, thresholds: Any) -> LossCurves:
        """Miss-share curves on a grid from counts: ``misses[i, j]`` of sample ``i``'s
        ``n_items[i]`` items are missed at ``thresholds[j]`` (checked: integers, at most
        ``n_items``, non-increasing along the thresholds).

        Examples
        --------
        >>> LossCurves.from_miss_counts([[2, 1], [0, 0]], [4, 0], [0.5, 0.9]).losses().tolist()
        [[0.5, 0.25], [0.0, 0.0]]
        """
        grid = check_thresholds(thresholds)
        counts = np.asarray(misses)
        sizes = np.asarray(n_items)
        for name, value in (("misses", counts), ("n_items", sizes)):
            if value.size and not np.issubdtype(value.dtype, np.integer):
                raise TypeError(f"{name}: expected integer counts, got dtype {value.dtype}")
        if counts.ndim != 2 or counts.shape[1] != grid.shape[0] or counts.shape[0] == 0:
            raise ValueError(f"misses: expected (n_samples >= 1, {grid.shape[0]}) counts, got "
                             f"shape {counts.shape}")
        if sizes.shape != counts.shape[:1]:
            raise ValueError(f"n_items: expected {counts.shape[0]} counts, got shape "
                             f"{sizes.shape}")
        counts, sizes = counts.astype(np.int64), sizes.astype(np.int64)
        bad = (counts < 0) | (counts > sizes[:, None])
        if bad.any():
            i, j = (int(k) for k in np.argwhere(bad)[0])
            raise ValueError(f"misses: sample {i} misses {counts[i, j]} of its {sizes[i]} items "
                             f"at threshold position {j}")
        rising = np.diff(counts, axis=1) > 0
        if rising.any():
            i, j = (int(k) for k in np.argwhere(rising)[0])
            raise ValueError(f"misses: sample {i} misses more items at position {j + 1} than "
                             f"at {j}; misses must not increase with the threshold")
        return cls(grid, 1.0, counts=counts, n_items=sizes)

    @classmethod
    def concatenate(cls, parts: Any) -> LossCurves:
        """The samples of several curves on the same thresholds, in order.

        Exact breakpoint curves (no grid given) concatenate into the breakpoints of the union.
        """
        parts = list(parts)
        if not parts:
            raise ValueError("parts: no curves to concatenate")
        first = parts[0]
        kinds = {part._kind for part in parts}
        if len(kinds) != 1:
            raise ValueError(f"parts: cannot mix kinds of curves {sorted(kinds)}")
        if first._kind == "scores":
            # each part lays its items out sample by sample: so does their concatenation
            scores = np.concatenate([part._scores for part in parts])
            n_items = np.concatenate([part.n_items for part in parts])
            owners = np.repeat(np.arange(n_items.shape[0]), n_items)
            return cls.from_miss_shares(scores, owners, int(n_items.shape[0]))
        for index, part in enumerate(parts[1:], start=1):
            if not np.array_equal(part.thresholds, first.thresholds) or part.bound != first.bound:
                raise ValueError(f"parts: item {index} has other thresholds or bound than item 0")
        if first._kind == "matrix":
            return cls(first.thresholds, first.bound,
                       matrix=np.concatenate([part._matrix for part in parts]))
        return cls(first.thresholds, 1.0,
                   counts=np.concatenate([part._counts for part in parts]),
                   n_items=np.concatenate([part.n_items for part in parts]))

    # -- views ---------------------------------------------------------------------------------
    @property
    def _kind(self) -> str:
        if self._matrix is not None:
            return "matrix"
        return "counts" if self._counts is not None else "scores"

    def _misses(self, grid: np.ndarray) -> np.ndarray:
        """(n, len(grid)) int64: items of each sample missed at each threshold of ``grid``."""
        if self._counts is not None:
            positions = np.searchsorted(self.thresholds, grid)
            if not np.array_equal(self.thresholds[np.minimum(positions, len(self.thresholds) - 1)],
                                  grid):
                raise ValueError("threshold: only the curves' own grid thresholds are known")
            return self._counts[:, positions]
        assert self._scores is not None and self._offsets is not None
        return _grid_misses(self._scores, self._offsets, grid)

    def losses(self) -> np.ndarray:
        """The dense ``(n, m)`` loss matrix (for breakpoint curves ``n × m`` floats: mind
        the memory)."""
        if self._matrix is not None:
            return self._matrix.copy()
        assert self.n_items is not None
        misses = self._misses(self.thresholds)
        return misses / np.maximum(self.n_items, 1)[:, None]

    def losses_at(self, threshold: float) -> np.ndarray:
        """``(n,)`` loss of each sample at one threshold (one of ``thresholds`` for a matrix
        or a grid; any value for breakpoint curves)."""
        value = check_real(threshold, "threshold") if not (
            isinstance(threshold, numbers.Real) and math.isinf(threshold)) else float(threshold)
        if self._matrix is not None:
            matches = np.flatnonzero(self.thresholds == value)
            if matches.size == 0:
                raise ValueError(f"threshold: {value!r} is not one of the curves' thresholds")
            return self._matrix[:, int(matches[0])].copy()
        assert self.n_items is not None
        misses = self._misses(np.array([value]))[:, 0]
        return misses / np.maximum(self.n_items, 1)

    def with_items(self) -> LossCurves:
        """The miss-share curves of the samples that have items (e.g. the scans that contain
        the class): a statement about those samples alone."""
        if self.n_items is None:
            raise ValueError("with_items: only miss-share curves count items")
        keep = np.flatnonzero(self.n_items > 0)
        if keep.size == 0:
            raise ValueError("with_items: no sample has items")
        if self._counts is not None:
            return LossCurves(self.thresholds, 1.0, counts=self._counts[keep],
                              n_items=self.n_items[keep])
        assert self._scores is not None
        # every item belongs to a sample with items: the scores stay, the owners renumber
        n_items = self.n_items[keep]
        return LossCurves(self.thresholds, 1.0, n_items=n_items, scores=self._scores,
                          offsets=np.concatenate(([0], np.cumsum(n_items))).astype(np.int64))

    # -- sums over samples (the only statistic conformal risk control reads) -------------------
    def _float_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """``(m,)`` float sums of the losses over samples and a bound on their rounding error."""
        m = self.thresholds.shape[0]
        if self._matrix is not None:
            sums = self._matrix.sum(axis=0)
            terms = self.n_samples
        elif self._counts is not None:
            assert self.n_items is not None
            weights = 1.0 / np.maximum(self.n_items, 1)
            sums = weights @ self._counts
            terms = self.n_samples
        else:
            assert self._scores is not None and self.n_items is not None
            # Each item adds 1/n_i to every threshold below its score: a weighted count of
            # the items above each threshold, from one sort.
            weights = np.repeat(1.0 / np.maximum(self.n_items, 1), self.n_items)
            order = np.argsort(self._scores, kind="stable")
            ranked, weight = self._scores[order], weights[order]
            tail = np.concatenate((np.cumsum(weight[::-1])[::-1], [0.0]))
            sums = tail[np.searchsorted(ranked, self.thresholds, side="right")]
            terms = int(self._scores.shape[0])
        error = 4.0 * (terms + 2) * _UNIT * np.abs(sums) + 1e-300
        return sums.astype(np.float64, copy=False).reshape(m), error

    def _exact_sum(self, j: int) -> Fraction:
        """The sum over samples of the losses at threshold ``j``, exactly."""
        if self._matrix is not None:
            return _exact_float_sum(self._matrix[:, j])
        assert self.n_items is not None
        misses = self._misses(self.thresholds[j:j + 1])[:, 0]
        with_items = self.n_items > 0
        # miss shares c/n_i: the counts of equal-sized samples share a denominator
        sizes, inverse = np.unique(self.n_items[with_items], return_inverse=True)
        # float sums of integer counts are exact (far fewer than 2^53 items)
        per_size = np.bincount(inverse, weights=misses[with_items].astype(np.float64),
                               minlength=sizes.size).astype(np.int64)
        total = Fraction(0)
        for size, count in zip(sizes.tolist(), per_size.tolist(), strict=True):
            total += Fraction(count, size)
        return total

    def mean_losses(self) -> np.ndarray:
        """``(m,)`` the empirical risk ``R̂_n(λ)`` at each threshold (float64)."""
        return self._float_sums()[0] / self.n_samples


def _exact_float_sum(values: np.ndarray) -> Fraction:
    """The exact sum of float64 values: integer mantissas on a common power of two."""
    finite = np.ascontiguousarray(values, dtype=np.float64)
    mantissas, exponents = np.frexp(finite)
    integers = (mantissas * 2.0**53).astype(np.int64)  # exact: |mantissa| < 1
    exponents = exponents.astype(np.int64) - 53
    if integers.size == 0:
        return Fraction(0)
    low = int(exponents.min())
    total = sum(int(v) << int(e - low) for v, e in zip(integers.tolist(), exponents.tolist(),
                                                         strict=True))
    return Fraction(total) * Fraction(2) ** low


def _grid_misses(scores: np.ndarray, offsets: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(n, m) items with score above each grid threshold, per sample (scores sorted within
    each sample, samples laid out by ``offsets``)."""
    n = offsets.shape[0] - 1
    sizes = np.diff(offsets)
    owners = np.repeat(np.arange(n), sizes)
    # Position of each item in the grid: the number of thresholds strictly below its score
    # counts the thresholds at which it is missed.
    below = np.searchsorted(grid, scores, side="left")
    m = grid.shape[0]
    counts = np.bincount(owners * (m + 1) + below, minlength=n * (m + 1)).reshape(n, m + 1)
    # item missed at thresholds j < below: misses[:, j] = items with below > j
    return counts[:, ::-1].cumsum(axis=1)[:, ::-1][:, 1:]
