"""Groups (Mondrian categories): one calibration per (class, group), e.g. per range band.

crepes calls these Mondrian categories (``ConformalClassifier.fit(alphas, bins=...)``): the
calibration rows are split by a category known for every row before its label is seen, and
each category is calibrated on its own rows, so the guarantee holds within each category. Here
the category of a row is the pair (the estimator's own group — its class for CCCP, one group
for SCP — and the user's group), so CCCP with groups has ``P(y in C(x) | Y = y, G = g) >=
1 - α_y`` for every class and group with enough rows.

How the existing calibration stages (:mod:`hcp.calibration`) are reused unchanged: the stages
are handed *codes* ``label + K * g`` (``g`` the position of the row's group among the fitted
group values) instead of labels, and :class:`GroupedStage` decodes them, scores the rows with
the estimator's own stage and files each score twice — once under its (group, user group) cell
and once under its group alone — so one exact selection gives both the per-cell thresholds and
the pooled ones the too-small cells fall back to. In memory, streaming and on Dask the same
stage runs, so the thresholds are the same by construction.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from hcp.calibration import CalibrationStage

__all__ = ["GroupedStage", "check_groups", "group_positions", "GROUP_ATTRIBUTES",
           "saved_with_groups", "saved_group_values"]

#: Fitted attributes of an estimator calibrated with groups (``None`` when fitted without).
GROUP_ATTRIBUTES = ("group_values_", "group_thresholds_", "group_counts_", "group_fallback_")


def check_groups(groups: Any, n_rows: int, name: str = "groups") -> np.ndarray:
    """Validated group values: a ``(n_rows,)`` int64 array.

    Integers of any dtype are taken as they are; floats must be whole numbers (a NaN or a
    fraction is an error naming the row); booleans, strings and other objects are refused.

    Examples
    --------
    >>> check_groups([2, 0, 2.0], 3).tolist()
    [2, 0, 2]
    """
    array = np.asarray(groups)
    if array.dtype == np.bool_ or array.dtype.kind not in "iuf":
        raise TypeError(f"{name}: expected integer group values, got dtype {array.dtype}")
    if array.shape != (n_rows,):
        raise ValueError(f"{name}: expected shape ({n_rows},) (one group per row), got "
                         f"{array.shape}")
    if array.dtype.kind == "f":
        bad = ~np.isfinite(array) | (array != np.round(array))
        if bad.any():
            row = int(np.argmax(bad))
            raise ValueError(f"{name}: row {row} is {array[row]}, expected a whole number "
                             "(a group value)")
        if array.size and np.abs(array).max() > 2.0**53:
            raise ValueError(f"{name}: values beyond 2**53 are not exact as floats")
    if array.dtype == np.uint64 and array.size and array.max() > np.iinfo(np.int64).max:
        raise ValueError(f"{name}: values beyond int64 are not supported")
    return array.astype(np.int64)


def group_positions(groups: Any, values: np.ndarray, n_rows: int, name: str = "groups",
                    unknown: str = "which the model was not calibrated on") -> np.ndarray:
    """Position of each row's group among the fitted ``values`` (sorted); a group the model
    was not calibrated on is an error naming the row."""
    array = check_groups(groups, n_rows, name)
    positions = np.searchsorted(values, array)
    clipped = np.minimum(positions, values.shape[0] - 1)
    unseen = values[clipped] != array
    if unseen.any():
        row = int(np.argmax(unseen))
        raise ValueError(f"{name}: row {row} has group {int(array[row])}, {unknown} "
                         f"(groups {values.tolist()})")
    return clipped.astype(np.int64)


def group_codes(labels: np.ndarray, positions: np.ndarray, n_classes: int) -> np.ndarray:
    """The codes :class:`GroupedStage` reads: ``label + n_classes * position``."""
    return labels.astype(np.int64) + np.int64(n_classes) * positions


class GroupedStage(CalibrationStage):
    """A calibration stage split by user groups (see the module docstring).

    The base stage must score every row it is given, in order (SCP's and CCCP's do); its
    groups ``b`` become cells ``b * G + g`` and, for the fallback, ``B * G + b``.
    """

    def __init__(self, base: CalibrationStage, n_classes: int, n_user_groups: int,
                 finish_groups: Any):
        self.base = base
        self.n_classes = int(n_classes)
        self.n_user_groups = int(n_user_groups)
        self.n_base = int(base.n_groups)
        self.n_groups = self.n_base * (self.n_user_groups + 1)
        self.tally_size = base.tally_size
        self.codes_plane_rows = base.codes_plane_rows
        self.scores_plane_rows = base.scores_plane_rows
        self.finish_groups = finish_groups

    def _decode(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return codes % self.n_classes, codes // self.n_classes

    def _split(self, result, codes: np.ndarray):
        scores, base_groups, tally = result
        _, user = self._decode(codes)
        if scores.shape[0] != codes.shape[0]:  # pragma: no cover - guarded by supports_groups
            raise RuntimeError("GroupedStage: the base stage must score every row")
        base = (np.zeros(scores.shape[0], dtype=np.int64) if base_groups is None
                else np.asarray(base_groups, dtype=np.int64))
        cells = np.where(base >= 0, base * self.n_user_groups + user, -1)
        pooled = np.where(base >= 0, self.n_base * self.n_user_groups + base, -1)
        return np.concatenate([scores, scores]), np.concatenate([cells, pooled]), tally

    def score_rows(self, probabilities, labels):
        decoded, _ = self._decode(labels)
        return self._split(self.base.score_rows(probabilities, decoded), labels)

    def code_rows(self, probabilities, labels):
        decoded, _ = self._decode(labels)
        coded = self.base.code_rows(probabilities, decoded)
        return None if coded is None else self._split(coded, labels)

    def _cells(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        split = self.n_base * self.n_user_groups
        return values[:split].reshape(self.n_base, self.n_user_groups), values[split:]

    def ranks(self, counts, tally):
        cells, pooled = self._cells(np.asarray(counts, dtype=np.int64))
        cell_ranks = np.stack([np.asarray(self.base.ranks(cells[:, g], tally), dtype=np.int64)
                               for g in range(self.n_user_groups)], axis=1)
        pooled_ranks = np.asarray(self.base.ranks(pooled, tally), dtype=np.int64)
        return np.concatenate([cell_ranks.reshape(-1), pooled_ranks])

    def finish(self, thresholds, counts, tally):
        cell_thresholds, pooled_thresholds = self._cells(np.asarray(thresholds, np.float64))
        cell_counts, pooled_counts = self._cells(np.asarray(counts, dtype=np.int64))
        ranks = self._cells(self.ranks(counts, tally))[0]
        fallback = (ranks > cell_counts) & (ranks > 0)
        pooled = self.base.finish(pooled_thresholds, pooled_counts, tally) or {}
        used = np.where(fallback, pooled_thresholds[:, None], cell_thresholds)
        return {**pooled, **self.finish_groups(used, cell_counts.copy(), fallback)}


def warn_fallback(estimator: str, fallback: np.ndarray, counts: np.ndarray,
                  values: np.ndarray, what: str = "class") -> None:
    """One warning naming every (class, group) cell that fell back to its pooled threshold."""
    if not fallback.any():
        return
    if fallback.ndim == 1:  # one threshold per group (SCP)
        what, fallback, counts = "", fallback[None, :], counts[None, :]
    cells = np.argwhere(fallback)
    shown = ", ".join(
        (f"{what} {int(b)} in group {int(values[g])} ({int(counts[b, g])} rows)"
         if what else f"group {int(values[g])} ({int(counts[b, g])} rows)")
        for b, g in cells[:8]
    )
    more = f" and {cells.shape[0] - 8} more" if cells.shape[0] > 8 else ""
    warnings.warn(
        f"{estimator}: too few calibration rows for the target in {shown}{more}; these "
        "cells use the threshold calibrated without groups (see group_fallback_)",
        UserWarning, stacklevel=4,
    )


def saved_with_groups(fitted: dict, names: tuple[str, ...]) -> bool:
    """Loading: whether a file's group attributes ``names`` are all set (fitted with groups);
    all null fills them with ``None`` and gives ``False``; a mix is a ``ValueError``."""
    present = [name for name in names if fitted.get(name) is not None]
    if not present:
        fitted.update(dict.fromkeys(names))
        return False
    if len(present) != len(names):
        missing = next(name for name in names if fitted.get(name) is None)
        raise ValueError(f"fitted.{missing}: null, but fitted.{present[0]} is set")
    return True


def saved_group_values(fitted: dict) -> np.ndarray:
    """Loading: a file's ``group_values_``, a non-empty strictly increasing integer array."""
    from hcp.persistence import saved_array

    raw_values = fitted["group_values_"]
    if not isinstance(raw_values, np.ndarray) or raw_values.ndim != 1 or not raw_values.size:
        raise ValueError("fitted.group_values_: expected a non-empty 1-D array")
    values = saved_array(raw_values, "group_values_", "iu", raw_values.shape)
    if (np.diff(values) <= 0).any():
        raise ValueError("fitted.group_values_: expected strictly increasing group values")
    return values


def check_group_state(fitted: dict, pooled_thresholds: np.ndarray, pooled_counts: np.ndarray,
                      ranks_of: Any) -> None:
    """Loading: the group attributes are all null (fitted without groups) or consistent —
    dtypes and shapes, counts that add up to the pooled counts, the fallback mask exactly
    where a cell's rank exceeds its count, fallback cells holding the pooled threshold.

    ``ranks_of(counts)`` gives the conformal ranks of a ``(B,)`` column of cell counts.
    """
    from hcp.persistence import check_infinite_where, check_same, saved_array

    if not saved_with_groups(fitted, GROUP_ATTRIBUTES):
        return
    values = saved_group_values(fitted)
    n_base = pooled_counts.shape[0]
    shape = (n_base, values.shape[0]) if fitted["group_thresholds_"].ndim == 2 else (
        values.shape[0],)
    thresholds = saved_array(fitted["group_thresholds_"], "group_thresholds_", "f", shape,
                             positive_inf=True).reshape(n_base, -1)
    counts = saved_array(fitted["group_counts_"], "group_counts_", "iu", shape)
    fallback = saved_array(fitted["group_fallback_"], "group_fallback_", "b", shape)
    counts2, fallback2 = counts.reshape(n_base, -1), fallback.reshape(n_base, -1)
    if (counts2 < 0).any():
        raise ValueError("fitted.group_counts_: a count is negative")
    check_same(counts2.sum(axis=1), pooled_counts, "group_counts_ (summed over groups)",
               "the pooled counts")
    ranks = np.stack([np.asarray(ranks_of(counts2[:, g]), dtype=np.int64)
                      for g in range(values.shape[0])], axis=1)
    check_same(fallback2, (ranks > counts2) & (ranks > 0), "group_fallback_",
               "the saved group counts and error rates")
    check_same(np.where(fallback2, thresholds, 0.0),
               np.where(fallback2, pooled_thresholds[:, None], 0.0),
               "group_thresholds_ (fallback cells)", "the pooled thresholds")
    check_infinite_where(thresholds.reshape(-1),
                         (fallback2 & np.isinf(pooled_thresholds)[:, None]).reshape(-1),
                         "group_thresholds_")
    fitted.update(group_values_=values, group_thresholds_=thresholds.reshape(shape),
                  group_counts_=counts, group_fallback_=fallback)
