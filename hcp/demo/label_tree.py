"""The demo's label-tree section: HCP with SemanticKITTI's taxonomy beside two-level HCP.

:func:`tree_section` fits both on a :class:`~hcp.demo.evaluation.VoxelRows`, and reports node
coverage, leaf coverage against the targets, and where
:meth:`~hcp.HierarchicalConformalClassifier.predict_node` answers (a leaf, a coarse internal
node, the root, or an empty set). Split from :mod:`hcp.demo.per_scan`, whose input checks it
shares.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from hcp import HierarchicalConformalClassifier, LabelTree
from hcp.demo._sections import (
    Section,
    _check_alpha,
    _check_rare,
    _check_rows,
    _check_target,
    _class_names,
    _fit,
    _number,
)
from hcp.metrics import average_set_size, class_coverage, coverage_gap, node_coverage
from hcp.tree import NO_NODE, deepest_nodes

__all__ = ["tree_section"]


def _default_tree() -> LabelTree:
    from hcp.occ.datasets import semantickitti

    return semantickitti.label_tree()


def _node_name(index: int, tree: LabelTree, names: Sequence[str]) -> str:
    if index == NO_NODE:
        return "(empty set)"
    if index < tree.n_classes:
        return names[index]
    return str(tree.node_id(index))


def _answers(nodes: np.ndarray, tree: LabelTree, background: np.ndarray,
             names: Sequence[str]) -> dict:
    """Where the deepest sure node lands: background leaf, occupied leaf, a coarse internal
    node, the root, or no node (an empty set)."""
    k = tree.n_classes
    n = int(nodes.shape[0])
    if n == 0:
        return {"n_rows": 0, "background_leaf": None, "occupied_leaf": None, "internal": None,
                "root": None, "empty_set": None, "by_node": {}}
    leaf = (nodes >= 0) & (nodes < k)
    background_leaf = leaf & background[np.clip(nodes, 0, k - 1)]
    root = nodes == tree.node_index(tree.root)
    values, counts = np.unique(nodes, return_counts=True)
    return {
        "n_rows": n,
        "background_leaf": float(background_leaf.mean()),
        "occupied_leaf": float((leaf & ~background_leaf).mean()),
        "internal": float(((nodes >= k) & ~root).mean()),
        "root": float(root.mean()),
        "empty_set": float((nodes == NO_NODE).mean()),
        "by_node": {_node_name(int(v), tree, names): float(c / n)
                    for v, c in zip(values.tolist(), counts.tolist(), strict=True)},
    }


def _node_targets(tree: LabelTree, alpha: np.ndarray, labels: np.ndarray,
                  background: np.ndarray) -> np.ndarray:
    """Per internal node, the coverage its leaves' targets imply: the support-weighted mean of
    ``1 - α_y`` over its leaves (a row is covered at the node when its class is kept, so the
    node inherits at least this); NaN for a node holding a background leaf (no target) or no
    test row."""
    k = tree.n_classes
    support = np.bincount(labels, minlength=k).astype(np.float64)
    membership = tree.membership
    weights = membership * support[None, :]
    targets = np.where(background, 0.0, 1.0 - np.nan_to_num(alpha, nan=0.0))
    totals = weights.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        implied = (weights @ targets) / totals
    holds_background = (membership & background[None, :]).any(axis=1)
    return np.where(holds_background | (totals == 0), np.nan, implied)


def tree_section(rows: Any, alpha: Any, rare_classes: Sequence[int], *,
                 tree: LabelTree | None = None, occupied_alpha: float = 0.1,
                 epsilon: float = 1e-3, class_names: Sequence[str] | None = None,
                 model: str = "base", geometric_score: str = "kl") -> Section:
    """HCP with a label tree against two-level HCP: node coverage, leaf coverage, and where
    the deepest sure node of a set lands.

    Both HCP models are fitted at ``alpha`` with the rare classes present in calibration at
    ``occupied_alpha`` (the direct rule). The tree model gates ``occupied`` and every node
    below it with a rare leaf (SemanticKITTI: ``human``); a class is kept only where every
    gate on its path passes, and each leaf keeps its class-conditional guarantee. If the
    estimator refuses the tree, the section says so (``status``) and reports the two-level
    model alone. The deepest sure node of a row is :func:`hcp.tree.deepest_nodes` of its set
    (what ``predict_node`` returns): a class for a one-class set, an internal node for a larger
    one, the root when the set spans ``empty`` and ``occupied``, and -1 (``empty_set``) for an
    empty set: a voxel the gate flagged whose classes all failed their thresholds.

    Parameters
    ----------
    rows : hcp.demo.evaluation.VoxelRows
    alpha : (K,) float
        Per-class target error rates.
    rare_classes : sequence of int
    tree : LabelTree, optional
        Default: SemanticKITTI's taxonomy (:func:`hcp.occ.datasets.semantickitti.label_tree`).
    occupied_alpha, epsilon, geometric_score
        HCP's gate, as in Table 2.
    class_names, model
        As for :func:`hcp.demo.per_scan.risk_section`.

    Returns
    -------
    Section
        ``summary`` (``summary["tree"][family]`` of the demo)::

            {"model": str, "status": "ok" | "refused", "message": str | None,
             "tree": {"internal_nodes": [str, ...], "depth": int, "spec": dict},
             "gated_nodes": [str, ...],             # the tree model's gates below the root
             "rare_classes": [int, ...], "occupied_alpha": float, "epsilon": float,
             "notes": [str, ...],
             "methods": {"HCP tree" | "HCP": {       # "HCP tree" absent when refused
                 "AvgSize": float, "CovGap": float,
                 "answers": ANSWERS, "rare_answers": {class name: ANSWERS}}},
             "avgsize_change": float | None,        # tree minus two-level
             "identical_sets_share": float | None,  # test rows with the same set
             "nodes": {node: {"depth", "n_leaves", "support", "coverage", "target_coverage",
                              "n_predicted", "precision", "two_level_coverage",
                              "two_level_n_predicted", "two_level_precision"}},
             "leaves": {class name: {"support", "coverage", "target_coverage",
                                     "two_level_coverage"}}}

            ANSWERS = {"n_rows": int, "background_leaf", "occupied_leaf", "internal", "root",
                       "empty_set": share of rows (float | None),
                       "by_node": {node or class name or "(empty set)": share}}

        ``target_coverage`` of a node is the support-weighted mean of its leaves' targets
        (``None`` for nodes holding the empty class, which has no target). ``table``
        (``tree_node_coverage.csv``): one row per (method, node) over internal nodes and
        leaves, columns ``model, method, kind, node, depth, n_leaves, support, coverage,
        target_coverage, n_predicted, precision``.

    Examples
    --------
    >>> from hcp.demo.evaluation import VoxelRows
    >>> rng = np.random.default_rng(0)
    >>> y = rng.choice(20, size=4000, p=np.r_[0.62, np.full(19, 0.02)])
    >>> P = rng.dirichlet(np.ones(20), size=4000) * 0.3
    >>> P[np.arange(4000), y] += 0.7
    >>> index, visible = np.zeros(2000, dtype=np.int64), np.ones(2000, dtype=bool)
    >>> rows = VoxelRows(P[:2000], y[:2000], index, visible, P[2000:], y[2000:], index,
    ...                  visible, test_frames=np.arange(4), test_offsets=np.arange(0, 2001, 500),
    ...                  calibration_frames=np.arange(4),
    ...                  calibration_offsets=np.arange(0, 2001, 500))
    >>> section = tree_section(rows, np.full(20, 0.1), [6, 7])
    >>> section.summary["gated_nodes"]
    ['occupied', 'human']
    >>> float(section.summary["nodes"]["human"]["support"]) > 0
    True
    """
    cal_p, cal_y, test_p, test_y, k = _check_rows(rows)
    alpha = _check_alpha(alpha, k)
    rare = _check_rare(rare_classes, k)
    target = _check_target(occupied_alpha, "occupied_alpha")
    names = _class_names(class_names, k)
    tree = _default_tree() if tree is None else tree
    if not isinstance(tree, LabelTree):
        raise TypeError(f"tree: expected a LabelTree, got {type(tree).__name__}")
    if tree.n_classes != k:
        raise ValueError(f"tree: has {tree.n_classes} classes, the rows {k}")
    notes: list[str] = []
    cal_counts = np.bincount(cal_y, minlength=k)
    present = [c for c in rare if cal_counts[c] > 0]
    for c in rare:
        if cal_counts[c] == 0:
            notes.append(f"{names[c]}: no calibration voxel; not a rare class of the gates")
    background = np.zeros(k, dtype=bool)
    background[0] = True
    base = {"model": model, "tree": {"internal_nodes": list(tree.internal_nodes),
                                     "depth": int(tree.depth), "spec": tree.to_dict()},
            "rare_classes": present, "occupied_alpha": target, "epsilon": float(epsilon),
            "notes": notes}
    columns = ["model", "method", "kind", "node", "depth", "n_leaves", "support", "coverage",
               "target_coverage", "n_predicted", "precision"]
    if not present:
        return Section({**base, "status": "refused", "gated_nodes": [],
                        "message": "no rare class has a calibration voxel: HCP cannot be "
                                   "calibrated",
                        "methods": {}, "avgsize_change": None, "identical_sets_share": None,
                        "nodes": {}, "leaves": {}}, pd.DataFrame(columns=columns))

    def hcp(with_tree: LabelTree | None) -> HierarchicalConformalClassifier:
        return HierarchicalConformalClassifier(
            alpha=alpha, rare_classes=present, occupied_alpha=target,
            geometric_score=geometric_score, epsilon=epsilon, tree=with_tree)

    two_level = _fit(hcp(None), cal_p, cal_y, notes, "HCP")
    status = "ok"
    tree_model: HierarchicalConformalClassifier | None = None
    message: str | None = None
    try:
        tree_model = _fit(hcp(tree), cal_p, cal_y, notes, "HCP tree")
    except ValueError as error:
        status, message = "refused", f"HCP with the tree was refused: {error}"
        notes.append(message)

    sets = {"HCP": two_level.predict_set(test_p)}
    if tree_model is not None:
        sets["HCP tree"] = tree_model.predict_set(test_p)
    methods: dict[str, dict] = {}
    tables: dict[str, pd.DataFrame] = {}
    coverages: dict[str, np.ndarray] = {}
    nodes_of: dict[str, np.ndarray] = {}
    for method in ("HCP tree", "HCP"):
        if method not in sets:
            continue
        nodes = deepest_nodes(sets[method], tree)
        nodes_of[method] = nodes
        methods[method] = {
            "AvgSize": float(average_set_size(sets[method])),
            "CovGap": _number(coverage_gap(sets[method], test_y, alpha)),
            "answers": _answers(nodes, tree, background, names),
            "rare_answers": {names[c]: _answers(nodes[test_y == c], tree, background, names)
                             for c in rare},
        }
        tables[method] = node_coverage(sets[method], test_y, tree)
        coverages[method] = class_coverage(sets[method], test_y)

    main = "HCP tree" if "HCP tree" in sets else "HCP"
    node_targets = _node_targets(tree, alpha, test_y, background)
    nodes_summary = {}
    for j, node in enumerate(tree.internal_nodes):
        row = tables[main].loc[node]
        entry = {"depth": int(row["depth"]), "n_leaves": int(row["n_leaves"]),
                 "support": int(row["support"]), "coverage": _number(row["coverage"]),
                 "target_coverage": _number(node_targets[j]),
                 "n_predicted": int(row["n_predicted"]), "precision": _number(row["precision"])}
        if main != "HCP":
            other = tables["HCP"].loc[node]
            entry.update(two_level_coverage=_number(other["coverage"]),
                         two_level_n_predicted=int(other["n_predicted"]),
                         two_level_precision=_number(other["precision"]))
        nodes_summary[node] = entry
    support = np.bincount(test_y, minlength=k)
    leaves_summary = {}
    for c in range(k):
        if background[c]:
            continue
        entry = {"support": int(support[c]), "coverage": _number(coverages[main][c]),
                 "target_coverage": _number(1.0 - alpha[c])}
        if main != "HCP":
            entry["two_level_coverage"] = _number(coverages["HCP"][c])
        leaves_summary[names[c]] = entry

    records = []
    for method, table in tables.items():
        nodes = nodes_of[method]
        frame = table.reset_index()
        frame.insert(0, "kind", "internal")
        frame["target_coverage"] = node_targets
        predicted = np.bincount(nodes[nodes >= 0], minlength=tree.n_nodes)[:k]
        right = np.bincount(nodes[(nodes >= 0) & (nodes < k) & (nodes == test_y)],
                            minlength=k)[:k]
        with np.errstate(invalid="ignore", divide="ignore"):
            leaf_frame = pd.DataFrame({
                "kind": "leaf", "node": names, "depth": tree.node_depths[:k], "n_leaves": 1,
                "support": support, "coverage": coverages[method],
                "target_coverage": np.where(background, np.nan, 1.0 - alpha),
                "n_predicted": predicted,
                "precision": np.where(predicted > 0, right / np.maximum(predicted, 1), np.nan)})
        part = pd.concat([frame, leaf_frame], ignore_index=True)
        part.insert(0, "method", method)
        part.insert(0, "model", model)
        records.append(part[columns])
    both = "HCP tree" in sets
    summary = {
        **base, "status": status, "message": message,
        "gated_nodes": _gated_names(tree_model) if tree_model is not None else [],
        "methods": methods,
        "avgsize_change": (methods["HCP tree"]["AvgSize"] - methods["HCP"]["AvgSize"])
        if both else None,
        "identical_sets_share": float((sets["HCP tree"] == sets["HCP"]).all(axis=1).mean())
        if both else None,
        "nodes": nodes_summary, "leaves": leaves_summary,
    }
    return Section(summary, pd.concat(records, ignore_index=True))


def _gated_names(model: HierarchicalConformalClassifier) -> list[str]:
    """The tree model's gated nodes: ``occupied`` (the top gate) and those below it."""
    tree = model.tree_
    top = [node for node in tree.children(tree.root)
           if not (isinstance(node, int) and model.background_[node])
           and not (isinstance(node, str) and model.background_[tree.leaves(node)].all())]
    return [str(node) for node in top] + [tree.internal_nodes[j] for j in model.gated_nodes_]
