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
from fractions import Fraction
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

from hcp._loss_curves import (
    _UNIT,
    LossCurves,
    _check_bound,
    _decimal,
    _round_up,
    check_thresholds,
)
from hcp._validation import check_real
from hcp.persistence import register

__all__ = ["ConformalRiskControl", "LossCurves", "check_thresholds", "hoeffding_bentkus_p_value"]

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
