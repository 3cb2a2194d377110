"""Split conformal prediction (SCP): one threshold for all classes, marginal coverage."""

from __future__ import annotations

import numpy as np

from hcp._groups import GROUP_ATTRIBUTES, check_group_state
from hcp._label_scores import LabelScoreClassifier
from hcp._validation import check_alpha
from hcp.calibration import CalibrationStage
from hcp.persistence import check_infinite_where, check_lowest_score, register
from hcp.quantile import conformal_rank
from hcp.score_objects import LabelScore

__all__ = ["SplitConformalClassifier"]


class _MarginalStage(CalibrationStage):
    n_groups = 1
    codes_plane_rows = True

    def __init__(self, model: SplitConformalClassifier, score: LabelScore, alpha: float):
        self.model, self.score, self.alpha = model, score, alpha
        self.any_namespace = score.any_namespace

    def score_rows(self, probabilities, labels):
        return self.score.true_label_scores(probabilities, labels), None, None

    def code_rows(self, probabilities, labels):
        codes = self.score.float16_codes(probabilities, labels)
        return None if codes is None else (codes, None, None)

    def ranks(self, counts, tally):
        return np.array([conformal_rank(int(counts[0]), self.alpha)])

    def finish(self, thresholds, counts, tally):
        return {"threshold_": float(thresholds[0]), "alpha_": self.alpha}


@register
class SplitConformalClassifier(LabelScoreClassifier):
    """Standard split conformal classifier: ``P(y in C(x)) >= 1 - alpha`` marginally.

    One threshold ``q`` is the conformal quantile (:func:`hcp.quantile.conformal_quantile`) of
    the calibration rows' true-label scores; the set of a new row is ``{y : s(x, y) <= q}``.

    Parameters
    ----------
    estimator : object with ``predict_proba`` or None
        A fitted classifier. ``None`` means ``X`` already holds ``(n, K)`` probabilities.
    alpha : float
        Target error rate in (0, 1).
    score : {"lac", "aps", "raps", "topk"} or hcp.score_objects.LabelScore
        Conformity score: a name (see :mod:`hcp.scores`) or a score object
        (:mod:`hcp.score_objects`, e.g. ``APS(randomized=True)``, or a custom subclass).
    score_params : dict or None
        Extra arguments of a named score (``None`` with a score object):
        ``randomized``/``random_state`` (aps, raps), ``penalty``/``k_reg`` (raps).
        ``random_state`` is None or a non-negative int: the randomized scores' uniforms
        are a function of the row and this key (:func:`hcp.scores.score_uniforms`), so a fixed
        seed reproduces the sets in every batch and stream and keeps the coverage guarantee.

    Attributes
    ----------
    threshold_ : float
        Calibrated score threshold (``inf`` if there are too few calibration rows); with
        ``fit(..., groups=g)`` the threshold of all groups pooled.
    alpha_ : float
        The error rate calibrated at (``alpha`` at fit time; a saved file whose ``alpha`` was
        edited no longer matches it and is refused on load).
    group_values_, group_thresholds_, group_counts_, group_fallback_ : ndarray or None
        With groups: the sorted group values, and per group its threshold, rows, and whether
        it had too few rows and uses ``threshold_`` (``None`` when fitted without groups).
    classes_ : ndarray
        Class labels, column order of the sets.
    n_classes_ : int
    n_calibration_ : int

    Examples
    --------
    >>> import numpy as np
    >>> from hcp import SplitConformalClassifier
    >>> rng = np.random.default_rng(0)
    >>> P = rng.dirichlet(np.ones(3), size=200)
    >>> y = np.array([rng.choice(3, p=p) for p in P])
    >>> model = SplitConformalClassifier(alpha=0.1).fit(P[:100], y[:100])
    >>> sets = model.predict_set(P[100:])
    >>> sets.shape, sets.dtype
    ((100, 3), dtype('bool'))
    """

    _fitted_attributes = ("threshold_", "alpha_", "classes_", "n_classes_", "n_calibration_",
                          *GROUP_ATTRIBUTES)
    _optional_fitted_attributes = GROUP_ATTRIBUTES

    @classmethod
    def _legacy_fitted(cls, fitted: dict, version: int, params: dict) -> dict:
        # Version 1 files did not store alpha_: it was params.alpha, which is all they can say.
        if version == 1 and "alpha_" not in fitted:
            fitted["alpha_"] = params.get("alpha") if isinstance(params, dict) else None
        return fitted

    def _group_attributes(self, thresholds, counts, fallback):
        """One threshold per group: ``(G,)`` arrays."""
        return super()._group_attributes(thresholds[0], counts[0], fallback[0])

    def _check_params(self, n_classes: int) -> dict:
        self._score()
        check_alpha(self.alpha)
        return {}

    def _check_fitted_state(self, fitted: dict, derived: dict) -> None:
        """Loading: the saved threshold is a number or +inf, +inf exactly when the rank says."""
        threshold = fitted["threshold_"]
        try:
            number = float(threshold) if isinstance(threshold, int | float) else np.nan
        except OverflowError:
            number = np.nan
        if isinstance(threshold, bool) or np.isnan(number) or number == -np.inf:
            raise ValueError(
                f"fitted.threshold_: expected a number or +inf, got {threshold!r:.40}"
            )
        fitted["threshold_"] = threshold = number
        alpha = check_alpha(self.alpha)
        saved = fitted["alpha_"]
        if isinstance(saved, bool) or not isinstance(saved, int | float) or saved != alpha:
            raise ValueError(f"fitted.alpha_: {saved!r:.40} is inconsistent with params.alpha "
                             f"(expected {alpha!r})")
        fitted["alpha_"] = float(saved)
        n = fitted["n_calibration_"]
        infinite = conformal_rank(n, alpha) > n
        check_infinite_where(np.array([threshold]), np.array([infinite]), "threshold_")
        check_group_state(fitted, np.array([threshold]), np.array([n]),
                          lambda counts: [conformal_rank(int(counts[0]), alpha)])
        score = self._score()
        check_lowest_score(np.array([threshold]), score.lowest(fitted["n_classes_"]),
                           "threshold_", f"a {score.name or type(score).__name__!r} score")

    def _stages(self, n_classes: int):
        return [_MarginalStage(self, self._score(), check_alpha(self.alpha))]

    def _thresholds(self):
        return self.threshold_

    def _bound_inputs(self):
        return (np.array([self.n_calibration_], dtype=np.int64),
                np.array([check_alpha(self.alpha)]))

    def coverage_lower_bound(self, delta: float = 0.05) -> float:
        """Calibration-conditional bound of the marginal coverage (one number; see
        :meth:`hcp.ClassConditionalConformalClassifier.coverage_lower_bound`).

        Examples
        --------
        >>> import numpy as np, hcp
        >>> P = np.tile([[0.9, 0.1], [0.2, 0.8]], (50, 1))
        >>> model = hcp.SplitConformalClassifier(alpha=0.1).fit(P, [0, 1] * 50)
        >>> round(model.coverage_lower_bound(0.05), 3)
        0.848
        """
        return float(super().coverage_lower_bound(delta)[0])
