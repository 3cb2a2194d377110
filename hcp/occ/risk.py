"""Per-scan losses of occupancy for conformal risk control (:mod:`hcp.risk`).

Voxels of one scan are not exchangeable; scans are. The losses here are computed one scan at a
time, so that :class:`hcp.risk.ConformalRiskControl` can certify what an average *scan* sees:

* :class:`GateMiss` — the share of a scan's voxels of class ``y`` that the geometric gate
  ``s_geo(x) <= λ`` does not flag (the rare-class miss rate of HCP's geometric level);
* :class:`OccupiedMiss` — the same over every occupied (non-background) voxel;
* :class:`SemanticMiss` — the share of a scan's class-``y`` voxels whose HCP set lacks ``y``,
  as a function of ``y``'s semantic threshold (the fitted model's gate held fixed);
* any callable ``loss(probs, labels, valid, thresholds) -> (m,)`` losses of one scan.

Every miss share takes ``within=(near, far)``: only voxels inside VoxFormer's crop of ``far``
metres and outside the crop of ``near`` (:func:`hcp.occ.range_mask`) count.

**A scan without voxels that count has loss 0.** The risk is then an average over all scans,
those without the class included, and a class that is absent from most scans needs a laxer gate
for the same ``alpha``. For a statement about the scans that contain the class, keep only those
(:meth:`hcp.risk.LossCurves.with_items`): conditioning on a property of the scan keeps scans
exchangeable.

:func:`scan_loss_curves` builds the curves in one pass over the scans: exactly at every
breakpoint (each counted voxel's score; memory O(counted voxels)), or on a grid of thresholds
(memory O(scans x grid)). :func:`hcp.occ.fit_stream` with a :class:`~hcp.risk.ConformalRiskControl`
and :func:`hcp.occ.distributed.dask_scan_loss_curves` use the same per-scan step
(:func:`scan_loss`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np

from hcp._validation import check_class_index, check_class_set, check_probability_values
from hcp.occ.grid import grid_to_rows
from hcp.occ.ranges import check_ranges, range_mask
from hcp.risk import LossCurves, check_thresholds
from hcp.score_objects import GeometricScore
from hcp.score_objects import geometric_score as gate_score
from hcp.scores import DEFAULT_EPSILON, background_mask, lac_scores

__all__ = ["GateMiss", "MissShare", "OccupiedMiss", "SemanticMiss", "ScanLoss", "check_loss",
           "fit_risk_stream", "hcp_gate_curves", "loss_curves_from_scans", "scan_loss",
           "scan_loss_curves"]



class MissShare:
    """Base of the per-scan miss shares: the share of a scan's counted voxels whose score
    exceeds the threshold. Subclasses say which voxels count (:meth:`counted`) and how they
    are scored (:meth:`scores`)."""

    within: tuple[float, float] | None
    voxel_size: float

    def _check_within(self, within: Any, voxel_size: float) -> None:
        if within is None:
            self.within, self.voxel_size = None, float(voxel_size)
            return
        if not isinstance(within, tuple | list) or len(within) != 2:
            raise ValueError(f"within: expected (near, far) in metres, got {within!r}")
        near, far = within
        (far,), self.voxel_size = check_ranges([far], voxel_size)
        if near != 0:
            (near,), _ = check_ranges([near], voxel_size)
        if not 0 <= near < far:
            raise ValueError(f"within: near {near} must be below far {far}")
        self.within = (float(near), float(far))

    def _band(self, grid_shape: tuple) -> np.ndarray | None:
        if self.within is None:
            return None
        near, far = self.within
        band = range_mask(grid_shape, far, self.voxel_size)
        if near > 0:
            band &= ~range_mask(grid_shape, near, self.voxel_size)
        return band

    def counted(self, labels: np.ndarray, n_classes: int) -> np.ndarray:
        """(X, Y, Z) bool: the voxels whose misses count (before the valid mask and band)."""
        raise NotImplementedError

    def scores(self, rows: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Score of each counted voxel's row: missed at ``λ`` iff its score exceeds ``λ``."""
        raise NotImplementedError

    def voxel_scores(self, probs: Any, labels: Any, valid: Any = None, *, logits: bool = False,
                     ignore_index: int = 255) -> np.ndarray:
        """The scores of one scan's counted voxels (``(k,)`` float64, C order of the grid)."""
        labels = np.asarray(labels)
        shape = np.shape(probs)
        if len(shape) != 4 or labels.shape != tuple(shape[1:]):
            raise ValueError(f"probs: expected (K, X, Y, Z) with labels (X, Y, Z), got "
                             f"{tuple(shape)} and {labels.shape}")
        mask = self.counted(labels, int(shape[0]))
        band = self._band(labels.shape)
        if band is not None:
            mask &= band
        if valid is not None:
            mask &= np.asarray(valid, dtype=bool)
        rows = grid_to_rows(probs, labels, mask, logits=logits, ignore_index=ignore_index)
        check_probability_values(rows.rows, "probs (counted voxels)")
        assert rows.labels is not None
        return self.scores(rows.rows, rows.labels.astype(np.int64))


class GateMiss(MissShare):
    """Share of a scan's class-``y`` voxels that the geometric gate ``s_geo <= λ`` misses.

    The gate of :class:`hcp.HierarchicalConformalClassifier` with the same
    ``geometric_score``, ``empty_class`` and ``epsilon`` flags a voxel iff its score is at most
    the threshold (``"lac"``: ``1 - p_y``), so this loss at ``λ`` is the share of the scan's
    class-``y`` voxels that a gate at ``λ`` leaves unflagged.

    Parameters
    ----------
    target_class : int
        The class ``y`` (e.g. person).
    geometric_score : {"kl", "lac", "occupied"} or hcp.score_objects.GeometricScore
    empty_class : int or collection of int
        Background class(es).
    epsilon : float
        ε of the KL reference.
    within : (near, far) in metres, optional
        Count only voxels in this range band (see the module doc).
    voxel_size : float
        Metres per voxel, for ``within``.

    Examples
    --------
    >>> probs = np.zeros((3, 2, 1, 1)); probs[:, 0, 0, 0] = [0.2, 0.1, 0.7]
    >>> probs[:, 1, 0, 0] = [0.6, 0.1, 0.3]
    >>> labels = np.full((2, 1, 1), 2)
    >>> GateMiss(2, geometric_score="lac").voxel_scores(probs, labels).round(2).tolist()
    [0.3, 0.7]
    """

    def __init__(self, target_class: int, geometric_score: str | GeometricScore = "kl",
                 empty_class: Any = 0, epsilon: float = DEFAULT_EPSILON, within: Any = None,
                 voxel_size: float = 0.2):
        self.target_class = target_class
        self.geometric_score = geometric_score
        self.gate = gate_score(geometric_score)
        self.empty_class = empty_class
        self.epsilon = epsilon
        self._check_within(within, voxel_size)

    def counted(self, labels, n_classes):
        y = check_class_index(self.target_class, n_classes, "target_class")
        if background_mask(n_classes, self.empty_class)[y]:
            raise ValueError(f"target_class: {y} is a background class")
        return labels == y

    def scores(self, rows, labels):
        return self.gate.scores(rows, labels, empty_class=self.empty_class,
                                epsilon=self.epsilon)

    def __repr__(self) -> str:
        band = "" if self.within is None else f", within={self.within}"
        return f"GateMiss({self.target_class}, geometric_score={self.geometric_score!r}{band})"


class OccupiedMiss(MissShare):
    """Share of a scan's occupied (non-background) voxels that the geometric gate misses.

    ``"kl"`` and ``"occupied"`` gates score a voxel without its label; a per-class gate (the
    ``"lac"`` gate of HCP) flags a voxel when some rare class passes, so with one threshold for
    all of ``rare_classes`` its score is the smallest over the rare classes (``"lac"``:
    ``1 - max_{r in rare} p_r``).

    Examples
    --------
    >>> probs = np.zeros((3, 3, 1, 1)); probs[:, :, 0, 0] = [[.9, .2, .5], [.05, .5, .2],
    ...                                                      [.05, .3, .3]]
    >>> labels = np.array([0, 1, 2]).reshape(3, 1, 1)
    >>> OccupiedMiss(geometric_score="occupied").voxel_scores(probs, labels).round(2).tolist()
    [0.2, 0.5]
    """

    def __init__(self, geometric_score: str | GeometricScore = "kl", empty_class: Any = 0,
                 epsilon: float = DEFAULT_EPSILON, rare_classes: Any = None,
                 within: Any = None, voxel_size: float = 0.2):
        self.geometric_score = geometric_score
        self.gate = gate_score(geometric_score)
        if self.gate.per_class and rare_classes is None:
            raise ValueError(f"rare_classes: the {self.gate.name or self.gate!r} gate needs the "
                             "rare classes it flags")
        self.empty_class = empty_class
        self.epsilon = epsilon
        self.rare_classes = rare_classes
        self._check_within(within, voxel_size)

    def counted(self, labels, n_classes):
        background = np.flatnonzero(background_mask(n_classes, self.empty_class))
        return ~np.isin(labels, background)

    def scores(self, rows, labels):
        options = {"empty_class": self.empty_class, "epsilon": self.epsilon}
        if not self.gate.per_class:
            return self.gate.scores(rows, **options)
        rare = check_class_set(self.rare_classes, rows.shape[1], "rare_classes")
        best = np.full(rows.shape[0], np.inf)
        for r in rare.tolist():  # a few rare classes, vectorized over rows
            np.minimum(best, self.gate.scores(rows, np.full(rows.shape[0], r), **options),
                       out=best)
        return best


class SemanticMiss(MissShare):
    """Share of a scan's class-``y`` voxels whose HCP set lacks ``y``, against ``y``'s
    semantic threshold ``λ`` (the fitted model's geometric gate held fixed).

    A voxel the gate does not flag is missed at every ``λ`` (score ``+inf``); a flagged one
    is missed when ``1 - p_y > λ``. The loss cannot fall below the scan's gate miss rate.

    Parameters
    ----------
    model : fitted HierarchicalConformalClassifier (with ``estimator=None``)
    target_class : int
    within, voxel_size
        As for :class:`GateMiss`.
    """

    def __init__(self, model: Any, target_class: int, within: Any = None,
                 voxel_size: float = 0.2):
        if not hasattr(model, "predict_occupied"):
            raise TypeError("model: expected a HierarchicalConformalClassifier")
        model._check_fitted()
        self.model = model
        self.target_class = check_class_index(target_class, model.n_classes_, "target_class")
        if model.background_[self.target_class]:
            raise ValueError(f"target_class: {self.target_class} is a background class")
        self._check_within(within, voxel_size)

    def counted(self, labels, n_classes):
        return labels == self.target_class

    def scores(self, rows, labels):
        gated = np.asarray(self.model.predict_occupied(rows))
        semantic = lac_scores(rows, labels)
        return np.where(gated, semantic, np.inf)


class ScanLoss(NamedTuple):
    """One scan's contribution to the loss curves (:func:`scan_loss`).

    Exactly one of ``scores`` (the counted voxels' scores: exact breakpoints), ``misses``
    (counted voxels missed at each grid threshold) and ``losses`` (a user loss on the grid)
    is set; ``n_voxels`` is the number of counted voxels (-1 for a user loss).
    """

    scores: np.ndarray | None
    misses: np.ndarray | None
    losses: np.ndarray | None
    n_voxels: int


def check_loss(loss: Any, thresholds: np.ndarray | None) -> None:
    """A miss share, or a callable with a grid of thresholds (TypeError / ValueError)."""
    if isinstance(loss, MissShare):
        return
    if not callable(loss):
        raise TypeError(f"loss: expected GateMiss, OccupiedMiss, SemanticMiss or a callable "
                        f"loss(probs, labels, valid, thresholds), got {type(loss).__name__}")
    if thresholds is None:
        raise ValueError("thresholds: a callable loss needs a grid of thresholds")


def scan_loss(loss: Any, scan: Any, thresholds: Any = None, *, index: int = 0,
              logits: bool = False, ignore_index: int = 255) -> ScanLoss:
    """The loss of one scan ``(probs, labels)`` or ``(probs, labels, valid)``.

    A miss share gives its counted voxels' scores (``thresholds=None``) or its misses at each
    grid threshold; a callable gives ``loss(probs, labels, valid, thresholds)``.

    Examples
    --------
    >>> probs = np.zeros((3, 2, 1, 1)); probs[:, 0, 0, 0] = [0.2, 0.1, 0.7]
    >>> probs[:, 1, 0, 0] = [0.6, 0.1, 0.3]
    >>> part = scan_loss(GateMiss(2, "lac"), (probs, np.full((2, 1, 1), 2)), [0.5, 0.8])
    >>> part.misses.tolist(), part.n_voxels
    ([1, 0], 2)
    """
    grid = None if thresholds is None else check_thresholds(thresholds)
    check_loss(loss, grid)
    if not isinstance(scan, tuple | list) or len(scan) not in (2, 3):
        raise TypeError(f"scans: item {index} must be (probs, labels) or (probs, labels, valid)")
    probs, labels = scan[0], scan[1]
    valid = scan[2] if len(scan) == 3 else None
    if labels is None:
        raise ValueError(f"scans: item {index} has no labels; a loss needs them")
    try:
        if isinstance(loss, MissShare):
            scores = np.sort(loss.voxel_scores(probs, labels, valid, logits=logits,
                                               ignore_index=ignore_index))
            if grid is None:
                return ScanLoss(scores, None, None, int(scores.shape[0]))
            missed = scores.shape[0] - np.searchsorted(scores, grid, side="right")
            return ScanLoss(None, missed.astype(np.int64), None, int(scores.shape[0]))
        values = np.asarray(loss(probs, labels, valid, grid), dtype=np.float64)
    except (ValueError, TypeError) as error:
        raise type(error)(f"scan {index}: {error}") from None
    assert grid is not None
    if values.shape != grid.shape:
        raise ValueError(f"scan {index}: the loss returned shape {values.shape}, expected "
                         f"{grid.shape} (one loss per threshold)")
    return ScanLoss(None, None, values, -1)


def loss_curves_from_scans(parts: Iterable[ScanLoss], thresholds: Any = None,
                           bound: float = 1.0) -> LossCurves:
    """The :class:`~hcp.risk.LossCurves` of per-scan :class:`ScanLoss` parts, scan ``i`` =
    sample ``i`` (``bound`` is a user loss's largest value; miss shares have 1)."""
    parts = list(parts)
    if not parts:
        raise ValueError("scans: no scans")
    kinds = {(p.scores is not None, p.misses is not None) for p in parts}
    if len(kinds) != 1:
        raise ValueError("parts: mixed kinds of scan losses")
    first = parts[0]
    if first.scores is not None:
        n_items = np.array([p.n_voxels for p in parts], dtype=np.int64)
        owners = np.repeat(np.arange(len(parts)), n_items)
        scores = np.concatenate([np.asarray(p.scores) for p in parts])
        return LossCurves.from_miss_shares(scores, owners, len(parts))
    if thresholds is None:
        raise ValueError("thresholds: grid losses need their thresholds")
    if first.misses is not None:
        return LossCurves.from_miss_counts(np.stack([np.asarray(p.misses) for p in parts]),
                                           [p.n_voxels for p in parts], thresholds)
    losses = np.stack([np.asarray(p.losses) for p in parts])
    return LossCurves.from_matrix(losses, thresholds, bound)


def scan_loss_curves(scans: Iterable, loss: Any, thresholds: Any = None, *,
                     logits: bool = False, ignore_index: int = 255, bound: float = 1.0,
                     progress: bool = False) -> LossCurves:
    """Per-scan loss curves of many scans, in one pass (a generator is fine).

    Parameters
    ----------
    scans : iterable of ``(probs (K, X, Y, Z), labels (X, Y, Z))`` or ``(probs, labels, valid)``
    loss : GateMiss, OccupiedMiss, SemanticMiss or callable
        A callable is ``loss(probs, labels, valid, thresholds) -> (m,)`` losses in
        ``[0, bound]``, non-increasing along the thresholds.
    thresholds : (m,) increasing, optional
        The grid; by default a miss share's exact breakpoints (every counted voxel's score).
    logits, ignore_index
        As for :func:`hcp.occ.fit_stream`.
    bound : float
        Largest value of a callable loss.
    progress : bool
        tqdm progress over the scans.

    Returns
    -------
    hcp.risk.LossCurves
        Sample ``i`` is scan ``i``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> scans = [(rng.dirichlet(np.ones(3), size=(4, 4, 2)).transpose(3, 0, 1, 2),
    ...           rng.integers(0, 3, size=(4, 4, 2))) for _ in range(3)]
    >>> curves = scan_loss_curves(scans, GateMiss(2, geometric_score="lac"))
    >>> curves.n_samples, bool(curves.mean_losses()[-1] == 0)
    (3, True)
    """
    grid = None if thresholds is None else check_thresholds(thresholds)
    check_loss(loss, grid)
    source = scans
    if progress:
        from tqdm.auto import tqdm

        source = tqdm(scans, desc="loss curves (scans)", unit="scan")
    parts = [scan_loss(loss, scan, grid, index=index, logits=logits, ignore_index=ignore_index)
             for index, scan in enumerate(source)]
    return loss_curves_from_scans(parts, grid, bound)


def fit_risk_stream(model: Any, scans: Iterable, loss: Any, thresholds: Any = None, *,
                    logits: bool = False, ignore_index: int = 255, progress: bool = False):
    """:meth:`hcp.risk.ConformalRiskControl.fit_curves` on :func:`scan_loss_curves` (what
    :func:`hcp.occ.fit_stream` runs for a risk controller)."""
    curves = scan_loss_curves(scans, loss, thresholds, logits=logits, ignore_index=ignore_index,
                              bound=float(model.bound), progress=progress)
    return model.fit_curves(curves)




def hcp_gate_curves(model: Any, scans: Iterable, *, logits: bool = False,
                    ignore_index: int = 255, progress: bool = False) -> dict:
    """The per-scan gate curves of a HierarchicalConformalClassifier's rare classes, in one
    pass.

    Returns ``{y: LossCurves}`` of :class:`GateMiss` ``(y, model.geometric_score,
    model.empty_class, model.epsilon)`` for
    :meth:`~hcp.HierarchicalConformalClassifier.set_gate_curves` (what
    :func:`hcp.occ.fit_stream` runs for a model with ``occupied_risk``).
    """
    source = scans
    if progress:
        from tqdm.auto import tqdm

        source = tqdm(scans, desc="per-scan gate (scans)", unit="scan")
    losses: dict[int, GateMiss] | None = None
    parts: dict[int, list[ScanLoss]] = {}
    for index, scan in enumerate(source):
        if not isinstance(scan, tuple | list) or len(scan) not in (2, 3):
            raise TypeError(f"scans: item {index} must be (probs, labels) or (probs, labels, "
                            "valid)")
        if losses is None:
            rare = check_class_set(model.rare_classes, int(np.shape(scan[0])[0]),
                                   "rare_classes")
            losses = {y: GateMiss(y, model.geometric_score, model.empty_class, model.epsilon)
                      for y in rare.tolist()}
            parts = {y: [] for y in losses}
        for y, loss in losses.items():
            parts[y].append(scan_loss(loss, scan, index=index, logits=logits,
                                      ignore_index=ignore_index))
    if losses is None:
        raise ValueError("scans: no scans")
    curves = {}
    for y, pieces in parts.items():
        try:
            curves[y] = loss_curves_from_scans(pieces)
        except ValueError as error:
            raise ValueError(f"rare_classes: class {y}: {error}") from None
    return curves
