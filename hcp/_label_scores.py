"""Resolving an estimator's ``score`` / ``score_params`` to score matrices and label scores."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp._sets import lac_sets
from hcp.scores import LABEL_SCORES


def check_score(score: Any, score_params: dict | None) -> dict:
    """Validate the score name and its parameters; return the parameters as a dict."""
    if score not in LABEL_SCORES:
        raise ValueError(f"score: unknown score {score!r}; choose one of {sorted(LABEL_SCORES)}")
    params = dict(score_params or {})
    allowed = {
        "lac": set(),
        "aps": {"randomized", "random_state"},
        "raps": {"randomized", "random_state", "penalty", "k_reg"},
        "topk": set(),
    }[score]
    unknown = set(params) - allowed
    if unknown:
        raise ValueError(
            f"score_params: {sorted(unknown)} not accepted by score {score!r} "
            f"(accepted: {sorted(allowed) or 'none'})"
        )
    return params


def true_label_scores(score: str, params: dict, probabilities: np.ndarray, labels: np.ndarray):
    """Score of each row's true label, float64 ``(n,)``."""
    return LABEL_SCORES[score](probabilities, labels, **params)


def sets_from_thresholds(
    score: str, params: dict, probabilities: np.ndarray, thresholds: np.ndarray | float
) -> np.ndarray:
    """``{y : score(x, y) <= threshold_y}`` as a ``(n, K)`` bool array."""
    if score == "lac":  # one comparison pass in the input dtype, same sets as float64
        return lac_sets(probabilities, thresholds)
    matrix = LABEL_SCORES[score](probabilities, **params)
    return matrix <= np.asarray(thresholds, dtype=np.float64)
