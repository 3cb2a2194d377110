"""Conformal risk control: a threshold whose expected loss on a new sample is at most ``alpha``.

The conformal quantile (:mod:`hcp.quantile`) bounds a probability over exchangeable *rows*.
Some statements are about a larger unit — "on an average scan, at most 10 % of the person
voxels are missed" — and only those units are exchangeable. Conformal risk control
(Angelopoulos, Bates, Fisch, Lei and Schuster, 2022) gives such a statement for any loss that
is bounded and shrinks as a threshold grows:

* each of ``n`` calibration samples ``i`` has a loss curve ``L_i(λ)`` in ``[0, B]``,
  non-increasing in ``λ``;
* ``λ̂`` is the smallest threshold with ``(n R̂_n(λ) + B) / (n + 1) <= α``, ``R̂_n`` the mean loss;
* then ``E[L_{n+1}(λ̂)] <= α`` for a new exchangeable sample, over calibration and test alike.

The decision ``n R̂_n(λ) + B <= (n + 1) α`` is exact: ``alpha`` is the decimal it stands for
(as in :mod:`hcp.quantile`), each loss the exact number its float is (a miss share ``c / n`` of
:meth:`LossCurves.from_miss_shares` the exact fraction), and sums close to the boundary are
settled in rational arithmetic. With ``delta`` the high-probability variant is used instead
(Learn then Test: Hoeffding–Bentkus p-values, fixed-sequence testing from the largest threshold
down): ``P(E[L(λ̂) | calibration] <= α) >= 1 - δ``.

Nothing here knows about voxels: :mod:`hcp.occ.risk` builds the per-scan curves.
"""

from __future__ import annotations

import math
import numbers
from fractions import Fraction
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

from hcp._validation import check_real
from hcp.persistence import register

__all__ = ["ConformalRiskControl", "LossCurves", "check_thresholds", "hoeffding_bentkus_p_value"]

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


def _binomial_cdf(k: int, n: int, p: float) -> float:
    """``P(Binomial(n, p) <= k)`` from log-probabilities (numpy only)."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    i = np.arange(1, k + 1, dtype=np.float64)
    log_choose = np.concatenate(([0.0], np.cumsum(np.log((n - i + 1) / i))))
    j = np.arange(k + 1, dtype=np.float64)
    log_pmf = log_choose + j * math.log(p) + (n - j) * math.log1p(-p)
    top = float(log_pmf.max())
    return float(min(1.0, math.exp(top) * np.exp(log_pmf - top).sum()))


def hoeffding_bentkus_p_value(mean_loss: float, n: int, alpha: float, bound: float = 1.0
                              ) -> float:
    """p-value of the null "the expected loss exceeds ``alpha``" (Hoeffding–Bentkus).

    For ``n`` losses in ``[0, bound]`` with mean ``mean_loss``:
    ``min(exp(-n h(min(r, a), a)), e P(Binomial(n, a) <= ceil(n r)))`` with ``r``, ``a`` the
    mean and ``alpha`` over ``bound`` and ``h(r, a) = r log(r/a) + (1-r) log((1-r)/(1-a))``
    (Bates et al. 2021; the p-values of Learn then Test).

    Examples
    --------
    >>> round(hoeffding_bentkus_p_value(0.05, 1000, 0.1), 8)
    0.0
    >>> hoeffding_bentkus_p_value(0.2, 1000, 0.1)
    1.0
    """
    r = min(max(float(mean_loss) / bound, 0.0), 1.0)
    a = float(alpha) / bound
    low = min(r, a)

    def xlog(x: float, y: float) -> float:
        return 0.0 if x == 0 else x * math.log(x / y)

    h = xlog(low, a) + xlog(1.0 - low, 1.0 - a)
    hoeffding = math.exp(-n * h)
    bentkus = math.e * _binomial_cdf(math.ceil(n * r - 1e-9), n, a)
    return float(min(1.0, hoeffding, bentkus))


@register
class ConformalRiskControl(BaseEstimator):
    """Threshold with a risk guarantee on exchangeable samples (conformal risk control).

    Given ``n`` calibration samples whose loss ``L_i(λ)`` lies in ``[0, bound]`` and does not
    increase with the threshold ``λ``, :meth:`fit` picks ``λ̂``, the smallest threshold with
    ``(n R̂_n(λ) + B) / (n + 1) <= alpha``. A new sample exchangeable with the calibration ones
    then has ``E[L(λ̂)] <= alpha`` (expectation over calibration and test). With ``delta`` the
    threshold is instead the smallest one whose Hoeffding–Bentkus test (Learn then Test,
    tested from the largest threshold down) rejects "risk above alpha" at level ``delta``:
    ``P(E[L(λ̂) | calibration] <= alpha) >= 1 - delta``.

    Parameters
    ----------
    alpha : float
        Target risk, in ``(0, bound)``; read as the decimal it stands for (0.1 is 1/10).
    bound : float
        ``B``, the largest loss a sample can have (1 for a miss rate).
    delta : float or None
        None: the guarantee in expectation (conformal risk control). A value in (0, 1): the
        guarantee with probability ``1 - delta`` (Learn then Test).

    Attributes
    ----------
    threshold_ : float
        ``λ̂``.
    threshold_index_ : int
        Its position in ``thresholds_``.
    thresholds_ : (m,) float
        The thresholds fitted on.
    mean_losses_ : (m,) float
        The empirical risk curve ``R̂_n(λ)``.
    adjusted_risks_ : (m,) float
        ``(n R̂_n(λ) + B) / (n + 1)``, the left side of the rule (for ``delta=None``).
    empirical_risk_ : float
        ``R̂_n(λ̂)``.
    adjusted_risk_ : float
        ``(n R̂_n(λ̂) + B) / (n + 1) <= alpha``.
    min_alpha_ : float
        The smallest ``alpha`` this calibration set can certify (at the largest threshold).
    p_value_ : float
        The Hoeffding–Bentkus p-value at ``λ̂`` (NaN for ``delta=None``).
    n_samples_ : int

    curves_ : LossCurves
        The curves fitted on (e.g. ``curves_.losses_at(threshold_)``: each sample's loss).

    ``curves_``, ``thresholds_``, ``mean_losses_`` and ``adjusted_risks_`` describe the fit and
    are not saved by :meth:`to_json`, which keeps the certificate.

    Examples
    --------
    >>> import numpy as np
    >>> losses = np.array([[1.0, 0.5, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, 0.0],
    ...                    [1.0, 0.0, 0.0]])
    >>> crc = ConformalRiskControl(alpha=0.5).fit(losses, thresholds=[0.1, 0.2, 0.3])
    >>> crc.threshold_, crc.adjusted_risk_  # (4 * 0.25 + 1) / 5 = 0.4 <= 0.5 at 0.2
    (0.2, 0.4)
    >>> ConformalRiskControl(alpha=0.1).fit(losses, [0.1, 0.2, 0.3])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: alpha: 0.1 cannot be certified with 4 samples and bound 1.0: even at the ...
    ... the smallest alpha this calibration set can certify is 0.2
    """

    _fitted_attributes = ("threshold_", "empirical_risk_", "adjusted_risk_", "min_alpha_",
                          "p_value_", "n_samples_")

    def __init__(self, alpha: float = 0.1, bound: float = 1.0, delta: float | None = None):
        self.alpha = alpha
        self.bound = bound
        self.delta = delta

    # -- parameters ------------------------------------------------------------------------
    def _check_params(self) -> tuple[float, float, float | None]:
        bound = _check_bound(self.bound)
        alpha = check_real(self.alpha, "alpha", low=0, low_open=True, high=bound,
                           high_open=True)
        delta = None if self.delta is None else check_real(
            self.delta, "delta", low=0, high=1, low_open=True, high_open=True)
        return alpha, bound, delta

    def _check_fitted(self) -> None:
        if not hasattr(self, "threshold_"):
            raise NotFittedError(
                "This ConformalRiskControl instance is not fitted yet; call fit(losses, "
                "thresholds) first."
            )

    # -- fit ---------------------------------------------------------------------------------
    def fit(self, losses: Any, thresholds: Any) -> ConformalRiskControl:
        """Pick ``λ̂`` from an ``(n_samples, m)`` loss matrix at ``m`` increasing thresholds.

        Raises
        ------
        ValueError
            Losses with NaN, outside ``[0, bound]`` or increasing along a row; a shape that
            does not match the thresholds; thresholds not strictly increasing; no threshold
            that certifies ``alpha`` (the message names the smallest ``alpha`` that can be).
        """
        _, bound, _ = self._check_params()
        return self.fit_curves(LossCurves.from_matrix(losses, thresholds, bound))

    def fit_curves(self, curves: LossCurves) -> ConformalRiskControl:
        """Pick ``λ̂`` from :class:`~hcp.risk.LossCurves` (a matrix, or miss shares at their exact
        breakpoints or on a grid)."""
        alpha, bound, delta = self._check_params()
        if not isinstance(curves, LossCurves):
            raise TypeError(f"curves: expected LossCurves, got {type(curves).__name__}")
        if curves.bound > bound:
            raise ValueError(f"bound: {bound!r} is below the curves' bound {curves.bound!r}")
        n = curves.n_samples
        sums, error = curves._float_sums()
        means = sums / n
        thresholds = curves.thresholds
        if delta is None:
            index, min_alpha = self._crc_index(curves, sums, error, alpha, bound)
            p_value = float("nan")
        else:
            index, min_alpha = self._ltt_index(means, n, alpha, bound, delta, thresholds)
            p_value = hoeffding_bentkus_p_value(means[index], n, alpha, bound)
        self.curves_ = curves
        self.thresholds_ = thresholds.copy()
        self.mean_losses_ = means
        self.adjusted_risks_ = (sums + bound) / (n + 1)
        self.threshold_index_ = int(index)
        self.threshold_ = float(thresholds[index])
        if delta is None:  # the exact values, rounded once: adjusted_risk_ <= alpha holds
            exact = curves._exact_sum(index)
            self.empirical_risk_ = float(exact / n)
            self.adjusted_risk_ = float((exact + _decimal(bound)) / (n + 1))
        else:
            self.empirical_risk_ = float(means[index])
            self.adjusted_risk_ = float(self.adjusted_risks_[index])
        self.min_alpha_ = min_alpha
        self.p_value_ = p_value
        self.n_samples_ = int(n)
        return self

    def _crc_index(self, curves: LossCurves, sums: np.ndarray, error: np.ndarray, alpha: float,
                   bound: float) -> tuple[int, float]:
        """First threshold with ``sum of losses <= (n + 1) alpha - B``, decided exactly."""
        n, m = curves.n_samples, curves.thresholds.shape[0]
        limit = (n + 1) * _decimal(alpha) - _decimal(bound)
        limit_float = float(limit)
        margin = error + 4.0 * _UNIT * abs(limit_float)
        passes = np.flatnonzero(sums < limit_float - margin)
        fails = np.flatnonzero(sums > limit_float + margin)
        # The exact sums do not increase along the thresholds: every threshold up to a sure
        # failure fails, every one from a sure pass passes; the rest is bisected exactly.
        low = int(fails[-1]) + 1 if fails.size else 0
        high = int(passes[0]) if passes.size else m
        while low < high:
            middle = (low + high) // 2
            if curves._exact_sum(middle) <= limit:
                high = middle
            else:
                low = middle + 1
        exact_min = (curves._exact_sum(m - 1) + _decimal(bound)) / (n + 1)
        min_alpha = float(exact_min)
        if Fraction(min_alpha) < exact_min:  # round up: an alpha this large is certified
            min_alpha = float(np.nextafter(min_alpha, np.inf))
        if low == m:
            raise ValueError(
                f"alpha: {alpha!r} cannot be certified with {n} samples and bound {bound!r}: "
                f"even at the largest threshold {float(curves.thresholds[-1])!r} the adjusted risk "
                f"(n R + B)/(n + 1) is {min_alpha:.6g}, so the smallest alpha this calibration "
                f"set can certify is {_round_up(min_alpha)!r}"
            )
        return low, min_alpha

    @staticmethod
    def _ltt_index(means: np.ndarray, n: int, alpha: float, bound: float, delta: float,
                   thresholds: np.ndarray) -> tuple[int, float]:
        """Fixed-sequence testing from the largest threshold down (Learn then Test).

        The mean loss does not decrease towards smaller thresholds and the p-value does not
        decrease with the mean, so the tests that reject form a run from the top: its first
        failure is found by bisection (the same threshold as testing one by one)."""
        m = means.shape[0]

        def rejects(j: int) -> bool:
            return hoeffding_bentkus_p_value(means[j], n, alpha, bound) <= delta

        low, high = 0, m  # every test from high up rejects; below low, one does not
        while low < high:
            middle = (low + high) // 2
            if rejects(middle):
                high = middle
            else:
                low = middle + 1
        index = low
        # smallest alpha whose test rejects at the largest threshold (bisection on alpha)
        below, above = 0.0, bound
        for _ in range(60):
            level = (below + above) / 2
            if hoeffding_bentkus_p_value(means[-1], n, level, bound) <= delta:
                above = level
            else:
                below = level
        if index == m:
            raise ValueError(
                f"alpha: {alpha!r} cannot be certified at delta={delta!r} with {n} samples and "
                f"bound {bound!r}: at the largest threshold {float(thresholds[-1])!r} the mean "
                f"loss is {float(means[-1])!r} and the Hoeffding-Bentkus p-value exceeds delta; "
                f"the smallest alpha this calibration set can certify at this delta is "
                f"{_round_up(above)!r}"
            )
        return index, float(above)

    # -- what the fit says -------------------------------------------------------------------
    def guarantee(self) -> str:
        """The statement the fitted threshold supports, in words."""
        self._check_fitted()
        head = (f"for a new sample exchangeable with the {self.n_samples_} calibration samples, "
                f"the loss at threshold {self.threshold_!r}")
        if self.delta is None:
            return f"{head} has expectation at most {self.alpha!r}"
        return (f"{head} has expectation (given the calibration) at most {self.alpha!r}, with "
                f"probability at least {1 - self.delta!r} over the calibration")

    # -- persistence -------------------------------------------------------------------------
    def saved_params(self) -> dict[str, Any]:
        """The constructor parameters a saved file holds (see :mod:`hcp.persistence`)."""
        return self.get_params(deep=False)

    def to_json(self) -> str:
        """The parameters and the certificate as JSON (see :mod:`hcp.persistence`)."""
        from hcp import persistence

        return persistence.dumps(self)

    @classmethod
    def from_json(cls, text: str) -> ConformalRiskControl:
        """Rebuild a fitted controller from :meth:`to_json` output, checking the certificate."""
        from hcp import persistence

        return persistence.loads(text, expected=cls)

    @classmethod
    def from_saved(cls, params: dict, fitted: dict) -> ConformalRiskControl:
        """The controller a file's decoded ``params`` and ``fitted`` objects describe (the
        hook :mod:`hcp.persistence` loads it through): the parameters through the checks
        ``fit`` runs, the certificate through the rule it satisfies (floats as saved, so within
        a relative 1e-12)."""
        from hcp._validation import check_integer

        model = cls(**params)
        try:
            alpha, bound, delta = model._check_params()
        except (TypeError, ValueError) as error:
            raise ValueError(f"params: {error}") from None
        try:
            n = check_integer(fitted["n_samples_"], "fitted.n_samples_", low=1)
        except TypeError as error:
            raise ValueError(str(error)) from None
        values = {}
        for name in ("threshold_", "empirical_risk_", "adjusted_risk_", "min_alpha_",
                     "p_value_"):
            value = fitted[name]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"fitted.{name}: expected a number, got {value!r:.60}")
            values[name] = float(value)
        slack = 1e-12 * (1.0 + abs(alpha) + bound)
        risk, adjusted = values["empirical_risk_"], values["adjusted_risk_"]
        if math.isnan(values["threshold_"]):
            raise ValueError("fitted.threshold_: NaN is not a threshold")
        if not 0 <= risk <= bound:
            raise ValueError(f"fitted.empirical_risk_: {risk!r} is outside [0, bound={bound!r}]")
        if abs(adjusted - (n * risk + bound) / (n + 1)) > slack:
            raise ValueError(
                f"fitted.adjusted_risk_: {adjusted!r} is not (n R + B)/(n + 1) = "
                f"{(n * risk + bound) / (n + 1)!r} for n = {n}, R = fitted.empirical_risk_"
            )
        if not values["min_alpha_"] <= adjusted + slack:
            raise ValueError("fitted.min_alpha_: above the adjusted risk at the threshold")
        if delta is None:
            if adjusted > alpha + slack:
                raise ValueError(
                    f"fitted.adjusted_risk_: {adjusted!r} exceeds params.alpha = {alpha!r}; the "
                    "threshold does not certify alpha"
                )
            if not math.isnan(values["p_value_"]):
                raise ValueError("fitted.p_value_: expected NaN without delta")
        else:
            p_value = hoeffding_bentkus_p_value(risk, n, alpha, bound)
            if p_value > delta + slack or abs(p_value - values["p_value_"]) > 1e-9:
                raise ValueError(
                    f"fitted.p_value_: {values['p_value_']!r}, but the Hoeffding-Bentkus p-value "
                    f"of the saved risk is {p_value!r} (delta = {delta!r})"
                )
        for name, value in values.items():
            setattr(model, name, value)
        model.n_samples_ = n
        return model
