"""Exact screens of HCP's geometric gate: bounds that decide most rows without their float64
score, each proved to give the float64 decision.

* :func:`kl_mass_floor`: the smallest background mass from which every row's KL score
  provably exceeds a limit (a search over the ordered float64 values, with the log-sum lower
  bound :func:`kl_lower_bound`);
* :func:`float_floor`: the smallest value of a dtype whose float64 value reaches a limit;
* :class:`Float32KL`: the KL score estimated in float32, with an error band from a first-order
  analysis of float32 rounding.
"""

from __future__ import annotations

import math

import numpy as np

from hcp._array_api import SCREEN_MARGIN
from hcp._validation import BLOCK_ROWS

__all__ = ["Float32KL", "float_floor", "kl_lower_bound", "kl_mass_floor", "SCREEN_MARGIN"]


def xlogx_over(x: np.ndarray, scale: float) -> np.ndarray:
    """``x log(x / scale)`` with ``0 log 0 = 0``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(x > 0, x * np.log(x / scale), 0.0)


def kl_lower_bound(mass: np.ndarray, n_background: int, n_other: int, tolerance: float,
                    log_epsilon: float) -> np.ndarray:
    """A lower bound of the KL score of rows with background mass ``mass`` (float64).

    Log-sum inequality: ``sum_B p log p >= b log(b/|B|)`` and ``sum_O p log p >= t log(t/|O|)``
    with ``t`` the other mass, within ``tolerance`` of ``1 - b``.
    """
    low = np.maximum(1.0 - mass - tolerance, 0.0)
    high = np.maximum(1.0 - mass + tolerance, 0.0)
    t_min = np.clip(n_other / math.e, low, high)
    return xlogx_over(mass, n_background) + xlogx_over(t_min, n_other) - log_epsilon * mass


def kl_mass_floor(limit: float, n_background: int, n_other: int, tolerance: float,
                   log_epsilon: float) -> float:
    """Smallest float64 background mass ``m`` from which :func:`kl_lower_bound` exceeds
    ``limit`` (``inf`` where no mass up to ``1 + tolerance`` does).

    With at least 3 other classes the bound increases with ``m`` above ``|B| ε / e`` (both of
    its terms do; ``|O| / e > 1 + tolerance`` keeps ``t_min`` at ``1 - m + tolerance``), so
    every row with at least this mass has a score above ``limit``. The search runs over the
    ordered float64 values of that interval, 64 probes at a time (about 11 rounds)."""
    start = n_background * np.exp(log_epsilon) / math.e
    stop = 1.0 + tolerance
    if n_other < 3 or not stop > start:
        return np.inf

    def above(keys: np.ndarray) -> np.ndarray:
        bound = kl_lower_bound(keys.view(np.float64), n_background, n_other, tolerance,
                                log_epsilon)
        return bound > limit

    low, high = (int(np.array([v]).view(np.int64)[0]) for v in (start, stop))
    if not above(np.array([high], dtype=np.int64))[0]:
        return np.inf
    # Positive float64 values are ordered like their bit patterns. Invariant: ``high`` passes
    # and every value below ``low`` fails.
    while low < high:
        step = max(1, (high - low) // 64)
        probes = np.arange(low, high, step, dtype=np.int64)
        passes = above(probes)
        if passes.any():
            first = int(np.argmax(passes))
            high = int(probes[first])
            low = int(probes[first - 1]) + 1 if first else low
        else:
            low = int(probes[-1]) + 1
    return float(np.array([high], dtype=np.int64).view(np.float64)[0])


def float_floor(value: float, dtype: np.dtype) -> np.floating:
    """Smallest value ``v`` of ``dtype`` with ``float64(v) >= value``."""
    kind = np.dtype(dtype).type
    if value == np.inf:
        return kind(np.inf)
    with np.errstate(over="ignore"):
        candidate = kind(value)
    while np.float64(candidate) < value:
        candidate = np.nextafter(candidate, kind(np.inf))
    while np.float64(np.nextafter(candidate, kind(-np.inf))) >= value:
        candidate = np.nextafter(candidate, kind(-np.inf))
    return candidate


#: Unit roundoff of float32.
_FLOAT32_UNIT = 2.0**-24


class Float32KL:
    """The KL score (:func:`hcp.scores.kl_scores`) estimated in float32, with an error band.

    ``estimate(rows)`` is ``sum_i q_i log q_i + log(1/ε) sum_B q_i`` in float32 arithmetic,
    ``q = float32(p)`` (exact for float16 and float32 input), logarithms of ``max(q, tiny)``
    (a ``q`` below float32's smallest normal adds less than 1e-35), sums by BLAS in any order.
    For rows whose entries sum to ``1 ± tolerance`` its distance from the float64 score is at
    most ``band``. First-order error, with ``u = 2^-24`` and a float32 logarithm within 8 ulps:
    each term ``q log q`` is off by at most ``18 u |p log p| + u p`` (the logarithm, the
    product, and for float64 input the rounding of ``p``), a sum of K terms adds ``(K - 1) u``
    times the sum of the magnitudes, and the background term ``(K + 3) u log(1/ε) sum_B p``.
    With ``sum |p log p| <= (1 + tolerance) log K + 1/e`` this is
    ``u ((K + 18) S + (K + 3) |log ε| (1 + tolerance) + 4)``; ``band`` is 1024 times that
    (for K = 20, ε = 1e-3: 0.017), so a row decided by the estimate is decided exactly
    however the platform's float32 logarithm rounds. float16 rows look each term up by its bit
    pattern instead (``q log q`` and ``q`` of every float16 value, rounded once from float64
    to float32): each term is then off by at most ``u |p log p|``, within the bound above.
    """

    def __init__(self, n_classes: int, background: np.ndarray, log_epsilon: float,
                 tolerance: float):
        self.weights = np.zeros(n_classes, dtype=np.float32)
        self.weights[background] = -log_epsilon
        self.background = np.asarray(background)
        self.log_epsilon = log_epsilon
        self._tables: tuple | None = None
        self.ones = np.ones(n_classes, dtype=np.float32)
        entropy = (1.0 + tolerance) * math.log(n_classes) + 1.0 / math.e
        background_term = abs(log_epsilon) * (1.0 + tolerance)
        first_order = _FLOAT32_UNIT * (
            (n_classes + 18) * entropy + (n_classes + 3) * background_term + 4.0)
        self.band = 1024.0 * first_order

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        # Blocks of at most BLOCK_ROWS rows: a larger matrix-vector product may start
        # BLAS threads, which cost milliseconds per call (far more on shared cores).
        if rows.shape[0] <= BLOCK_ROWS:
            return self._estimate(rows)
        out = np.empty(rows.shape[0], dtype=np.float32)
        for start in range(0, rows.shape[0], BLOCK_ROWS):
            out[start : start + BLOCK_ROWS] = self._estimate(
                rows[start : start + BLOCK_ROWS])
        return out

    def _float16_tables(self) -> tuple:
        """Per float16 bit pattern (sign dropped, as the value is read): ``q log q`` and
        ``q`` as float32, ``q`` the pattern's value (an exact float64), ``q log q`` rounded
        from float64 (0 for ``q = 0``; patterns above the largest finite value hold NaN
        products, which checked rows never reach)."""
        if self._tables is None:
            with np.errstate(all="ignore"):  # the patterns of inf and NaN
                values = np.arange(1 << 15, dtype=np.uint16).view(np.float16).astype(
                    np.float64)
                plogp = np.where(values > 0, values * np.log(values), 0.0)
                self._tables = (plogp.astype(np.float32), values.astype(np.float32))
        return self._tables

    def _estimate(self, rows: np.ndarray) -> np.ndarray:
        if rows.dtype == np.float16:
            # Each term looked up by its bit pattern: ``q log q`` rounded once to float32 (an
            # error below the float32 logarithm's, which the band allows for), summed as below.
            plogp, value = self._float16_tables()
            bits = rows.view(np.uint16) & np.uint16(0x7FFF)
            terms = np.take(plogp, bits)
            total = terms @ self.ones
            if self.background.size:
                masses = np.take(value, bits[:, self.background])
                total += masses @ self.weights[self.background]
            return total
        q = rows.astype(np.float32, copy=False)
        terms = np.maximum(q, np.finfo(np.float32).tiny)
        np.log(terms, out=terms)
        terms *= q
        return terms @ self.ones + q @ self.weights
