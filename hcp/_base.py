"""What every conformal classifier shares: probabilities in, label mapping, ``to_json``."""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

from hcp import persistence
from hcp._array_api import (
    as_host,
    block_rows_for,
    check_device_values,
    contiguous,
    device_labels,
    device_of,
    device_probabilities,
    foreign_namespace,
    from_numpy,
    host_view,
    numpy_dtype,
    to_numpy,
)
from hcp._groups import (
    GROUP_ATTRIBUTES,
    GroupedStage,
    check_groups,
    group_codes,
    group_positions,
    warn_fallback,
)
from hcp._validation import (
    BLOCK_ROWS,
    as_probability_array,
    check_calibration_rows,
    check_estimator_classes,
    check_labels,
    check_n_classes,
    check_probability_values,
    map_labels,
    validated_blocks,
)
from hcp.calibration import CalibrationPlan, run_stages
from hcp.quantile import coverage_lower_bounds


class ConformalClassifierMixin(BaseEstimator):
    """Base of the conformal classifiers: validation, label mapping, ``predict``, persistence.

    Subclasses define ``_stages(n_classes)`` (their calibration, see :mod:`hcp.calibration`),
    ``_set_builder(dtype, xp=None, device=None)`` (returns a function ``(block, out=None)``
    from a block of probability rows to its sets, written into ``out`` when given; with
    ``xp``, a function of blocks of that namespace on ``device``)
    and ``_fitted_attributes``.
    """

    _fitted_attributes: tuple[str, ...] = ()
    #: Rows per validated block of ``predict_set`` and friends (an estimator whose per-block
    #: work has many steps takes larger blocks: fewer calls, each validated in cache-sized
    #: pieces).
    _predict_block_rows: int = BLOCK_ROWS

    # -- probabilities and labels --------------------------------------------------------
    def _raw_probabilities(self, X: Any) -> tuple[Any, str]:
        """The probabilities as given (``X`` or ``estimator.predict_proba(X)``) and their name."""
        if self.estimator is None:
            return X, "X"
        if not hasattr(self.estimator, "predict_proba"):
            raise TypeError("estimator: must have a predict_proba method (or pass None)")
        return self.estimator.predict_proba(X), "estimator.predict_proba(X)"

    def _probabilities(self, X: Any) -> tuple[np.ndarray, str]:
        """Probability array (values not yet checked) and its name for error messages."""
        raw, name = self._raw_probabilities(X)
        return as_probability_array(raw, name), name

    def _label_indices(self, y: Any, n_classes: int, n_rows: int) -> np.ndarray:
        if self.estimator is None:
            return check_labels(y, n_classes, n_rows, name="y")
        if not hasattr(self.estimator, "classes_"):
            raise TypeError("estimator: must have a classes_ attribute (a fitted classifier)")
        classes = check_estimator_classes(
            self.estimator.classes_, n_classes, "estimator.predict_proba(X)"
        )
        return map_labels(y, classes, n_rows, name="y")

    def _check_fitted(self) -> None:
        if not hasattr(self, "n_classes_"):
            raise NotFittedError(
                f"This {type(self).__name__} instance is not fitted yet; call fit(X, y) first."
            )

    def _map_blocks(self, X: Any, builder_name: str, width: int | None) -> Any:
        """Apply a per-block function (built once per call by ``builder_name(dtype, xp,
        device)``) to validated row blocks: numpy rows (a CPU tensor read through numpy, see
        :mod:`hcp.config`, gives its result as a tensor) or an Array API array on its device,
        in blocks checked where they live."""
        self._check_fitted()
        raw, name = self._raw_probabilities(X)
        xp = foreign_namespace(raw)
        host = None if xp is None else host_view(raw)
        if xp is not None and host is None:
            probabilities = self._device_input(raw, name, xp)
            device = device_of(probabilities)
            build = getattr(self, builder_name)(numpy_dtype(xp, probabilities.dtype), xp, device)
            n_rows, step = probabilities.shape[0], block_rows_for(device)
            parts = []
            for start in range(0, n_rows, step):
                block = contiguous(probabilities[start : min(start + step, n_rows), :])
                check_device_values(block, xp, name, offset=start)
                parts.append(build(block))
            if not parts:
                return build(probabilities)
            return parts[0] if len(parts) == 1 else xp.concat(parts, axis=0)
        probabilities = as_probability_array(raw if host is None else host, name)
        check_n_classes(probabilities, self.n_classes_, name)
        build = getattr(self, builder_name)(probabilities.dtype)
        shape = (probabilities.shape[0],) if width is None else (probabilities.shape[0], width)
        out = np.empty(shape, dtype=bool)
        for rows, block in validated_blocks(probabilities, name,
                                            block_rows=self._predict_block_rows):
            if width is None:
                out[rows] = build(block)
            else:  # set builders write their block of sets in place
                build(block, out[rows])
        # a CPU tensor: the numpy path on its memory, the result as a tensor (no copy)
        return out if xp is None else xp.asarray(out)

    # -- fit / predict ---------------------------------------------------------------------
    def _check_params(self, n_classes: int) -> dict[str, Any]:
        """Validate every parameter (the one check, at fit and by ``from_json``); return the
        fitted attributes they determine before any data is seen."""
        return {}

    def check_params(self, n_classes: int) -> dict[str, Any]:
        """Check every parameter for data of ``n_classes`` classes — the one check, run when
        a fit starts and when a file is loaded — and return the fitted attributes the
        parameters determine before any data is seen (e.g. CCCP's per-class ``alpha_``).

        Examples
        --------
        >>> import hcp
        >>> hcp.ClassConditionalConformalClassifier(alpha=0.2).check_params(3)["alpha_"].tolist()
        [0.2, 0.2, 0.2]
        """
        return self._check_params(n_classes)

    def check_saved_state(self, fitted: dict, derived: dict) -> None:
        """Check the fitted attributes read from a file (``fitted``, completed in place with
        their typed values) against each other and against what the parameters determine
        (``derived``, from :meth:`check_params`); a problem is a ``ValueError`` naming the
        field (see :mod:`hcp.persistence`)."""
        self._check_fitted_state(fitted, derived)

    def _check_fitted_state(self, fitted: dict, derived: dict) -> None:
        """:meth:`check_saved_state` of an estimator (each defines its own)."""
        raise NotImplementedError

    def _start_fit(self, n_classes: int) -> None:
        """Check the parameters and reset the learned state."""
        derived = self.check_params(n_classes)
        self.n_classes_ = n_classes
        self.classes_ = (
            np.arange(n_classes) if self.estimator is None else np.asarray(self.estimator.classes_)
        )
        for name, value in derived.items():
            setattr(self, name, value)

    def fit(self, X: Any, y: Any, groups: Any = None) -> ConformalClassifierMixin:
        """Calibrate on held-out data.

        Parameters
        ----------
        X : (n, K) probabilities if ``estimator`` is None, else the estimator's input.
        y : (n,) labels (class indices, or ``estimator.classes_`` values).
        groups : (n,) integers or None
            Mondrian groups (e.g. range bands, :func:`hcp.occ.range_groups`): one calibration
            per (class, group) — per group for SCP — so the guarantee holds within each group.
            A cell with too few rows for its target uses the threshold calibrated without
            groups and is named in ``group_fallback_`` and a warning. ``predict_set`` then
            needs the groups of the rows it is given.

        Returns
        -------
        self
        """
        if groups is not None:
            return self._fit_groups(X, y, groups)
        raw, name = self._raw_probabilities(X)
        probabilities, labels = self._calibration_rows(raw, y, name)
        n_rows, n_classes = (int(n) for n in probabilities.shape)
        check_calibration_rows(n_rows, name)
        plan = self.calibration_plan(n_classes)
        plan.set_rows(n_rows)
        run_stages(plan, probabilities, labels, name)
        plan.done()
        return self

    def calibration_plan(self, n_classes: int,
                         group_values: np.ndarray | None = None) -> CalibrationPlan:
        """The calibration ``fit``, ``fit_streaming`` and ``fit_dask`` run
        (:class:`hcp.calibration.CalibrationPlan`): making it checks the parameters and resets
        the learned state for data of ``n_classes`` classes (and sorted Mondrian
        ``group_values``, whose rows' labels are then ``label + K * position`` codes)."""
        return CalibrationPlan(self, n_classes, group_values)

    def _calibration_rows(self, raw: Any, y: Any, name: str) -> tuple[Any, Any]:
        """The probabilities (values checked later, block by block) and label indices of
        ``fit``: numpy arrays, or for an Array API array (not read through numpy, see
        :mod:`hcp.config`) arrays of its namespace on its device, checked there."""
        xp = foreign_namespace(raw)
        host = None if xp is None else host_view(raw)
        if xp is None or host is not None:
            probabilities = as_probability_array(raw if host is None else host, name)
            n_rows, n_classes = probabilities.shape
            return probabilities, self._label_indices(as_host(y), n_classes, n_rows)
        probabilities = device_probabilities(raw, xp, name)
        n_rows, n_classes = probabilities.shape
        device = device_of(probabilities)
        if self.estimator is None:
            return probabilities, device_labels(y, n_classes, n_rows, xp, device)
        labels = self._label_indices(as_host(y), n_classes, n_rows)
        return probabilities, from_numpy(labels, xp, device)

    # -- groups (Mondrian), see hcp._groups ------------------------------------------------
    _supports_groups: bool = False

    def _clear_groups(self) -> None:
        if self._supports_groups:
            for attribute in GROUP_ATTRIBUTES:
                setattr(self, attribute, None)

    def _fit_groups(self, X: Any, y: Any, groups: Any) -> ConformalClassifierMixin:
        if not self._supports_groups:
            raise ValueError(f"groups: {type(self).__name__} does not calibrate by groups")
        raw, name = self._raw_probabilities(X)
        if foreign_namespace(raw) is not None:  # exact on the host, as the device path is
            raw, y, groups = as_host(raw), as_host(y), as_host(groups)
        probabilities = as_probability_array(raw, name)
        n_rows, n_classes = probabilities.shape
        labels = self._label_indices(y, n_classes, n_rows)
        values, positions = np.unique(check_groups(groups, n_rows), return_inverse=True)
        plan = self.calibration_plan(n_classes, values)
        plan.set_rows(n_rows)
        codes = group_codes(labels, positions.reshape(-1), n_classes)
        run_stages(plan, probabilities, codes, name)
        return plan.done()

    def _grouped_stages(self, n_classes: int, n_user_groups: int):
        """The calibration stages with groups: each stage behind :class:`GroupedStage`
        (HCP runs its own, see :mod:`hcp._hierarchical_groups`); the stages read
        ``label + K * group position`` codes."""
        return [GroupedStage(stage, n_classes, n_user_groups, self._group_attributes)
                for stage in self._stages(n_classes)]

    def _group_attributes(self, thresholds: np.ndarray, counts: np.ndarray,
                          fallback: np.ndarray) -> dict[str, Any]:
        """The (own group, user group) thresholds, counts and fallback mask (and one warning
        naming the cells that fell back)."""
        warn_fallback(type(self).__name__, fallback, counts, self.group_values_)
        return {"group_thresholds_": thresholds, "group_counts_": counts,
                "group_fallback_": fallback}

    def _check_groups_at_predict(self, groups: Any) -> bool:
        """Whether this call uses groups (and that it agrees with how the model was fitted)."""
        fitted_with = getattr(self, "group_values_", None) is not None
        if groups is None and fitted_with:
            raise ValueError("groups: the model was calibrated with groups; pass the group of "
                             "every row (groups=...)")
        if groups is not None and not fitted_with:
            raise ValueError("groups: the model was calibrated without groups; fit with "
                             "groups=... to predict by group")
        return fitted_with

    def _grouped_set_builder(self, dtype: np.dtype, position: int):
        raise NotImplementedError

    def _grouped_table_builder(self, dtype: np.dtype):
        """Optionally, ``f(block, positions, out)`` writing every row's set at once (e.g. LAC:
        a per-group table of floors); ``None`` builds group by group."""
        return None

    def _map_groups(self, X: Any, groups: Any, occupied: bool = False) -> Any:
        """Sets by group: each group's rows get that group's thresholds (host computation;
        an Array API input gets its own namespace back). ``occupied``: HCP's gate by group,
        ``(n,)`` instead of sets."""
        raw, name = self._raw_probabilities(X)
        xp = foreign_namespace(raw)
        if xp is not None:
            device = device_of(raw)
            raw, groups = as_host(raw), as_host(groups)
        probabilities = as_probability_array(raw, name)
        check_n_classes(probabilities, self.n_classes_, name)
        positions = group_positions(groups, self.group_values_, probabilities.shape[0])
        builders: dict[int, Any] = {}
        out = np.empty(probabilities.shape[:1] if occupied else probabilities.shape, dtype=bool)
        by_table = None if occupied else self._grouped_table_builder(probabilities.dtype)
        make = getattr(self, "_grouped_occupied_builder" if occupied else
                       "_grouped_set_builder")
        for rows, block in validated_blocks(probabilities, name):
            where = positions[rows]
            part = out[rows]
            if by_table is not None:  # one comparison against each row's group's floors
                by_table(block, where, part)
                continue
            for position in np.unique(where).tolist():  # a few groups, not rows
                if position not in builders:
                    builders[position] = make(probabilities.dtype, position)
                chosen = np.flatnonzero(where == position)
                part[chosen] = builders[position](block[chosen])
        return out if xp is None else from_numpy(out, xp, device)

    def predict_set(self, X: Any, groups: Any = None) -> Any:
        """Prediction sets as a ``(n, K)`` boolean array (column j = ``classes_[j]``).

        A torch tensor (or any Array API array) gives a bool array of its namespace on its
        device, with exactly the sets numpy input gives. ``groups``: the rows' groups, required
        exactly when the model was fitted with groups (each group's own thresholds).
        """
        self._check_fitted()
        if self._check_groups_at_predict(groups):
            return self._map_groups(X, groups)
        return self._map_blocks(X, "_set_builder", self.n_classes_)

    def predict_node(self, X: Any, tree: Any = None, groups: Any = None) -> Any:
        """Per row, the node index of the deepest node of ``tree`` whose classes hold the
        row's set (:func:`hcp.tree.deepest_nodes`): the class itself for a one-class set,
        :data:`hcp.tree.NO_NODE` (-1) for an empty set. ``tree`` defaults to the estimator's
        own tree where it has one.

        Examples
        --------
        >>> import numpy as np
        >>> from hcp import ClassConditionalConformalClassifier, LabelTree
        >>> tree = LabelTree.from_dict({"empty": [0], "occupied": [1, 2]})
        >>> P = np.array([[0.8, 0.1, 0.1], [0.1, 0.5, 0.4], [0.1, 0.3, 0.6], [0.7, 0.2, 0.1]])
        >>> model = ClassConditionalConformalClassifier(alpha=0.4).fit(P, [0, 1, 2, 0])
        >>> model.predict_set(P).astype(int).tolist()
        [[1, 1, 1], [0, 1, 1], [0, 1, 1], [1, 1, 1]]
        >>> [tree.node_id(i) for i in model.predict_node(P, tree)]
        ['root', 'occupied', 'occupied', 'root']
        """
        from hcp.tree import LabelTree, deepest_nodes

        if tree is None:
            tree = getattr(self, "tree_", None)
        if not isinstance(tree, LabelTree):
            raise TypeError(f"tree: expected a LabelTree, got {type(tree).__name__}")
        self._check_fitted()
        if tree.n_classes != self.n_classes_:
            raise ValueError(f"tree: has {tree.n_classes} classes, the estimator was fitted "
                             f"with {self.n_classes_}")
        sets = self.predict_set(X, groups=groups)
        xp = foreign_namespace(sets)
        if xp is None:
            return deepest_nodes(sets, tree)
        return from_numpy(deepest_nodes(as_host(sets), tree), xp, device_of(sets))

    def predict(self, X: Any) -> np.ndarray:
        """The base model's point prediction (argmax), in ``classes_`` values.

        A tensor input gives a tensor of its namespace and device, unless ``classes_`` are not
        numbers (strings, objects), which no tensor holds: then a numpy array of them.
        """
        self._check_fitted()
        raw, name = self._raw_probabilities(X)
        xp = foreign_namespace(raw)
        host = None if xp is None else host_view(raw)
        numeric = self.classes_.dtype.kind in "biuf"
        if xp is not None and host is None:
            probabilities = self._device_input(raw, name, xp)
            check_device_values(probabilities, xp, name)
            best = xp.argmax(probabilities, axis=1)
            if not numeric:
                return self.classes_[to_numpy(best)]
            classes = from_numpy(self.classes_, xp, device_of(probabilities))
            return xp.take(classes, best)
        probabilities = as_probability_array(raw if host is None else host, name)
        check_n_classes(probabilities, self.n_classes_, name)
        check_probability_values(probabilities, name)
        predicted = self.classes_[np.argmax(probabilities, axis=1)]
        return predicted if xp is None or not numeric else xp.asarray(predicted)

    # -- guarantees --------------------------------------------------------------------------
    def _bound_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        """Per class (or one group): the calibration rows ``n`` and error rate ``α`` of the
        conformal step whose coverage is ``Beta(k, n + 1 - k)``; NaN α where none is."""
        raise NotImplementedError  # every estimator defines it

    def calibration_rows(self) -> np.ndarray:
        """Calibration rows behind each class's guarantee (``n`` of
        :meth:`coverage_lower_bound`; one entry for SCP)."""
        self._check_fitted()
        return self._bound_inputs()[0].copy()

    def coverage_lower_bound(self, delta: float = 0.05) -> Any:
        """Calibration-conditional coverage bound: with probability at least ``1 - delta`` over
        the calibration data, the coverage (per class; marginal for SCP) is at least this.

        With ``n`` calibration rows and rank ``k = ceil((n + 1)(1 - α)) <= n``, the coverage
        of the conformal threshold is ``Beta(k, n + 1 - k)`` distributed (exchangeable rows,
        no ties; ties only raise it), and the bound is that distribution's ``delta``-quantile
        (:func:`hcp.quantile.coverage_lower_bounds`); 1.0 where the threshold is ``+inf``.
        NaN where the estimator claims no such bound (see the estimator's notes).

        Parameters
        ----------
        delta : float
            Probability, over calibration sets, that the bound fails; in (0, 1).

        Returns
        -------
        float (SCP) or (K,) float array

        Examples
        --------
        >>> import numpy as np, hcp
        >>> P = np.tile([[0.9, 0.1], [0.2, 0.8]], (100, 1))
        >>> model = hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(P, [0, 1] * 100)
        >>> model.coverage_lower_bound(0.05).round(3).tolist()
        [0.848, 0.848]
        """
        self._check_fitted()
        counts, alphas = self._bound_inputs()
        return coverage_lower_bounds(counts, alphas, delta)

    # -- Array API inputs (torch tensors on any device, …): see hcp._array_api --------------
    def _device_input(self, raw: Any, name: str, xp: Any) -> Any:
        """Validated device probabilities with the fitted class count."""
        shape = tuple(raw.shape)
        if len(shape) == 2 and shape[1] != self.n_classes_:
            raise ValueError(
                f"{name}: has {shape[1]} classes, the estimator was fitted with "
                f"{self.n_classes_}"
            )
        return device_probabilities(raw, xp, name, check_values=False)

    # -- persistence -------------------------------------------------------------------------
    @classmethod
    def _legacy_fitted(cls, fitted: dict, version: int, params: dict) -> dict:
        """The JSON ``fitted`` object of a file of an older format ``version``, completed with
        what that version did not store (see :mod:`hcp.persistence`), given its JSON ``params``
        object; nothing by default."""
        return fitted

    def saved_params(self) -> dict[str, Any]:
        """The constructor parameters a saved file holds (all but ``estimator``), in the form
        JSON can hold: a score object becomes its name and parameters (a custom one, which has
        no name, is refused with a ``ValueError``).

        Examples
        --------
        >>> import hcp
        >>> from hcp.score_objects import RAPS
        >>> hcp.SplitConformalClassifier(score=RAPS(penalty=0.1)).saved_params()
        {'alpha': 0.1, 'score': 'raps', 'score_params': {'penalty': 0.1}}
        """
        return {k: v for k, v in self.get_params(deep=False).items() if k != "estimator"}

    def to_json(self) -> str:
        """Serialize parameters and fitted state to JSON (no pickle; ``estimator`` is not saved).

        A round trip through :meth:`from_json` reproduces the prediction sets bit for bit
        (see :mod:`hcp.persistence`).
        """
        return persistence.dumps(self)

    @classmethod
    def from_json(cls, text: str, estimator: Any = None) -> ConformalClassifierMixin:
        """Rebuild a fitted estimator from :meth:`to_json` output (optionally re-attaching the
        base ``estimator``)."""
        return persistence.loads(text, estimator=estimator, expected=cls)
