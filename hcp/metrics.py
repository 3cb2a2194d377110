"""Coverage metrics with the α-OCC paper's definitions (CovGap, AvgSize, occupied recall, ECE)."""

from __future__ import annotations

import numbers
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from hcp._array_api import (
    as_host,
    device_labels,
    device_of,
    foreign_namespace,
    namespace_of,
    take_labels,
    to_numpy,
)
from hcp._validation import check_class_alpha, check_labels, check_probabilities, check_sets
from hcp.scores import background_mask

__all__ = [
    "coverage",
    "class_coverage",
    "coverage_gap",
    "average_set_size",
    "occupied_recall",
    "expected_calibration_error",
    "confidence_bins",
    "report",
    "coverage_by_set_size",
    "coverage_by_group",
    "class_coverage_by_group",
    "node_coverage",
]


def _labels_like(y: Any, n_classes: int, n_rows: int, like: Any) -> Any:
    """Checked class indices, numpy for numpy ``like``, else int64 on ``like``'s device."""
    xp = foreign_namespace(like)
    if xp is None:
        return check_labels(as_host(y), n_classes, n_rows, name="y")
    return device_labels(y, n_classes, n_rows, xp, device_of(like))


def _class_rates(labels: Any, flags: Any, n_classes: int) -> Any:
    """Per class, the share of its rows whose flag is set (NaN for a class without rows), as
    float64 in the labels' namespace."""
    xp = namespace_of(labels)
    if foreign_namespace(labels) is None:  # numpy: two bincounts, no (n, K) one-hot
        support = np.bincount(labels, minlength=n_classes).astype(np.float64)
        hits = np.bincount(labels, weights=flags, minlength=n_classes)
    else:
        classes = xp.arange(n_classes, dtype=labels.dtype, device=device_of(labels))
        one_hot = labels[:, None] == classes[None, :]
        support = xp.astype(xp.sum(xp.astype(one_hot, xp.int64), axis=0), xp.float64)
        hits = xp.astype(xp.sum(xp.astype(one_hot & flags[:, None], xp.int64), axis=0),
                         xp.float64)
    safe = xp.where(support > 0, support, xp.ones_like(support))
    return xp.where(support > 0, hits / safe, xp.nan)


def _covered(sets: Any, y: Any) -> tuple[Any, Any, Any]:
    """The checked sets, labels, and whether each row's set holds its label."""
    sets = check_sets(sets)
    labels = _labels_like(y, sets.shape[1], sets.shape[0], sets)
    return sets, labels, take_labels(sets, labels, namespace_of(sets))


def coverage(sets: Any, y: Any) -> float:
    """Marginal coverage: fraction of rows whose set contains the true label.

    Examples
    --------
    >>> coverage([[True, False], [True, True]], [1, 1])
    0.5
    """
    _, _, covered = _covered(sets, y)
    xp = namespace_of(covered)
    n_rows = covered.shape[0]
    return float(xp.sum(xp.astype(covered, xp.int64))) / n_rows if n_rows else float("nan")


def class_coverage(sets: Any, y: Any) -> np.ndarray:
    """Per-class coverage ``c_y``: fraction of rows labelled ``y`` whose set contains ``y``
    (NaN for classes without rows); a device array of float64 for device sets.

    Examples
    --------
    >>> class_coverage([[True, False], [True, True], [False, False]], [0, 1, 1]).tolist()
    [1.0, 0.5]
    """
    sets, labels, covered = _covered(sets, y)
    return _class_rates(labels, covered, sets.shape[1])


def coverage_gap(sets: Any, y: Any, alpha: Any, empty_class: Any = 0) -> float:
    """CovGap: mean over non-empty classes present of ``|c_y - (1 - α_y)|``.

    Examples
    --------
    >>> sets = np.array([[True, False, False], [False, True, False], [False, False, False]])
    >>> coverage_gap(sets, [0, 1, 2], alpha=0.1)  # |1 - .9| and |0 - .9| averaged
    0.5
    """
    per_class = class_coverage(sets, y)
    if foreign_namespace(per_class) is not None:
        per_class = to_numpy(per_class)
    k = per_class.shape[0]
    alphas = _target_alphas(alpha, k, empty_class)
    keep = ~background_mask(k, empty_class) & ~np.isnan(per_class)
    if not keep.any():
        return float("nan")
    return float(np.mean(np.abs(per_class[keep] - (1.0 - alphas[keep]))))


def _target_alphas(alpha: Any, n_classes: int, empty_class: Any) -> np.ndarray:
    """Per-class targets; background entries may be NaN (they carry no target)."""
    if np.ndim(alpha) == 0:
        return check_class_alpha(alpha, n_classes)
    alphas = np.asarray(alpha, dtype=np.float64).copy()
    background = background_mask(n_classes, empty_class)
    if alphas.shape == (n_classes,):
        alphas[background] = 0.5  # any valid value: background entries are set to NaN below
    alphas = check_class_alpha(alphas, n_classes)
    alphas[background] = np.nan
    return alphas


def average_set_size(sets: Any, empty_class: Any = 0) -> float:
    """AvgSize: mean over ALL rows of ``|C(x) \\ {empty}|`` (background classes not counted).

    Examples
    --------
    >>> average_set_size([[True, True, False], [True, False, False]])
    0.5
    """
    sets = check_sets(sets)
    if sets.shape[0] == 0:
        return float("nan")
    xp = namespace_of(sets)
    columns = np.flatnonzero(~background_mask(sets.shape[1], empty_class))
    if foreign_namespace(sets) is None:
        kept = sets[:, columns]
    else:
        kept = xp.take(sets, xp.asarray(columns, device=device_of(sets)), axis=1)
    return float(xp.sum(xp.astype(kept, xp.int64))) / sets.shape[0]


def occupied_recall(occupied: Any, y: Any, n_classes: int) -> np.ndarray:
    """Per-class occupied recall: fraction of rows labelled ``y`` predicted occupied.

    Examples
    --------
    >>> occupied_recall([True, False, True], [1, 1, 2], 3).tolist()
    [nan, 0.5, 1.0]
    """
    mask = occupied if foreign_namespace(occupied) is not None else np.asarray(occupied)
    if mask.dtype != namespace_of(mask).bool or len(mask.shape) != 1:
        raise TypeError(
            f"occupied: expected a 1-D boolean array, got {mask.dtype} {tuple(mask.shape)}")
    labels = _labels_like(y, n_classes, mask.shape[0], mask)
    return _class_rates(labels, mask, n_classes)


_SPLIT = 134217729.0  # 2**27 + 1: Veltkamp's split of a float64 into two 26-bit halves


def confidence_bins(confidence: Any, n_bins: int) -> np.ndarray:
    """Equal-width bin of each confidence: ``b`` with ``b/n < c <= (b+1)/n`` (exact rationals),
    ``c = 0`` in bin 0.

    ``b = ceil(c n) - 1`` is computed exactly: the float64 product ``c n`` can round a value
    just above an integer down onto it (or an integer edge such as ``0.5 * 10`` is hit exactly by
    quantised float16 confidences), so where the product is an integer its rounding error —
    exact by Dekker's product on Veltkamp halves — decides the side.

    Examples
    --------
    >>> confidence_bins([0.5, 0.50001, 0.25, 1.0, 0.0], 10).tolist()
    [4, 5, 2, 9, 0]

    The value decides, not its decimal spelling: the float64 ``0.1`` is
    0.1000000000000000055…, just above 1/10, so it is in the second of ten bins.

    >>> confidence_bins([0.1, np.float16(0.5)], 10).tolist()
    [1, 4]
    """
    if isinstance(n_bins, bool) or not isinstance(n_bins, numbers.Integral):
        raise TypeError(f"n_bins: expected an integer, got {n_bins!r}")
    if not 1 <= n_bins < 2**26:
        raise ValueError(f"n_bins: must be in 1..2**26 - 1, got {n_bins}")
    c = np.asarray(confidence, dtype=np.float64)
    n = float(n_bins)
    product = c * n
    high = _SPLIT * c
    high = high - (high - c)
    error = (high * n - product) + (c - high) * n  # c n - product, exactly
    bins = np.ceil(product) + ((product == np.floor(product)) & (error > 0))
    return np.clip(bins.astype(np.int64) - 1, 0, n_bins - 1)


def expected_calibration_error(probabilities: Any, y: Any, n_bins: int = 15) -> float:
    """ECE with confidence = max probability and ``n_bins`` equal-width bins (L1, weighted).

    Bins are right-closed, ``(b/n, (b+1)/n]`` in exact arithmetic (:func:`confidence_bins`).

    Examples
    --------
    >>> expected_calibration_error([[0.9, 0.1], [0.6, 0.4]], [0, 1], n_bins=10)
    0.35
    """
    probabilities, y = as_host(probabilities), as_host(y)
    p = check_probabilities(probabilities)
    labels = check_labels(y, p.shape[1], p.shape[0], name="y")
    confidence_bins(np.empty(0), n_bins)  # n_bins is checked even when there are no rows
    if labels.size == 0:
        return float("nan")
    confidence = p.max(axis=1).astype(np.float64)
    correct = (np.argmax(p, axis=1) == labels).astype(np.float64)
    bins = confidence_bins(confidence, n_bins)
    conf_sum = np.bincount(bins, weights=confidence, minlength=n_bins)
    acc_sum = np.bincount(bins, weights=correct, minlength=n_bins)
    return float(np.abs(conf_sum - acc_sum).sum() / labels.size)


def _add_bounds(table: pd.DataFrame, model: Any, alphas: np.ndarray, background: np.ndarray,
                delta: float) -> None:
    """The calibration side of :func:`report`: rows, bounds, and too-small classes."""
    from hcp.quantile import minimum_calibration_size

    if not hasattr(model, "coverage_lower_bound"):
        raise TypeError(f"model: expected a fitted hcp conformal classifier, got "
                        f"{type(model).__name__}")
    bound = model.coverage_lower_bound(delta)
    rows = model.calibration_rows()
    k = table.shape[0]
    if np.ndim(bound) == 0:  # SCP: one marginal guarantee over all rows
        table.attrs["coverage_lower_bound"] = float(bound)
        targets = [("all classes", int(rows[0]), float(model.alpha))]
    else:
        if np.shape(bound) != (k,):
            raise ValueError(f"model: fitted with {np.shape(bound)[0]} classes, the sets have {k}")
        table["calibration_rows"] = rows
        table["coverage_lower_bound"] = bound
        targets = [(f"class {table['class'][c]}", int(rows[c]), float(alphas[c]))
                   for c in np.flatnonzero(~background)]
    short = [f"{name} has {n} calibration rows, its target {1 - a:.4g} needs at least "
             f"{minimum_calibration_size(a)}" for name, n, a in targets
             if n < minimum_calibration_size(a)]
    if short:
        warnings.warn("too few calibration rows for the target (the threshold is +inf): "
                      + "; ".join(short), UserWarning, stacklevel=3)


def report(
    sets: Any,
    y: Any,
    alpha: Any,
    *,
    empty_class: Any = 0,
    occupied: Any = None,
    class_names: Sequence[str] | None = None,
    model: Any = None,
    delta: float = 0.05,
) -> pd.DataFrame:
    """Per-class table of support, target and achieved coverage, gap and occupied recall.

    The summary numbers (``coverage_gap``, ``average_set_size``, ``coverage``) are in
    ``DataFrame.attrs``. Given the fitted ``model`` that made the sets, the table also holds
    each class's ``calibration_rows`` and ``coverage_lower_bound`` (the model's
    :meth:`~hcp.ClassConditionalConformalClassifier.coverage_lower_bound` at ``delta``; for
    SCP, whose bound is marginal, it is ``attrs["coverage_lower_bound"]``), and a warning names
    every class with too few calibration rows for its target to have a finite threshold,
    with the smallest count that would do.

    Examples
    --------
    >>> sets = np.array([[True, False, False], [False, True, False], [False, True, True]])
    >>> table = report(sets, [0, 1, 2], alpha=0.1)
    >>> table[["support", "coverage"]].to_dict("list")
    {'support': [1, 1, 1], 'coverage': [1.0, 1.0, 1.0]}
    >>> round(table.attrs["average_set_size"], 3)
    1.0
    """
    sets, y, occupied = as_host(sets), as_host(y), as_host(occupied)
    sets = check_sets(sets)
    k = sets.shape[1]
    labels = check_labels(y, k, sets.shape[0], name="y")
    alphas = _target_alphas(alpha, k, empty_class)
    per_class = class_coverage(sets, labels)
    background = background_mask(k, empty_class)
    names = list(class_names) if class_names is not None else [str(i) for i in range(k)]
    if len(names) != k:
        raise ValueError(f"class_names: expected {k} names, got {len(names)}")
    sizes = sets[:, ~background].sum(axis=1)
    support = np.bincount(labels, minlength=k)
    size_by_class = np.bincount(labels, weights=sizes, minlength=k)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_size = np.where(support > 0, size_by_class / support, np.nan)
    table = pd.DataFrame(
        {
            "class": names,
            "support": support,
            "target_coverage": np.where(background, np.nan, 1.0 - alphas),
            "coverage": per_class,
            "gap": np.where(background, np.nan, np.abs(per_class - (1.0 - alphas))),
            "mean_set_size": mean_size,
        }
    )
    if occupied is not None:
        table["occupied_recall"] = occupied_recall(occupied, labels, k)
    if model is not None:
        _add_bounds(table, model, alphas, background, delta)
    keep = ~background & (support > 0)
    table.attrs["coverage_gap"] = float(np.nanmean(table["gap"].to_numpy()[keep]))
    table.attrs["average_set_size"] = average_set_size(sets, empty_class)
    table.attrs["coverage"] = coverage(sets, labels)
    return table


def coverage_by_set_size(sets: Any, y: Any, *, empty_class: Any = None) -> pd.DataFrame:
    """Size-stratified coverage: for each set size present, its rows and their coverage.

    A method can reach its marginal target by covering large sets and missing small ones;
    this table shows whether the confident (small) sets keep the promise too. The size counts
    every class unless ``empty_class`` names background classes to leave out (as AvgSize does).

    Returns
    -------
    DataFrame with columns ``set_size``, ``n_rows``, ``share`` (of all rows), ``coverage``,
    one row per size present, in increasing size.

    Examples
    --------
    >>> sets = np.array([[True, False], [True, True], [False, True], [False, False]])
    >>> coverage_by_set_size(sets, [0, 1, 0, 1]).to_dict("list")
    {'set_size': [0, 1, 2], 'n_rows': [1, 2, 1], 'share': [0.25, 0.5, 0.25], \
'coverage': [0.0, 0.5, 1.0]}
    """
    sets, y = as_host(sets), as_host(y)
    sets, labels, covered = _covered(sets, y)
    counted = (np.ones(sets.shape[1], dtype=bool) if empty_class is None
               else ~background_mask(sets.shape[1], empty_class))
    sizes = sets[:, counted].sum(axis=1, dtype=np.int64)
    present, inverse = np.unique(sizes, return_inverse=True)
    rows = np.bincount(inverse, minlength=present.shape[0])
    hits = np.bincount(inverse, weights=covered, minlength=present.shape[0])
    n = max(labels.shape[0], 1)
    return pd.DataFrame({"set_size": present.astype(np.int64), "n_rows": rows.astype(np.int64),
                         "share": rows / n, "coverage": hits / np.maximum(rows, 1)})


def _group_index(groups: Any, n_rows: int, name: str = "groups") -> tuple[np.ndarray, np.ndarray]:
    from hcp._groups import check_groups

    values = check_groups(groups, n_rows, name)
    present, index = np.unique(values, return_inverse=True)
    return present, index.reshape(-1)


def class_coverage_by_group(sets: Any, y: Any, groups: Any) -> tuple[np.ndarray, np.ndarray]:
    """Class coverage within each group: ``(group values, (G, K) coverage)``, NaN where a
    group has no row of a class.

    Examples
    --------
    >>> sets = np.array([[True, False], [False, True], [True, False], [True, False]])
    >>> values, table = class_coverage_by_group(sets, [0, 1, 1, 0], [5, 5, 7, 7])
    >>> values.tolist(), table.tolist()
    ([5, 7], [[1.0, 1.0], [1.0, 0.0]])
    """
    sets, y, groups = as_host(sets), as_host(y), as_host(groups)
    sets, labels, covered = _covered(sets, y)
    values, index = _group_index(groups, labels.shape[0])
    k, g = sets.shape[1], values.shape[0]
    cell = index * k + labels
    support = np.bincount(cell, minlength=g * k).reshape(g, k).astype(np.float64)
    hits = np.bincount(cell, weights=covered, minlength=g * k).reshape(g, k)
    with np.errstate(invalid="ignore", divide="ignore"):
        return values, np.where(support > 0, hits / support, np.nan)


def coverage_by_group(sets: Any, y: Any, groups: Any, alpha: Any = None, *,
                      empty_class: Any = 0) -> pd.DataFrame:
    """Coverage per group (e.g. range band): rows, coverage, AvgSize and, with ``alpha``,
    CovGap within each group.

    Returns
    -------
    DataFrame, one row per group value present (sorted): ``group``, ``n_rows``,
    ``coverage``, ``average_set_size`` and ``coverage_gap`` (NaN without ``alpha``). The
    per-class coverages are in ``attrs["class_coverage"]`` (``(G, K)``, see
    :func:`class_coverage_by_group`).

    Examples
    --------
    >>> sets = np.array([[True, False], [False, True], [True, True], [True, False]])
    >>> table = coverage_by_group(sets, [0, 1, 1, 1], groups=[0, 0, 1, 1])
    >>> table[["group", "n_rows", "coverage", "average_set_size"]].to_dict("list")
    {'group': [0, 1], 'n_rows': [2, 2], 'coverage': [1.0, 0.5], 'average_set_size': [0.5, 0.5]}
    """
    sets, y, groups = as_host(sets), as_host(y), as_host(groups)
    sets, labels, covered = _covered(sets, y)
    values, index = _group_index(groups, labels.shape[0])
    per_class = class_coverage_by_group(sets, labels, values[index])[1]
    g = values.shape[0]
    rows = np.bincount(index, minlength=g)
    hits = np.bincount(index, weights=covered, minlength=g)
    occupied = ~background_mask(sets.shape[1], empty_class)
    sizes = np.bincount(index, weights=sets[:, occupied].sum(axis=1), minlength=g)
    gaps = np.full(g, np.nan)
    if alpha is not None:
        alphas = _target_alphas(alpha, sets.shape[1], empty_class)
        keep = occupied[None, :] & ~np.isnan(per_class)
        distance = np.where(keep, np.abs(per_class - (1.0 - alphas)[None, :]), 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            gaps = np.where(keep.any(axis=1), distance.sum(axis=1) / keep.sum(axis=1), np.nan)
    table = pd.DataFrame({"group": values, "n_rows": rows.astype(np.int64),
                          "coverage": hits / np.maximum(rows, 1),
                          "average_set_size": sizes / np.maximum(rows, 1),
                          "coverage_gap": gaps})
    table.attrs["class_coverage"] = per_class
    return table


def node_coverage(sets: Any, y: Any, tree: Any) -> pd.DataFrame:
    """Coverage of every internal node of a :class:`hcp.LabelTree`.

    For a node ``v`` and the rows whose true class lies under it (``support``):
    ``coverage`` is the share whose set keeps some class under ``v`` — "``v`` is in the set
    read at ``v``'s level", at least the class coverage of those rows, so class-conditional
    sets carry their targets up to every node. For the rows whose deepest sure node
    (:func:`hcp.tree.deepest_nodes`) is ``v`` (``n_predicted``), ``precision`` is the share
    whose true class lies under ``v``: how often "vehicle, for sure" is right.

    Returns
    -------
    DataFrame indexed by node name (``tree.internal_nodes`` order) with columns ``depth``,
    ``n_leaves``, ``support``, ``coverage``, ``n_predicted``, ``precision`` (NaN where a
    count is 0).

    Examples
    --------
    >>> from hcp import LabelTree
    >>> tree = LabelTree.from_dict({"empty": [0], "occupied": {"vehicle": [1, 2], "human": [3]}})
    >>> sets = np.array([[0, 1, 1, 0], [0, 0, 1, 0], [1, 0, 0, 0]], dtype=bool)
    >>> table = node_coverage(sets, [2, 1, 3], tree)
    >>> table.loc["vehicle", ["support", "coverage", "n_predicted", "precision"]].tolist()
    [2.0, 1.0, 1.0, 1.0]
    >>> float(table.loc["human", "coverage"])
    0.0
    """
    from hcp.tree import LabelTree, deepest_nodes

    if not isinstance(tree, LabelTree):
        raise TypeError(f"tree: expected a LabelTree, got {type(tree).__name__}")
    sets, y = as_host(sets), as_host(y)
    sets, labels, _ = _covered(sets, y)
    if sets.shape[1] != tree.n_classes:
        raise ValueError(f"sets: has {sets.shape[1]} classes, the tree has {tree.n_classes}")
    k = tree.n_classes
    membership = tree.membership  # (M, K)
    under = membership[:, labels].T  # (n, M): true class under node
    meets = (sets.astype(np.float32) @ membership.T.astype(np.float32)) > 0
    support = under.sum(axis=0)
    covered = (under & meets).sum(axis=0)
    deepest = deepest_nodes(sets, tree)
    predicted_internal = deepest >= k
    node = np.where(predicted_internal, deepest - k, 0)
    m = membership.shape[0]
    n_predicted = np.bincount(node[predicted_internal], minlength=m)
    right = membership[node, labels] & predicted_internal
    n_right = np.bincount(node[right], minlength=m)
    with np.errstate(invalid="ignore", divide="ignore"):
        table = pd.DataFrame(
            {"depth": tree.node_depths[k:], "n_leaves": membership.sum(axis=1),
             "support": support, "coverage": np.where(support > 0, covered / support, np.nan),
             "n_predicted": n_predicted,
             "precision": np.where(n_predicted > 0, n_right / n_predicted, np.nan)},
            index=pd.Index(tree.internal_nodes, name="node"),
        )
    return table
