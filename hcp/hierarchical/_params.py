"""Checking and resolving HCP's parameters (the checks ``fit`` and loading run)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp._validation import (
    check_alpha,
    check_class_alpha,
    check_class_index,
    check_class_set,
    check_real,
)
from hcp.hierarchical import RULE_NAMES, UNATTAINABLE_NAMES, _EstimatorPart
from hcp.scores import background_mask
from hcp.tree import LabelTree

__all__ = ["ParamsMixin"]


class ParamsMixin(_EstimatorPart):
    """The parameter checks of :class:`hcp.HierarchicalConformalClassifier`."""

    def _resolve_occupied_alpha(
        self, n_classes: int, rare: np.ndarray, alpha: np.ndarray
    ) -> np.ndarray:
        resolved = np.full(n_classes, np.nan)
        value = self.occupied_alpha
        if isinstance(value, str):
            if value != "even":
                raise ValueError(f"occupied_alpha: unknown rule {value!r} (use 'even')")
            resolved[rare] = 1.0 - np.sqrt(1.0 - alpha[rare])
        elif isinstance(value, dict):
            keys = [check_class_index(k, n_classes, "occupied_alpha (a key)") for k in value]
            if sorted(keys) != rare.tolist():
                raise ValueError(
                    f"occupied_alpha: dict keys {sorted(keys)} must be exactly the rare classes "
                    f"{rare.tolist()}"
                )
            for key, a in zip(keys, value.values(), strict=True):
                resolved[key] = check_alpha(a, f"occupied_alpha[{key}]")
        elif np.ndim(value) == 0:
            resolved[rare] = check_alpha(value, "occupied_alpha")
        else:
            resolved[rare] = check_class_alpha(value, n_classes, "occupied_alpha")[rare]
        return resolved

    def _check_params(self, n_classes: int) -> dict:
        self._gate()
        for name, names in (("rule", RULE_NAMES), ("unattainable", UNATTAINABLE_NAMES)):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in names:
                raise ValueError(f"{name}: unknown choice {value!r}; choose one of {list(names)}")
        check_real(self.epsilon, "epsilon", low=0, low_open=True)
        background = background_mask(n_classes, self.empty_class)
        if not background.any():
            raise ValueError("empty_class: HCP needs at least one background class, got none")
        if self.rare_classes is None:
            raise ValueError("rare_classes: HCP needs at least one rare class (e.g. person)")
        rare = check_class_set(self.rare_classes, n_classes, "rare_classes")
        if rare.size == 0:
            raise ValueError("rare_classes: HCP needs at least one rare class (e.g. person)")
        if background[rare].any():
            raise ValueError(
                f"rare_classes: {rare.tolist()} includes a background class "
                f"(empty_class={self.empty_class!r})"
            )
        is_rare = np.zeros(n_classes, dtype=bool)
        is_rare[rare] = True
        alpha = check_class_alpha(self.alpha, n_classes)
        alpha[background] = np.nan
        tree, gated_nodes = self._resolve_tree(n_classes, background, is_rare)
        risk = np.full(n_classes, np.nan)
        if self.occupied_risk is not None:
            if gated_nodes.size:
                # The per-scan certificate covers the top gate only; node gates below it are
                # voxel quantiles whose rank argument assumes a voxel-quantile top gate.
                raise ValueError("occupied_risk: not combined with a tree whose nodes below "
                                 "'occupied' carry gates (use tree=None or a two-level tree)")
            risk[rare] = self._resolve_rare_rates(self.occupied_risk, "occupied_risk",
                                                  n_classes, rare)
        return {
            "background_": background,
            "rare_classes_": rare,
            "is_rare_": is_rare,
            "alpha_": alpha,
            "occupied_alpha_": self._resolve_occupied_alpha(n_classes, rare, alpha),
            "tree_": tree,
            "gated_nodes_": gated_nodes,
            "occupied_risk_": risk,
            "gate_scan_risk_": np.full(n_classes, np.nan),
            "gate_scan_empirical_risk_": np.full(n_classes, np.nan),
            "n_scans_": 0,
        }

    def _resolve_tree(self, n_classes: int, background: np.ndarray,
                      is_rare: np.ndarray) -> tuple[LabelTree, np.ndarray]:
        """The label tree (``tree=None``: background | everything else) and the internal
        positions of the nodes below ``occupied`` that carry a gate (those with rare leaves)."""
        if self.tree is None:
            return LabelTree.two_level(n_classes, np.flatnonzero(background)), np.zeros(
                0, dtype=np.int64)
        if isinstance(self.tree, LabelTree):
            tree = self.tree
        elif isinstance(self.tree, dict):
            tree = LabelTree.from_dict(self.tree, n_classes=n_classes)
        else:
            raise TypeError(f"tree: expected None, a LabelTree or a dict, got "
                            f"{type(self.tree).__name__}")
        if tree.n_classes != n_classes:
            raise ValueError(f"tree: has {tree.n_classes} classes, the data {n_classes}")
        top = tree.children(tree.root)
        leaves = [set(tree.leaves(node).tolist()) for node in top]
        expected = set(np.flatnonzero(background).tolist())
        if len(top) != 2 or expected not in leaves:
            raise ValueError(
                f"tree: HCP needs the root's children to be two nodes, the background classes "
                f"{sorted(expected)} and the rest (the gate's 'occupied'); the root "
                f"{tree.root!r} has {top}"
            )
        occupied = top[1 - leaves.index(expected)]
        if isinstance(occupied, int):
            return tree, np.zeros(0, dtype=np.int64)
        k = tree.n_classes
        top_index = tree.node_index(occupied)
        below = [j for j in range(len(tree.internal_nodes))
                 if j + k != top_index and tree.membership[j].any()
                 and bool((tree.membership[j] <= tree.membership[top_index - k]).all())]
        gated = np.array([j for j in below if is_rare[tree.membership[j]].any()],
                         dtype=np.int64)
        if gated.size and self.rule != "direct":
            names = [tree.internal_nodes[j] for j in gated]
            raise ValueError(f"tree: nodes below {occupied!r} carry gates ({names}), which "
                             "only rule='direct' calibrates")
        return tree, gated

    @staticmethod
    def _resolve_rare_rates(value: Any, name: str, n_classes: int, rare: np.ndarray
                            ) -> np.ndarray:
        """One rate for every rare class, ``{class: rate}`` or a per-class array, at ``rare``."""
        if isinstance(value, dict):
            keys = [check_class_index(k, n_classes, f"{name} (a key)") for k in value]
            if sorted(keys) != rare.tolist():
                raise ValueError(f"{name}: dict keys {sorted(keys)} must be exactly the rare "
                                 f"classes {rare.tolist()}")
            rates = dict(zip(keys, value.values(), strict=True))
            return np.array([check_alpha(rates[y], f"{name}[{y}]") for y in rare.tolist()])
        if np.ndim(value) == 0:
            return np.full(rare.shape[0], check_alpha(value, name))
        return check_class_alpha(value, n_classes, name)[rare]
