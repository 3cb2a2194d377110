"""Seeded imbalanced probability rows shared by the tests."""

from __future__ import annotations

import numpy as np


def make_rows(n: int, k: int, seed: int, *, rare=(), empty_share: float = 0.0, dtype=np.float64):
    """Softmax rows that favour the true label; optional dominant class 0 and rare classes."""
    rng = np.random.default_rng(seed)
    prior = np.ones(k)
    if empty_share:
        prior[0] = empty_share * (k - 1) / (1 - empty_share)
    for r in rare:
        prior[r] = 0.3
    prior /= prior.sum()
    y = rng.choice(k, size=n, p=prior)
    logits = rng.normal(size=(n, k))
    logits[np.arange(n), y] += rng.uniform(0.0, 3.0, size=n)
    logits -= logits.max(axis=1, keepdims=True)
    p = np.exp(logits)
    p /= p.sum(axis=1, keepdims=True)
    p = p.astype(dtype)
    if dtype != np.float64:
        # renormalise in the low precision so rows pass the sum check
        p = (p / p.sum(axis=1, keepdims=True, dtype=np.float64)).astype(dtype)
    return p, y
