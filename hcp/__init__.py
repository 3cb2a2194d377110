"""hcp — conformal prediction for imbalanced, hierarchical classification.

The core (this package's top-level modules) needs numpy, scipy, scikit-learn and pandas only;
``hcp.occ`` adds voxel grids and datasets, ``hcp.depth_up`` the Depth-UP torch modules.

``import hcp`` itself is light: the estimators, functions and submodules named in
:data:`__all__` are imported on first attribute access (PEP 562), so a program that needs only
part of the package (``hcp --help``, a reader of calibration files) never pays for
scikit-learn or pandas.

Examples
--------
>>> import hcp
>>> hcp.conformal_rank(9, 0.1)
9
"""

# The TYPE_CHECKING imports below exist for type checkers only (names listed in _LAZY):
# ruff: noqa: F401

from __future__ import annotations

from typing import TYPE_CHECKING

from hcp._lazy import lazy_attributes

__version__ = "0.1.0"

#: Public name -> ``(module, attribute)``; attribute ``None`` means the module itself. To export
#: a new name, add one row here and one import under ``TYPE_CHECKING`` below.
_LAZY: dict[str, tuple[str, str | None]] = {
    "SplitConformalClassifier": ("hcp.split", "SplitConformalClassifier"),
    "ClassConditionalConformalClassifier": (
        "hcp.class_conditional", "ClassConditionalConformalClassifier"),
    "HierarchicalConformalClassifier": ("hcp.hierarchical", "HierarchicalConformalClassifier"),
    "conformal_quantile": ("hcp.quantile", "conformal_quantile"),
    "conformal_rank": ("hcp.quantile", "conformal_rank"),
    "class_conditional_quantiles": ("hcp.quantile", "class_conditional_quantiles"),
    "load_json": ("hcp.persistence", "load_json"),
    "alpha": ("hcp.alpha", None),
    "persistence": ("hcp.persistence", None),
    "metrics": ("hcp.metrics", None),
    "scores": ("hcp.scores", None),
    "streaming": ("hcp.streaming", None),
    "tradeoff": ("hcp.tradeoff", None),
    "LabelTree": ("hcp.tree", "LabelTree"),
    "tree": ("hcp.tree", None),
    "ConformalRiskControl": ("hcp.risk", "ConformalRiskControl"),
    "risk": ("hcp.risk", None),
    "config_context": ("hcp.config", "config_context"),
    "get_config": ("hcp.config", "get_config"),
    "set_config": ("hcp.config", "set_config"),
    "score_objects": ("hcp.score_objects", None),
}

__all__ = list(_LAZY)

if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports these
    from hcp import (
        alpha,
        metrics,
        persistence,
        risk,
        score_objects,
        scores,
        streaming,
        tradeoff,
        tree,
    )
    from hcp.class_conditional import ClassConditionalConformalClassifier
    from hcp.config import config_context, get_config, set_config
    from hcp.hierarchical import HierarchicalConformalClassifier
    from hcp.persistence import load_json
    from hcp.quantile import class_conditional_quantiles, conformal_quantile, conformal_rank
    from hcp.risk import ConformalRiskControl
    from hcp.split import SplitConformalClassifier
    from hcp.tree import LabelTree


#: PEP 562: each name of the table is imported on first access (hcp._lazy).
__getattr__, __dir__ = lazy_attributes(__name__, _LAZY, globals())
