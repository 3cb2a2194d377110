"""Hierarchical conformal prediction (HCP, Algorithm 1 of the α-OCC paper, and a direct rule).

Two levels. The geometric level decides "occupied or background" with conformal thresholds
calibrated on the rare classes ``Y_r`` only, so that each rare class is flagged as occupied with
probability at least ``1 - α_o^y``. The semantic level then builds class-conditional LAC sets
for the rows flagged occupied. ``rule="paper"`` calibrates them at the per-class level ``α_s^y``
of Proposition 1 (plug-in: coverage ``(1 - α_s^y)(1 - α_o^y) = 1 - α_y`` with the empirical
``α_o^y``); ``rule="direct"`` (the default) runs one conformal step per class over all of its
calibration rows on the composite score "``1 - p_y`` if the row passes the gate, +inf
otherwise", which is exact for every class the gate is not fitted on (docs/math.md). A class
whose target the gate cannot reach is calibrated without the gate (``unattainable="cccp"``).
"""

# ruff: noqa: E402

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the estimator's parts (its mixins, below) read the estimator's attributes
    _EstimatorPart = Any
else:
    _EstimatorPart = object

#: How the semantic level is calibrated: one conformal step per class over all of its rows
#: through the gate (``"direct"``), or Proposition 1's plug-in level (``"paper"``).
RULE_NAMES = ("direct", "paper")
#: What a class gets whose target the gate cannot reach: its CCCP threshold on every row
#: (``"cccp"``), or Algorithm 1's +inf inside the gate (``"keep"``).
UNATTAINABLE_NAMES = ("cccp", "keep")

#: The direct rule calibrates a class without the gate when its gated sets would hold more
#: than this many times its CCCP set entries on the calibration rows. The margin keeps the
#: choice away from near-ties, where a choice that flips from one calibration set to the next
#: would cost coverage (docs/math.md, "The fallback").
SIZE_MARGIN = 1.25

# The modules below read the constants above, so they are imported after them (E402); the
# private names are those hcp/hierarchical.py had, still importable from here (F401).
from hcp._gate_bounds import SCREEN_MARGIN as _MARGIN  # noqa: F401
from hcp._gate_bounds import Float32KL as _Float32KL  # noqa: F401
from hcp._gate_bounds import float_floor as _float_floor  # noqa: F401
from hcp._gate_bounds import kl_lower_bound as _kl_lower_bound  # noqa: F401
from hcp._gate_bounds import kl_mass_floor as _kl_mass_floor  # noqa: F401
from hcp._gate_bounds import xlogx_over as _xlogx_over  # noqa: F401
from hcp.hierarchical._estimator import HierarchicalConformalClassifier
from hcp.hierarchical._gate import _gate_passes  # noqa: F401
from hcp.hierarchical._stages import (  # noqa: F401
    _direct_ranks,
    _GeometricStage,
    _NodeGateStage,
    _rank_bumps,
    _rows_needed,
    _SemanticStage,
    _SizeStage,
    _unreached_classes,
    _warn_fallback,
)
from hcp.scores import GEOMETRIC_SCORE_NAMES

# The estimator's home for pickles, documentation and error messages is this package (as it
# was when hcp/hierarchical.py was one module).
HierarchicalConformalClassifier.__module__ = __name__

__all__ = ["HierarchicalConformalClassifier", "GEOMETRIC_SCORE_NAMES", "RULE_NAMES",
           "UNATTAINABLE_NAMES", "SIZE_MARGIN"]
