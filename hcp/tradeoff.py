"""The geometric trade-off of HCP: occupied recall of a rare class against geometry IoU.

Raising the occupied-recall target of a rare class (person, bicyclist) loosens the geometric
gate, so more voxels are flagged occupied: the rare class is missed less often, but more empty
voxels are flagged too and the occupied-vs-empty IoU falls. The paper's Figure 4 plots this for
its three geometric scores; :func:`geometric_tradeoff` computes the data and
:func:`plot_geometric_tradeoff` draws it.

Whether HCP can give smaller sets than CCCP at all is a question about the base model, and
:func:`gate_headroom` answers it before any HCP is fitted: HCP saves only the set entries CCCP
puts on rows outside the gate, so the share of CCCP's non-background set mass outside the gate
bounds what HCP can save (:func:`plot_gate_headroom` draws it).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from hcp._validation import (
    check_alpha,
    check_class_alpha,
    check_class_set,
    check_labels,
    check_probabilities,
)
from hcp.class_conditional import ClassConditionalConformalClassifier
from hcp.hierarchical import GEOMETRIC_SCORE_NAMES, HierarchicalConformalClassifier
from hcp.quantile import minimum_calibration_size
from hcp.score_objects import geometric_score as gate_score
from hcp.scores import DEFAULT_EPSILON, background_mask

__all__ = ["gate_headroom", "geometric_tradeoff", "geometry_scores", "plot_gate_headroom",
           "plot_geometric_tradeoff", "DEFAULT_HEADROOM_ALPHAS"]

#: The occupied error rates :func:`gate_headroom` sweeps by default.
DEFAULT_HEADROOM_ALPHAS = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)


def geometry_scores(occupied: np.ndarray, truth_occupied: np.ndarray) -> dict[str, float]:
    """IoU, precision and recall of an occupied-vs-empty decision.

    Examples
    --------
    >>> geometry_scores(np.array([True, True, False]), np.array([True, False, True]))
    {'iou': 0.3333333333333333, 'precision': 0.5, 'recall': 0.5}
    """
    tp = int(np.count_nonzero(occupied & truth_occupied))
    fp = int(np.count_nonzero(occupied & ~truth_occupied))
    fn = int(np.count_nonzero(~occupied & truth_occupied))

    def ratio(a: int, b: int) -> float:
        return a / b if b else 0.0

    return {"iou": ratio(tp, tp + fp + fn), "precision": ratio(tp, tp + fp),
            "recall": ratio(tp, tp + fn)}


def geometric_tradeoff(
    calibration_probabilities: Any,
    calibration_labels: Any,
    test_probabilities: Any,
    test_labels: Any,
    rare_class: int,
    targets: Sequence[float] = (0.2, 0.3, 0.4, 0.5, 0.6),
    scores: Sequence[str] = GEOMETRIC_SCORE_NAMES,
    *,
    empty_class: Any = 0,
    epsilon: float = DEFAULT_EPSILON,
) -> pd.DataFrame:
    """Sweep the occupied-recall target of one rare class for each geometric score.

    For every score and target recall ``r``, HCP's geometric level is calibrated with
    ``rare_classes=[rare_class]`` and ``occupied_alpha = 1 - r``; on the test rows it reports the
    achieved occupied recall of the rare class and the IoU / precision / recall of the
    occupied-vs-empty decision against the true labels (background = ``empty_class``).

    Returns
    -------
    pandas.DataFrame
        Columns ``score, target_recall, achieved_recall, iou, precision, recall, threshold``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> y = rng.choice(3, size=4000, p=[0.9, 0.09, 0.01])
    >>> P = rng.dirichlet(np.ones(3), size=4000) * 0.4
    >>> P[np.arange(4000), y] += 0.6
    >>> table = geometric_tradeoff(P[:2000], y[:2000], P[2000:], y[2000:], rare_class=2,
    ...                            targets=[0.3, 0.6], scores=["kl"])
    >>> table[["score", "target_recall"]].values.tolist()
    [['kl', 0.3], ['kl', 0.6]]
    """
    cal = check_probabilities(calibration_probabilities, "calibration_probabilities")
    test = check_probabilities(test_probabilities, "test_probabilities")
    k = cal.shape[1]
    y_cal = check_labels(calibration_labels, k, cal.shape[0], "calibration_labels")
    y_test = check_labels(test_labels, k, test.shape[0], "test_labels")
    truth = ~background_mask(k, empty_class)[y_test]
    rows = []
    for score in scores:
        for target in targets:
            if not 0 < target < 1:
                raise ValueError(f"targets: {target} is not a recall strictly inside (0, 1)")
            model = HierarchicalConformalClassifier(
                alpha=0.5, rare_classes=[rare_class], occupied_alpha=1.0 - target,
                empty_class=empty_class, geometric_score=score, epsilon=epsilon,
            )
            with warnings.catch_warnings():
                # only the geometric level is used here; semantic targets are irrelevant
                warnings.simplefilter("ignore", UserWarning)
                model.fit(cal, y_cal)
            occupied = model.predict_occupied(test)
            in_class = y_test == rare_class
            achieved = float(occupied[in_class].mean()) if in_class.any() else float("nan")
            rows.append({"score": score, "target_recall": float(target),
                         "achieved_recall": achieved, **geometry_scores(occupied, truth),
                         "threshold": float(model.occupied_thresholds_[rare_class])})
    return pd.DataFrame(rows)


def plot_geometric_tradeoff(table: pd.DataFrame, no_cp_iou: float | None = None, ax=None,
                            title: str | None = None):
    """Plot geometry IoU against achieved occupied recall, one line per geometric score.

    Needs matplotlib (``pip install 'hcp-conformal[plot]'``). Returns the Axes.
    """
    try:
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover - exercised only without matplotlib
        raise ImportError("plot_geometric_tradeoff needs matplotlib: "
                          "pip install 'hcp-conformal[plot]'") from error
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.5))
    labels = {"kl": "KL score (Eq. 3)", "lac": "class score", "occupied": "occupied score"}
    for score, part in table.groupby("score", sort=False):
        part = part.sort_values("achieved_recall")
        ax.plot(100 * part["achieved_recall"], 100 * part["iou"], marker="o",
                label=labels.get(score, score))
    if no_cp_iou is not None:
        ax.axhline(100 * no_cp_iou, color="grey", linestyle="--", label="no CP (argmax)")
    ax.set_xlabel("occupied recall of the rare class (%)")
    ax.set_ylabel("geometry IoU (%)")
    if title:
        ax.set_title(title)
    ax.legend(frameon=False)
    ax.grid(alpha=0.3)
    return ax


def _auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(a positive row's value > a negative row's), ties counted half (Mann-Whitney)."""
    from scipy.stats import rankdata

    if positive.size == 0 or negative.size == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([positive, negative]))
    wins = ranks[: positive.size].sum() - positive.size * (positive.size + 1) / 2
    return float(wins / (positive.size * negative.size))


def gate_headroom(
    probabilities: Any,
    labels: Any,
    *,
    rare_classes: Any,
    alpha: Any,
    occupied_alpha: Sequence[float] = DEFAULT_HEADROOM_ALPHAS,
    empty_class: Any = 0,
    geometric_score: str = "kl",
    epsilon: float = DEFAULT_EPSILON,
) -> pd.DataFrame:
    """How much HCP's gate could save over CCCP on these rows, for each occupied error rate.

    For every ``α_o`` in ``occupied_alpha`` the gate of
    :class:`~hcp.HierarchicalConformalClassifier` (every rare class at ``α_o``) is fitted on the
    given rows, and CCCP (``alpha``, LAC) is fitted and evaluated on the same rows. HCP can only
    remove set entries from rows outside its gate, so ``cccp_mass_outside_gate`` — the share of
    CCCP's non-background set entries that fall on rows outside the gate — is an upper bound on
    the share of AvgSize HCP can save. A small value (CCCP's sets are already gate-shaped) says
    before any HCP is fitted that it cannot beat CCCP by much on this base model.

    Parameters
    ----------
    probabilities : (n, K) array
        Probability rows (held-out data, as for calibration).
    labels : (n,) int array
        True classes.
    rare_classes : int or collection of int
        The classes the gate is calibrated on.
    alpha : float or (K,) array
        CCCP's per-class error rates (entries of background classes may be NaN).
    occupied_alpha : sequence of float
        The gate's error rates to sweep (each in (0, 1)).
    empty_class : int or collection of int
        Background class(es).
    geometric_score : {"kl", "lac", "occupied"} or hcp.score_objects.GeometricScore
        The gate's score.
    epsilon : float
        ε of the KL reference.

    Returns
    -------
    pandas.DataFrame
        One row per ``α_o``: ``occupied_alpha``; ``flagged_share`` (rows the gate calls
        occupied, of all rows); ``occupied_share`` (non-background rows the gate passes, of all
        non-background rows: the gate's recall of the occupied rows); ``cccp_mass_outside_gate``.
        ``attrs["rare_vs_empty_auc"]`` maps each rare class to the AUC, rows of that class
        against background rows, of the geometric score (low = occupied) and of ``p_y``:
        ``{y: {"geometric": ..., "probability": ...}}``; ``attrs["cccp_average_set_size"]``
        is CCCP's AvgSize on the rows. ``attrs["unattainable_classes"]`` maps each
        non-background class whose target no calibration set of its size can certify (fewer
        rows than :func:`hcp.quantile.minimum_calibration_size` of its ``α_y``) to ``{"rows":
        n_y, "rows_needed": ...}``; CCCP's threshold is then +inf and the class sits in every
        set. ``attrs["cccp_mass_unattainable"]`` is the share of CCCP's non-background set
        entries that those classes fill. That part of the mass is where HCP's two rules part:
        the direct rule (``unattainable="cccp"``) keeps the class in every set as CCCP does,
        the only choice that keeps its guarantee; Algorithm 1 (``rule="paper",
        unattainable="keep"``) keeps it inside the gate only — smaller sets, with that class's
        coverage left to the gate and no guarantee. The remedy is a larger ``α_y`` for that
        class or more calibration rows, not another estimator.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> y = rng.choice(4, size=6000, p=[0.85, 0.1, 0.03, 0.02])
    >>> P = rng.dirichlet(np.ones(4), size=6000) * 0.4
    >>> P[np.arange(6000), y] += 0.6
    >>> table = gate_headroom(P, y, rare_classes=[3], alpha=0.1, occupied_alpha=[0.1, 0.5])
    >>> table.columns.tolist()
    ['occupied_alpha', 'flagged_share', 'occupied_share', 'cccp_mass_outside_gate']
    >>> bool((table["cccp_mass_outside_gate"] <= 1).all())
    True
    """
    p = check_probabilities(probabilities, "probabilities")
    k = p.shape[1]
    y = check_labels(labels, k, p.shape[0], "labels")
    rare = check_class_set(rare_classes, k, "rare_classes")
    background = background_mask(k, empty_class)
    if np.ndim(alpha) == 0:
        alphas = check_class_alpha(alpha, k)
    else:
        alphas = np.array(alpha, dtype=np.float64)
        if alphas.shape == (k,):
            alphas[background & np.isnan(alphas)] = 0.5  # background entries are not counted
        alphas = check_class_alpha(alphas, k)
    levels = [check_alpha(a, f"occupied_alpha[{i}]") for i, a in enumerate(occupied_alpha)]
    if not levels:
        raise ValueError("occupied_alpha: expected at least one occupied error rate, got none")
    score = gate_score(geometric_score)
    cccp = ClassConditionalConformalClassifier(alpha=alphas).fit(p, y)
    cccp_sets = cccp.predict_set(p)
    entries = cccp_sets[:, ~background].sum(axis=1)
    total_entries = int(entries.sum())
    truly = ~background[y]
    rows = []
    for level in levels:
        gate = HierarchicalConformalClassifier(
            alpha=0.5, rare_classes=rare, occupied_alpha=level, empty_class=empty_class,
            geometric_score=geometric_score, epsilon=epsilon,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # only the gate is used
            gate.fit(p, y)
        flagged = gate.predict_occupied(p)
        outside = int(entries[~flagged].sum())
        rows.append({
            "occupied_alpha": level,
            "flagged_share": float(flagged.mean()) if flagged.size else float("nan"),
            "occupied_share": float(flagged[truly].mean()) if truly.any() else float("nan"),
            "cccp_mass_outside_gate": outside / total_entries if total_entries else float("nan"),
        })
    table = pd.DataFrame(rows, columns=["occupied_alpha", "flagged_share", "occupied_share",
                                        "cccp_mass_outside_gate"])
    empty_rows = background[y]
    auc = {}
    background_classes = np.flatnonzero(background)
    options: dict[str, Any] = {"empty_class": background_classes, "epsilon": epsilon}
    label_free = None if score.per_class else -score.scores(p, **options)
    for c in rare.tolist():
        mine = y == c
        # negated scores: high = "looks occupied"; a floor score (the class score 1 - p_y)
        # ranks rows as p_y does, which is taken as it is (no rounding of 1 - p_y)
        if label_free is not None:
            geometric = label_free
        elif score.floors(np.zeros(1), np.float64) is not None:
            geometric = p[:, c].astype(np.float64)
        else:
            geometric = -score.scores(p, np.full(p.shape[0], c), **options)
        auc[c] = {"geometric": _auc(geometric[mine], geometric[empty_rows]),
                  "probability": _auc(p[mine, c].astype(np.float64),
                                      p[empty_rows, c].astype(np.float64))}
    table.attrs["rare_vs_empty_auc"] = auc
    table.attrs["cccp_average_set_size"] = total_entries / p.shape[0] if p.shape[0] else np.nan
    counts = np.bincount(y, minlength=k)
    unattainable = {}
    for c in np.flatnonzero(~background).tolist():
        needed = minimum_calibration_size(float(alphas[c]))
        if counts[c] < needed:
            unattainable[c] = {"rows": int(counts[c]), "rows_needed": int(needed)}
    filled = int(cccp_sets[:, list(unattainable)].sum()) if unattainable else 0
    table.attrs["unattainable_classes"] = unattainable
    table.attrs["cccp_mass_unattainable"] = filled / total_entries if total_entries else np.nan
    return table


def plot_gate_headroom(table: pd.DataFrame, ax=None, title: str | None = None):
    """Plot :func:`gate_headroom`'s shares against the occupied error rate α_o.

    Needs matplotlib (``pip install 'hcp-conformal[plot]'``), imported only when called.
    Returns the Axes.
    """
    try:
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover - exercised only without matplotlib
        raise ImportError("plot_gate_headroom needs matplotlib: "
                          "pip install 'hcp-conformal[plot]'") from error
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.5))
    x = table["occupied_alpha"]
    ax.plot(x, 100 * table["flagged_share"], marker="o", label="rows flagged occupied")
    ax.plot(x, 100 * table["occupied_share"], marker="s", label="occupied rows flagged")
    ax.plot(x, 100 * table["cccp_mass_outside_gate"], marker="^",
            label="CCCP set mass outside the gate (HCP's headroom)")
    ax.set_xlabel("occupied error rate α_o of the rare classes")
    ax.set_ylabel("share (%)")
    if title:
        ax.set_title(title)
    ax.legend(frameon=False, fontsize="small")
    ax.grid(alpha=0.3)
    return ax
