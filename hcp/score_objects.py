"""Conformity scores as small objects: what an estimator needs from a score, in one place.

An estimator holds a score object and asks it for what calibration and prediction need; it
never tests a score's name. Estimators accept a name (``score="aps"``) or an object
(``score=APS(randomized=True)``); :func:`label_score` and :func:`geometric_score` turn either
into an object.

Label scores (:class:`LabelScore`: :class:`LAC`, :class:`APS`, :class:`RAPS`, :class:`TopK`)
give

* :meth:`~LabelScore.all_label_scores` — ``(n, K)`` float64 scores of every label;
* :meth:`~LabelScore.true_label_scores` — ``(n,)`` float64 scores of the given labels;
* :meth:`~LabelScore.set_rule` — a block function from probability rows to the sets
  ``{y : s(x, y) <= t_y}``;
* optionally :meth:`~LabelScore.float16_codes` — the float16 bit pattern that stands for a
  row's true-label score (LAC: ``1 - p_y`` takes at most 2^16 values, which lets streaming
  select a quantile in one pass), ``None`` when the score has no such code.

Geometric scores (:class:`GeometricScore`: :class:`KL`, :class:`Occupied`, and
:class:`ClassScore`, the paper's per-rare-class "class score") give
:meth:`~GeometricScore.scores` (of the rows, given each row's rare class where the score
depends on it) and :meth:`~GeometricScore.lowest` (the lowest value a score can take, which
the loader checks saved thresholds against).

A model saves its score by name: a custom subclass with ``name = None`` can be fitted and
used, and :meth:`hcp.SplitConformalClassifier.to_json` refuses it with a message that says so.

For example:

>>> import numpy as np
>>> from hcp.score_objects import APS, label_score
>>> P = np.array([[0.5, 0.3, 0.2]])
>>> label_score("aps").all_label_scores(P).round(3).tolist()
[[0.5, 0.8, 1.0]]
>>> APS().true_label_scores(P, np.array([1])).round(3).tolist()
[0.8]
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from hcp._array_api import foreign_namespace
from hcp._gate_bounds import Float32KL, kl_mass_floor
from hcp._sets import FloorComparison, lac_floors
from hcp._validation import check_score_params
from hcp.calibration import float16_codes
from hcp.persistence import LOWEST_LABEL_SCORE
from hcp.scores import (
    DEFAULT_EPSILON,
    GEOMETRIC_SCORE_NAMES,
    LABEL_SCORES,
    _kl_scores,
    aps_scores,
    kl_scores,
    lac_scores,
    occupied_scores,
    raps_scores,
    row_sum,
    topk_scores,
)

__all__ = ["LabelScore", "LAC", "APS", "RAPS", "TopK", "LABEL_SCORE_TYPES", "label_score",
           "GeometricScore", "KL", "Occupied", "ClassScore", "GEOMETRIC_SCORE_TYPES",
           "geometric_score", "saved_geometric_score", "saved_label_score"]

class LabelScore:
    """A label-conditional conformity score (low = the label looks right).

    Subclasses define :meth:`all_label_scores`; the others follow from it. ``name`` is what a
    saved model stores (``None``: the score cannot be saved), ``accepted_params`` the keyword
    arguments its constructor takes (checked as ``score_params`` are).

    Examples
    --------
    A custom score (here: LAC on squared probabilities) works in every estimator:

    >>> import numpy as np, hcp
    >>> class Squared(LabelScore):
    ...     def all_label_scores(self, probabilities):
    ...         return 1.0 - np.asarray(probabilities, dtype=np.float64) ** 2
    >>> P = np.tile([[0.9, 0.1], [0.3, 0.7]], (20, 1))
    >>> model = hcp.SplitConformalClassifier(alpha=0.2, score=Squared()).fit(P, [0, 1] * 20)
    >>> model.predict_set(P[:2]).tolist()
    [[True, False], [False, True]]
    """

    name: ClassVar[str | None] = None
    accepted_params: ClassVar[frozenset[str]] = frozenset()
    #: Its methods take arrays of any Array API namespace (a torch tensor on its device) and
    #: give that namespace's arrays with the numpy values (the built-in scores do); a score
    #: without it is given host copies.
    any_namespace: ClassVar[bool] = False
    #: The checked constructor arguments (a subclass that defines its own ``__init__`` without
    #: calling this one has none).
    params: dict[str, Any] = {}  # noqa: RUF012 (replaced, never mutated)

    def __init__(self, **params: Any):
        shown = self.name or type(self).__name__
        self.params = check_score_params(params or None, set(self.accepted_params), shown)

    def all_label_scores(self, probabilities: Any) -> np.ndarray:
        """``(n, K)`` float64 scores of every label."""
        raise NotImplementedError(f"{type(self).__name__}: define all_label_scores")

    def true_label_scores(self, probabilities: Any, labels: Any) -> np.ndarray:
        """``(n,)`` float64 scores of each row's label ``labels[i]``."""
        scores = np.asarray(self.all_label_scores(probabilities), dtype=np.float64)
        labels = np.asarray(labels, dtype=np.int64)
        return np.take_along_axis(scores, labels[:, None], axis=1)[:, 0]

    def set_rule(self, thresholds: Any, dtype: Any) -> Callable[..., np.ndarray]:
        """The sets ``{y : s(x, y) <= thresholds[y]}`` of blocks of ``dtype`` rows (one
        threshold for all labels, or one per label), written into ``out`` when given."""
        limits = np.asarray(thresholds, dtype=np.float64)
        return lambda block, out=None: np.less_equal(self.all_label_scores(block), limits,
                                                     out=out)

    def float16_codes(self, probabilities: Any, labels: Any) -> np.ndarray | None:
        """uint16 codes of the true-label scores of float16 rows (indices into
        :func:`hcp.calibration.lac_code_scores`), or ``None``: this score has none."""
        return None

    def floors(self, thresholds: Any, dtype: Any) -> np.ndarray | None:
        """For a score that keeps a label iff ``p_y`` reaches a floor (LAC): the floors in
        ``dtype`` of ``thresholds``; ``None`` otherwise (the sets need the scores)."""
        return None

    def lowest(self, n_classes: int) -> float:
        """A value no score of rows summing to 1 falls below (checks saved thresholds)."""
        return LOWEST_LABEL_SCORE

    def __repr__(self) -> str:
        args = ", ".join(f"{key}={value!r}" for key, value in self.params.items())
        return f"{type(self).__name__}({args})"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.params == self.params

    def __hash__(self) -> int:
        return hash((type(self), tuple(sorted(self.params.items(), key=lambda kv: kv[0]))))


class _ScoreFunction(LabelScore):
    """A built-in score: one function of :mod:`hcp.scores` (labels → ``(n,)``, none →
    ``(n, K)``), which dispatches on the input's namespace."""

    any_namespace = True
    #: ``function(probabilities, labels=None, **params)``
    _function: ClassVar[Callable[..., Any]]

    def all_label_scores(self, probabilities):
        return type(self)._function(probabilities, **self.params)

    def true_label_scores(self, probabilities, labels):
        return type(self)._function(probabilities, labels, **self.params)


class LAC(_ScoreFunction):
    """LAC / THR score ``1 - p_y`` (:func:`hcp.scores.lac_scores`). Its sets are one
    comparison ``p >= floor(t)`` in the input dtype (:func:`hcp._sets.lac_floors`), the same
    sets as in float64, and its float16 scores have codes (streaming selects in one pass).

    Examples
    --------
    >>> import numpy as np
    >>> LAC().set_rule(0.5, np.float64)(np.array([[0.7, 0.3]])).tolist()
    [[True, False]]
    """

    name = "lac"
    _function = staticmethod(lac_scores)

    def floors(self, thresholds, dtype):
        return lac_floors(np.atleast_1d(np.asarray(thresholds, dtype=np.float64)), dtype)

    def set_rule(self, thresholds, dtype):
        floors = self.floors(thresholds, dtype)
        if floors.shape[0] == 1:
            floor = floors[0]
            return lambda block, out=None: np.greater_equal(block, floor, out=out)
        return FloorComparison(floors)

    def float16_codes(self, probabilities, labels):
        if probabilities.dtype != np.float16:
            return None
        return float16_codes(probabilities, labels)


class APS(_ScoreFunction):
    """APS score (:func:`hcp.scores.aps_scores`); ``randomized``, ``random_state``."""

    name = "aps"
    accepted_params = frozenset({"randomized", "random_state"})
    _function = staticmethod(aps_scores)


class RAPS(_ScoreFunction):
    """RAPS score (:func:`hcp.scores.raps_scores`); ``randomized``, ``random_state``,
    ``penalty``, ``k_reg``."""

    name = "raps"
    accepted_params = frozenset({"randomized", "random_state", "penalty", "k_reg"})
    _function = staticmethod(raps_scores)


class TopK(_ScoreFunction):
    """Top-k score: the 1-based rank of the label (:func:`hcp.scores.topk_scores`)."""

    name = "topk"
    _function = staticmethod(topk_scores)


#: The built-in label scores by name, in the order of :data:`hcp.scores.LABEL_SCORES`.
LABEL_SCORE_TYPES: dict[str, type[LabelScore]] = {
    name: next(cls for cls in (LAC, APS, RAPS, TopK) if cls.name == name)
    for name in LABEL_SCORES
}


def label_score(score: Any, score_params: dict | None = None) -> LabelScore:
    """The score object of an estimator's ``score`` and ``score_params``.

    A name builds the built-in score with ``score_params``; an object is used as it is (its
    parameters are its own: ``score_params`` must then be None).

    Examples
    --------
    >>> label_score("raps", {"penalty": 0.1})
    RAPS(penalty=0.1)
    >>> label_score("median")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: score: unknown score 'median'; choose one of ['aps', 'lac', 'raps', 'topk'] ...
    """
    if isinstance(score, LabelScore):
        if score_params is not None:
            raise ValueError(f"score_params: must be None when score is an object ({score!r} "
                             "holds its own parameters)")
        return score
    if not isinstance(score, str) or score not in LABEL_SCORE_TYPES:
        raise ValueError(f"score: unknown score {score!r}; choose one of "
                         f"{sorted(LABEL_SCORE_TYPES)} or pass a hcp.score_objects.LabelScore")
    cls = LABEL_SCORE_TYPES[score]
    params = check_score_params(score_params, set(cls.accepted_params), score)
    return cls(**params)


def saved_label_score(score: Any, score_params: dict | None) -> tuple[str, dict | None]:
    """The ``(score, score_params)`` a file stores for an estimator's parameters: a name stays
    as it is, a built-in object becomes its name and parameters, a custom one is refused."""
    if not isinstance(score, LabelScore):
        return score, score_params
    if score.name is None or LABEL_SCORE_TYPES.get(score.name) is not type(score):
        raise ValueError(
            f"score: {score!r} is a custom score object, which a JSON file cannot hold (only "
            f"the built-in scores {sorted(LABEL_SCORE_TYPES)} are saved, by name); keep the "
            "model in memory or refit it after loading"
        )
    return score.name, (dict(score.params) or None)


class GeometricScore:
    """A geometric score of HCP's gate (low = the row looks occupied).

    ``per_class`` scores (:class:`ClassScore`) depend on the rare class a row is scored for;
    the others are a function of the row alone. ``empty_class`` (the background classes the
    score is computed against: the model's, or the classes outside a tree node) and
    ``epsilon`` are the estimator's, passed to every call. A subclass defines :meth:`scores`;
    the other methods are optional screens that let HCP decide most rows without a float64
    score, each exact (the float64 decision).
    """

    name: ClassVar[str | None] = None
    per_class: ClassVar[bool] = False

    def scores(self, probabilities: Any, labels: Any = None, *, empty_class: Any = 0,
               epsilon: float = DEFAULT_EPSILON) -> np.ndarray:
        """``(n,)`` float64 scores (``labels``: each row's rare class, used by per-class
        scores and ignored by the others)."""
        raise NotImplementedError(f"{type(self).__name__}: define scores")

    def scorer(self, n_classes: int, background: np.ndarray, epsilon: float) -> Any:
        """:meth:`scores` with the background classes (indices) and ε bound and checked once:
        a picklable ``f(rows, labels=None)`` for scoring block after block (the same values)."""
        return _CheckedScores(self, background, epsilon)

    def lowest(self, n_classes: int, epsilon: float) -> float:
        """A value no score of rows summing to 1 falls below (checks saved thresholds)."""
        return LOWEST_LABEL_SCORE

    def float16_codes(self, probabilities: Any, labels: Any) -> np.ndarray | None:
        """uint16 codes of the scores of float16 rows (as :meth:`LabelScore.float16_codes`),
        or ``None``: this score has none."""
        return None

    def floors(self, thresholds: Any, dtype: Any) -> np.ndarray | None:
        """A per-class score that passes iff ``p_y`` reaches a floor: the floors in ``dtype``
        of ``thresholds`` (one per rare class); ``None`` otherwise."""
        return None

    def mass_floor(self, limit: float, n_background: int, n_other: int, tolerance: float,
                   epsilon: float) -> float:
        """The smallest background mass from which every row (summing to ``1 ± tolerance``)
        provably scores above ``limit`` (``inf``: no such screen)."""
        return np.inf

    def estimate(self, n_classes: int, background: np.ndarray, epsilon: float,
                 tolerance: float) -> Any:
        """A cheap estimate of the scores, ``f(rows)`` with an attribute ``band`` bounding its
        distance from the float64 score of rows summing to ``1 ± tolerance``, or ``None``."""
        return None

    def device_scores(self, rows: Any, background: Any, others: Any, epsilon: float,
                      xp: Any) -> Any:
        """Float64 scores of float64 device rows computed on the device (within rounding of
        :meth:`scores`: the caller rescores rows near its threshold on the host), or ``None``:
        score on the host."""
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self)

    def __hash__(self) -> int:
        return hash(type(self))


class _CheckedScores:
    """A geometric score with its background and ε bound (each call checked by ``scores``)."""

    def __init__(self, score: GeometricScore, background: np.ndarray, epsilon: float):
        self.score, self.background, self.epsilon = score, background, epsilon

    def __call__(self, rows: Any, labels: Any = None) -> np.ndarray:
        return self.score.scores(rows, labels, empty_class=self.background, epsilon=self.epsilon)


class _KLScores:
    """The KL score of numpy rows with its background and ``log(1/ε)`` resolved (the float64
    arithmetic of :func:`hcp.scores.kl_scores`, without its argument checks per block)."""

    def __init__(self, background: np.ndarray, epsilon: float):
        self.background, self.epsilon = background, epsilon
        self.log_inverse_epsilon = -np.log(epsilon)

    def __call__(self, rows: Any, labels: Any = None) -> np.ndarray:
        if foreign_namespace(rows) is not None:
            return kl_scores(rows, self.background, self.epsilon)
        return _kl_scores(np.asarray(rows), self.background, self.log_inverse_epsilon)


class _BackgroundMass:
    """The occupied score's estimate: the background mass (the score is ``1 - (other
    mass)``, within the row-sum tolerance of it)."""

    def __init__(self, background: np.ndarray, tolerance: float):
        self.background, self.band = background, tolerance

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        return row_sum(rows, self.background)


class KL(GeometricScore):
    """The KL score of the paper's Eq. 3 (:func:`hcp.scores.kl_scores`).

    Examples
    --------
    >>> KL().scores([[1.0, 0.0], [0.0, 1.0]], epsilon=0.5).round(4).tolist()
    [0.6931, 0.0]
    """

    name = "kl"

    def scores(self, probabilities, labels=None, *, empty_class=0, epsilon=DEFAULT_EPSILON):
        return kl_scores(probabilities, empty_class, epsilon)

    def lowest(self, n_classes, epsilon):
        # KL(p || r) >= -log(sum r) (Gibbs), with r = epsilon on the background, 1 elsewhere
        return -math.log(n_classes * max(float(epsilon), 1.0)) - 1.0

    def scorer(self, n_classes, background, epsilon):
        KL().scores(np.zeros((0, n_classes)), empty_class=background, epsilon=epsilon)  # checks
        return _KLScores(np.asarray(background), float(epsilon))

    def mass_floor(self, limit, n_background, n_other, tolerance, epsilon):
        return kl_mass_floor(limit, n_background, n_other, tolerance, math.log(epsilon))

    def estimate(self, n_classes, background, epsilon, tolerance):
        return Float32KL(n_classes, background, math.log(epsilon), tolerance)

    def device_scores(self, rows, background, others, epsilon, xp):
        logs = xp.log(xp.where(rows > 0, rows, xp.ones_like(rows)))
        return xp.sum(rows * logs, axis=1) - math.log(epsilon) * xp.sum(
            xp.take(rows, background, axis=1), axis=1)


class Occupied(GeometricScore):
    """``1 - sum of the non-background probabilities`` (:func:`hcp.scores.occupied_scores`)."""

    name = "occupied"

    def scores(self, probabilities, labels=None, *, empty_class=0, epsilon=DEFAULT_EPSILON):
        return occupied_scores(probabilities, empty_class)

    def mass_floor(self, limit, n_background, n_other, tolerance, epsilon):
        return limit + tolerance  # the score is the background mass within the tolerance

    def estimate(self, n_classes, background, epsilon, tolerance):
        return _BackgroundMass(background, tolerance)

    def device_scores(self, rows, background, others, epsilon, xp):
        return 1.0 - xp.sum(xp.take(rows, others, axis=1), axis=1)


class ClassScore(GeometricScore):
    """The paper's "class score" as a gate: ``1 - p_y`` for the rare class ``y`` a row is
    scored for (name ``"lac"``); it passes iff ``p_y`` reaches a floor.

    Examples
    --------
    >>> ClassScore().scores([[0.7, 0.3]], [1]).tolist()
    [0.7]
    """

    name = "lac"
    per_class = True

    def scores(self, probabilities, labels=None, *, empty_class=0, epsilon=DEFAULT_EPSILON):
        if labels is None:
            raise ValueError("labels: the class score of a gate needs each row's rare class")
        return lac_scores(probabilities, labels)

    def float16_codes(self, probabilities, labels):
        if probabilities.dtype != np.float16:
            return None
        return float16_codes(probabilities, labels)

    def floors(self, thresholds, dtype):
        return lac_floors(np.atleast_1d(np.asarray(thresholds, dtype=np.float64)), dtype)


#: The built-in geometric scores by name, in the order of
#: :data:`hcp.scores.GEOMETRIC_SCORE_NAMES`.
GEOMETRIC_SCORE_TYPES: dict[str, type[GeometricScore]] = {
    name: next(cls for cls in (KL, ClassScore, Occupied) if cls.name == name)
    for name in GEOMETRIC_SCORE_NAMES
}


def geometric_score(score: Any) -> GeometricScore:
    """The geometric score object of a name (``"kl"``, ``"lac"``, ``"occupied"``) or object.

    Examples
    --------
    >>> geometric_score("kl"), geometric_score(Occupied())
    (KL(), Occupied())
    """
    if isinstance(score, GeometricScore):
        return score
    if not isinstance(score, str) or score not in GEOMETRIC_SCORE_TYPES:
        raise ValueError(f"geometric_score: unknown score {score!r}; choose one of "
                         f"{list(GEOMETRIC_SCORE_TYPES)} or pass a "
                         "hcp.score_objects.GeometricScore")
    return GEOMETRIC_SCORE_TYPES[score]()


def saved_geometric_score(score: Any) -> str:
    """The name a file stores for an estimator's ``geometric_score``: a name as it is, a
    built-in object its name; a custom object is refused (a file holds no code).

    Examples
    --------
    >>> saved_geometric_score(KL()), saved_geometric_score("occupied")
    ('kl', 'occupied')
    """
    if not isinstance(score, GeometricScore):
        return score
    if score.name is None or GEOMETRIC_SCORE_TYPES.get(score.name) is not type(score):
        raise ValueError(
            f"geometric_score: {score!r} is a custom score object, which a JSON file cannot "
            f"hold (only the built-in scores {list(GEOMETRIC_SCORE_TYPES)} are saved, by "
            "name); keep the model in memory or refit it after loading"
        )
    return score.name
