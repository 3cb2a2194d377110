"""Class-conditional conformal prediction (CCCP): one threshold per class."""

from __future__ import annotations

import numpy as np

from hcp._groups import GROUP_ATTRIBUTES, check_group_state
from hcp._label_scores import LabelScoreClassifier
from hcp._validation import check_class_alpha
from hcp.calibration import CalibrationStage
from hcp.persistence import (
    check_infinite_where,
    check_lowest_score,
    check_same,
    register,
    saved_array,
    saved_counts,
)
from hcp.quantile import conformal_ranks
from hcp.score_objects import LabelScore

__all__ = ["ClassConditionalConformalClassifier"]


class _PerClassStage(CalibrationStage):
    groups_are_labels = True
    codes_plane_rows = True

    def __init__(self, model, score: LabelScore, alphas: np.ndarray):
        self.model, self.score, self.alphas = model, score, alphas
        self.any_namespace = score.any_namespace
        self.n_groups = alphas.shape[0]

    def score_rows(self, probabilities, labels):
        return self.score.true_label_scores(probabilities, labels), labels, None

    def code_rows(self, probabilities, labels):
        codes = self.score.float16_codes(probabilities, labels)
        return None if codes is None else (codes, labels, None)

    def ranks(self, counts, tally):
        return conformal_ranks(counts, self.alphas)

    def finish(self, thresholds, counts, tally):
        return {"thresholds_": thresholds, "class_counts_": counts}


@register
class ClassConditionalConformalClassifier(LabelScoreClassifier):
    """Class-conditional conformal classifier: ``P(y in C(x) | Y = y) >= 1 - alpha_y``.

    Each class gets its own conformal threshold from the calibration rows of that class
    (:func:`hcp.quantile.class_conditional_quantiles`); a class absent from calibration gets
    ``+inf`` (always in the set), which keeps the guarantee honest rather than dropping the class.

    Parameters
    ----------
    estimator : object with ``predict_proba`` or None
        A fitted classifier. ``None`` means ``X`` already holds ``(n, K)`` probabilities.
    alpha : float or array of length K
        Target error rate per class, in (0, 1).
    score : {"lac", "aps", "raps", "topk"} or hcp.score_objects.LabelScore
        Conformity score: a name (see :mod:`hcp.scores`) or a score object
        (:mod:`hcp.score_objects`, e.g. ``APS(randomized=True)``, or a custom subclass).
    score_params : dict or None
        Extra score arguments (see :class:`hcp.SplitConformalClassifier`).

    Attributes
    ----------
    thresholds_ : ndarray of shape (K,)
        Per-class thresholds (``inf`` for classes with too few calibration rows).
    alpha_ : ndarray of shape (K,)
        The per-class error rates used.
    class_counts_ : ndarray of shape (K,)
        Calibration rows per class.
    group_values_ : ndarray of shape (G,) or None
        With ``fit(..., groups=g)`` (Mondrian): the sorted group values; ``None`` without.
    group_thresholds_, group_counts_, group_fallback_ : ndarray of shape (K, G) or None
        Per (class, group): the threshold used, the calibration rows, and whether the cell had
        too few rows for its target and uses the class's pooled threshold ``thresholds_``.
    classes_, n_classes_, n_calibration_

    Examples
    --------
    >>> import numpy as np
    >>> from hcp import ClassConditionalConformalClassifier
    >>> P = np.array([[0.9, 0.1], [0.8, 0.2], [0.4, 0.6], [0.3, 0.7]])
    >>> model = ClassConditionalConformalClassifier(alpha=0.5).fit(P, [0, 0, 1, 1])
    >>> model.thresholds_.round(2).tolist()
    [0.2, 0.4]
    >>> model.predict_set([[0.7, 0.3]]).tolist()
    [[False, False]]
    """

    _fitted_attributes = (
        "thresholds_", "alpha_", "class_counts_", "classes_", "n_classes_", "n_calibration_",
        *GROUP_ATTRIBUTES,
    )
    _optional_fitted_attributes = GROUP_ATTRIBUTES

    def _check_params(self, n_classes: int) -> dict:
        self._score()
        return {"alpha_": check_class_alpha(self.alpha, n_classes)}

    def _check_fitted_state(self, fitted: dict, derived: dict) -> None:
        """Loading: dtypes, shapes, legal values, and thresholds consistent with the counts."""
        k = fitted["n_classes_"]
        thresholds = saved_array(fitted["thresholds_"], "thresholds_", "f", (k,),
                                 positive_inf=True)
        alpha = saved_array(fitted["alpha_"], "alpha_", "f", (k,))
        check_same(alpha, derived["alpha_"], "alpha_", "params.alpha")
        counts = saved_counts(fitted["class_counts_"], "class_counts_", k)
        if counts.sum() != fitted["n_calibration_"]:
            raise ValueError(
                f"fitted.class_counts_: sums to {counts.sum()}, but fitted.n_calibration_ is "
                f"{fitted['n_calibration_']}"
            )
        check_infinite_where(thresholds, conformal_ranks(counts, alpha) > counts, "thresholds_")
        score = self._score()
        check_lowest_score(thresholds, score.lowest(k), "thresholds_",
                           f"a {score.name or type(score).__name__!r} score")
        fitted.update(thresholds_=thresholds, alpha_=alpha, class_counts_=counts)
        check_group_state(fitted, thresholds, counts,
                          lambda cell_counts: conformal_ranks(cell_counts, alpha))

    def _stages(self, n_classes: int):
        return [_PerClassStage(self, self._score(), self.alpha_)]

    def _thresholds(self):
        return self.thresholds_

    def _bound_inputs(self):
        return self.class_counts_, self.alpha_
