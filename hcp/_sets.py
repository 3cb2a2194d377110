"""Building prediction sets from thresholds without a float64 copy of the probabilities.

For the LAC score a label is kept iff ``1 - float64(p) <= t``. That condition is monotone in p,
so for every input dtype there is a smallest representable value ``p_min(t)`` that passes it, and
``p >= p_min(t)`` in the input's own dtype decides exactly the same sets in one read of the
array. :func:`lac_probability_floor` finds ``p_min`` by stepping through neighbouring floats.
"""

from __future__ import annotations

import numpy as np


def _passes(value: np.floating, threshold: float) -> bool:
    return bool(1.0 - np.float64(value) <= threshold)


def lac_probability_floor(threshold: float, dtype: np.dtype) -> np.floating:
    """Smallest value ``v`` of ``dtype`` with ``1 - float64(v) <= threshold``.

    Examples
    --------
    >>> float(lac_probability_floor(0.25, np.dtype(np.float64)))
    0.75
    >>> bool(lac_probability_floor(np.inf, np.dtype(np.float32)) == -np.inf)
    True
    """
    kind = np.dtype(dtype).type
    if np.isnan(threshold):
        raise ValueError("threshold: NaN")
    if threshold == np.inf:
        return kind(-np.inf)
    if threshold == -np.inf or not _passes(kind(np.inf), threshold):
        return kind(np.inf)  # nothing passes (not even +inf): keep no label
    candidate = kind(1.0 - threshold)
    if not np.isfinite(candidate):
        candidate = kind(np.finfo(kind).max) if candidate > 0 else kind(-np.finfo(kind).max)
    up, down = kind(np.inf), kind(-np.inf)
    while not _passes(candidate, threshold):
        candidate = np.nextafter(candidate, up)
    while _passes(np.nextafter(candidate, down), threshold):
        candidate = np.nextafter(candidate, down)
        if candidate == down:
            break
    return candidate


def lac_floors(thresholds: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Per-class probability floors (array of ``dtype``) for LAC thresholds."""
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    return np.array([lac_probability_floor(t, dtype) for t in thresholds], dtype=dtype)
