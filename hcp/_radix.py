"""The exact radix selection of :mod:`hcp.streaming`: order-preserving uint64 keys of float64
scores and the per-group state that narrows them 16 bits a pass (:class:`_RadixSelection`).
"""

from __future__ import annotations

import numpy as np

from hcp._sets import ordered_keys, values_of_keys

__all__: list[str] = []

_DIGIT_BITS = 16
_DIGITS = 1 << _DIGIT_BITS


def _keys(scores: np.ndarray) -> np.ndarray:
    """Order-preserving uint64 keys of float64 scores (-0.0 is read as +0.0)."""
    return ordered_keys(np.ascontiguousarray(scores + 0.0, dtype=np.float64))


def _value(key: int) -> float:
    return float(values_of_keys(np.array([key], dtype=np.uint64), np.dtype(np.float64))[0])


class _RadixSelection:
    """State of one stage's exact per-group selection across passes."""

    def __init__(self, n_groups: int):
        self.n_groups = n_groups
        self.resolved = 0  # leading key bits fixed so far (the same for every active group)
        self.prefix = np.zeros(n_groups, dtype=np.uint64)
        self.residual = np.zeros(n_groups, dtype=np.int64)
        self.active = np.zeros(n_groups, dtype=bool)
        self.result = np.full(n_groups, np.nan)
        self.bucket = np.zeros(n_groups, dtype=np.int64)  # rows in each group's chosen bucket

    def start(self, counts: np.ndarray, ranks: np.ndarray) -> None:
        self.result[ranks > counts] = np.inf
        self.active = (ranks >= 1) & (ranks <= counts)
        self.residual = np.where(self.active, ranks, 0).astype(np.int64)

    def matching(self, keys: np.ndarray, groups: np.ndarray) -> np.ndarray:
        """Rows of active groups whose key starts with the group's current prefix."""
        ok = groups >= 0
        ok[ok] = self.active[groups[ok]]
        if self.resolved:
            shift = np.uint64(64 - self.resolved)
            ok[ok] = (keys[ok] >> shift) == self.prefix[groups[ok]]
        return ok

    def digits(self, keys: np.ndarray) -> np.ndarray:
        shift = np.uint64(64 - self.resolved - _DIGIT_BITS)
        return ((keys >> shift) & np.uint64(_DIGITS - 1)).astype(np.int64)

    def narrow(self, histogram: np.ndarray) -> None:
        """Pick each active group's bucket from a (n_groups, 65536) histogram of digits."""
        for g in np.flatnonzero(self.active):
            cumulative = np.cumsum(histogram[g])
            digit = int(np.searchsorted(cumulative, self.residual[g]))
            before = int(cumulative[digit - 1]) if digit else 0
            self.residual[g] -= before
            self.bucket[g] = histogram[g, digit]
            self.prefix[g] = (self.prefix[g] << np.uint64(_DIGIT_BITS)) | np.uint64(digit)
        self.resolved += _DIGIT_BITS
        if self.resolved == 64:
            for g in np.flatnonzero(self.active):
                self.result[g] = _value(int(self.prefix[g]))
            self.active[:] = False

    def bucket_sizes(self, histogram: np.ndarray) -> int:
        chosen = self.prefix[self.active] & np.uint64(_DIGITS - 1)
        return int(histogram[np.flatnonzero(self.active), chosen.astype(np.int64)].sum())

    def check_bucket_counts(self, counts: np.ndarray) -> None:
        """Refuse a pass that found other numbers of rows in the chosen buckets than the pass
        before counted: the data changed between the two reads (a scan shrank, grew or was
        rewritten), and selecting from it would mix two datasets."""
        changed = np.flatnonzero(self.active & (counts != self.bucket))
        if changed.size:
            g = int(changed[0])
            raise ValueError(
                f"chunks: the data changed between passes of the calibration: group {g} has "
                f"{int(counts[g])} rows where the previous pass counted {int(self.bucket[g])}; "
                "the chunks (scans) must yield the same rows on every pass"
            )

    def finish_from_candidates(self, groups: np.ndarray, scores: np.ndarray) -> None:
        self.check_bucket_counts(np.bincount(groups, minlength=self.n_groups))
        for g in np.flatnonzero(self.active):
            values = scores[groups == g]
            r = int(self.residual[g])
            self.result[g] = np.partition(values, r - 1)[r - 1]
        self.active[:] = False

    def snapshot(self) -> _RadixSelection:
        """A copy to ship with a pass (only what rows are matched against)."""
        copy = _RadixSelection(self.n_groups)
        copy.resolved = self.resolved
        copy.prefix = self.prefix.copy()
        copy.active = self.active.copy()
        return copy
