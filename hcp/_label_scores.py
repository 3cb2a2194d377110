"""SCP's and CCCP's shared parameters and set building, over a score object
(:mod:`hcp.score_objects`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp._array_api import from_numpy, host_fallback
from hcp._base import ConformalClassifierMixin
from hcp.score_objects import LabelScore, label_score, saved_label_score


class LabelScoreClassifier(ConformalClassifierMixin):
    """Shared parameters and set building of SCP and CCCP (one label score, thresholds)."""

    def __init__(
        self,
        estimator: Any = None,
        alpha: Any = 0.1,
        score: str | LabelScore = "lac",
        score_params: dict | None = None,
    ):
        self.estimator = estimator
        self.alpha = alpha
        self.score = score
        self.score_params = score_params

    def _score(self) -> LabelScore:
        return label_score(self.score, self.score_params)

    def saved_params(self) -> dict[str, Any]:
        params = super().saved_params()
        params["score"], params["score_params"] = saved_label_score(self.score,
                                                                    self.score_params)
        return params

    def _thresholds(self) -> np.ndarray | float:
        raise NotImplementedError

    def _set_builder(self, dtype: np.dtype, xp: Any = None, device: Any = None):
        """Function from probability rows of ``dtype`` to their sets: numpy rows
        (``(block, out=None)``, the score's set rule), or with ``xp`` rows of that namespace on
        ``device`` — a floor score (LAC) compares ``p >= floor`` there in the input dtype,
        other scores are computed on the host (the same sets)."""
        rule = self._score().set_rule(self._thresholds(), dtype)
        if xp is None:
            return rule
        floors = self._score().floors(np.atleast_1d(np.asarray(self._thresholds())), dtype)
        if floors is None:
            return host_fallback(rule, xp, device)
        floors_xp = from_numpy(floors, xp, device)[None, :]
        return lambda block: block >= floors_xp

    _supports_groups = True

    def _grouped_set_builder(self, dtype: np.dtype, position: int):
        """The set builder of one group's thresholds (fitted with ``groups``)."""
        return self._score().set_rule(self.group_thresholds_[..., position], dtype)

    def _grouped_table_builder(self, dtype: np.dtype):
        """A floor score (LAC): the floors of every (group, class) in one ``(G, K)`` table, so
        a block's sets are one comparison with its rows' floors (each group's own floors)."""
        thresholds = np.asarray(self.group_thresholds_, dtype=np.float64)
        # (G, K) for CCCP's (K, G) thresholds, (G, 1) for SCP's one threshold per group
        per_group = thresholds.T if thresholds.ndim == 2 else thresholds.reshape(-1, 1)
        floors = self._score().floors(per_group.reshape(-1), dtype)
        if floors is None:
            return None
        floors = floors.reshape(per_group.shape)
        table = np.broadcast_to(floors, (int(floors.shape[0]), int(self.n_classes_)))
        return lambda block, positions, out: np.greater_equal(block, table[positions], out=out)
