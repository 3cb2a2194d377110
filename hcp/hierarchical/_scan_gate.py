"""HCP's per-scan gate (``occupied_risk``): gate curves and their risk-controlled thresholds."""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp.hierarchical import _EstimatorPart
from hcp.risk import ConformalRiskControl, LossCurves

__all__ = ["ScanGateMixin"]


class ScanGateMixin(_EstimatorPart):
    """The per-scan gate of :class:`hcp.HierarchicalConformalClassifier`."""

    #: Per-scan gate curves given for the next fit (occupied_risk), consumed by it.
    _pending_gate_curves: dict | None = None

    def needs_gate_curves(self) -> bool:
        """True when the next fit needs per-scan gate curves (``occupied_risk`` is set and
        :meth:`set_gate_curves` has not given them)."""
        return self._scan_gated() and self._pending_gate_curves is None

    def set_gate_curves(self, curves: dict) -> Any:
        """Give the next fit the per-scan gate curves of the rare classes (``occupied_risk``).

        ``curves`` maps each rare class ``y`` to the :class:`hcp.risk.LossCurves` of its
        per-scan gate miss share under this model's geometric score (what
        :func:`hcp.occ.risk.scan_loss_curves` or
        :func:`hcp.occ.distributed.dask_scan_loss_curves` build with
        ``GateMiss(y, geometric_score, empty_class, epsilon)``), one sample per scan. The next
        ``fit`` / ``fit_stream`` / ``fit_dask`` uses them once.
        """
        if not isinstance(curves, dict) or not all(
            isinstance(value, LossCurves) for value in curves.values()
        ):
            raise TypeError("curves: expected a dict {rare class: hcp.risk.LossCurves}")
        sizes = {value.n_samples for value in curves.values()}
        if len(sizes) > 1:
            raise ValueError(f"curves: the rare classes' curves count different scans {sizes}")
        self._pending_gate_curves = dict(curves)
        return self

    def _gate_curves_from_rows(self, X: Any, y: Any, scan_index: Any) -> dict:
        """Each rare class's per-scan gate miss share from in-memory rows and their scans."""
        from hcp._array_api import as_host
        from hcp._validation import as_probability_array, check_probability_values

        raw, name = self._raw_probabilities(X)
        probabilities = as_probability_array(as_host(raw), name)
        n, k = probabilities.shape
        labels = self._label_indices(as_host(y), k, n)
        scans = np.asarray(as_host(scan_index))
        if scans.shape != (n,) or not np.issubdtype(scans.dtype, np.integer):
            raise ValueError(f"scan_index: expected {n} integer scan ids (one per row), got "
                             f"{scans.dtype} of shape {scans.shape}")
        _, owner = np.unique(scans, return_inverse=True)
        n_scans = int(owner.max()) + 1 if n else 0
        derived = self._check_params(k)
        background = np.flatnonzero(derived["background_"])
        curves = {}
        for target in derived["rare_classes_"].tolist():
            rows = np.flatnonzero(labels == target)
            block = probabilities[rows]
            check_probability_values(block, f"{name} (rows of rare class {target})")
            scores = self._gate().scores(block, labels[rows], empty_class=background,
                                         epsilon=self.epsilon)
            if rows.size == 0:
                raise ValueError(f"rare_classes: class {target} has no calibration rows; the "
                                 "per-scan gate cannot be calibrated")
            curves[target] = LossCurves.from_miss_shares(scores, owner[rows], n_scans)
        return curves

    def _install_scan_gates(self) -> None:
        """The rare classes' gate thresholds by conformal risk control over scans."""
        curves = self._pending_gate_curves
        self._pending_gate_curves = None
        if curves is None:
            raise ValueError("occupied_risk: no per-scan gate curves (fit with scan_index, "
                             "hcp.occ.fit_stream, or set_gate_curves first)")
        rare = self.rare_classes_
        if sorted(curves) != rare.tolist():
            raise ValueError(f"curves: keys {sorted(curves)} must be exactly the rare classes "
                             f"{rare.tolist()}")
        self.occupied_thresholds_ = np.full(self.n_classes_, np.nan)
        self.gate_controllers_ = {}
        for target in rare.tolist():
            try:
                controller = ConformalRiskControl(alpha=float(self.occupied_risk_[target]))
                controller.fit_curves(curves[target])
            except ValueError as error:
                raise ValueError(f"occupied_risk[{target}]: {error}") from None
            self.gate_controllers_[target] = controller
            self.occupied_thresholds_[target] = controller.threshold_
            self.gate_scan_risk_[target] = controller.adjusted_risk_
            self.gate_scan_empirical_risk_[target] = controller.empirical_risk_
            self.n_scans_ = controller.n_samples_
