"""The direct rule's size check (:class:`_SizeStage`) and the column counts it runs on.

Per candidate class ``c`` the stage counts, over every calibration row, the set entries of its
CCCP threshold (rows with ``p_c`` at or above the CCCP floor) and of its gated threshold (rows
the gate flags with ``p_c`` at or above the gated floor). Two things keep this close to one
read of the rows: the CCCP entries are counted in the rows' own dtype without gathering any
column (:func:`count_at_least`: one comparison of every row, then byte-lane sums; on a scan's
class planes one comparison per plane), and the gate runs only on the rows its background-mass
screen leaves (:meth:`hcp.hierarchical._gate.GateMixin._gate_screen`), the only rows it can
flag. Both are counts, so the tally is the same whatever the rows' layout or chunking.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hcp._array_api import device_of, foreign_namespace, from_numpy, numpy_dtype, to_numpy
from hcp._plane_rows import PlaneRows, take_rows
from hcp._sets import lac_floors
from hcp.calibration import N_CODES, CalibrationStage
from hcp.hierarchical import SIZE_MARGIN
from hcp.hierarchical._gate import _unsure_rows
from hcp.quantile import conformal_ranks
from hcp.selection import select_from_codes

__all__ = ["CODE_BITS", "_SizeCounts", "_SizeStage", "_cccp_from_codes", "column_counts",
           "count_at_least", "label_codes_of_rows"]

#: Rows compared at a time by :func:`count_at_least` (a block of comparisons stays in cache).
_COUNT_BLOCK_ROWS = 1 << 15


def column_counts(passes: np.ndarray) -> np.ndarray:
    """``(m,)`` int64: the True entries of each column of an ``(n, m)`` bool array.

    A C-ordered array's bytes are summed as 64-bit words, eight byte lanes at a time, over
    runs of at most 255 rows (no lane overflows), then the lanes are folded back onto their
    columns: several times faster than ``sum(axis=0)``, whose inner loop is one short row.

    Examples
    --------
    >>> column_counts(np.array([[True, False], [True, True], [False, True]])).tolist()
    [2, 2]
    """
    passes = np.ascontiguousarray(passes, dtype=bool)
    n_rows, width = passes.shape
    counts = np.zeros(width, dtype=np.int64)
    if width == 0 or n_rows == 0:
        return counts
    per_word_row = math.lcm(width, 8) // width  # rows whose bytes fill whole words
    words = per_word_row * width // 8
    run = 255 * per_word_row
    whole = n_rows // run * run
    if whole:
        lanes = passes[:whole].view(np.uint8).reshape(-1).view(np.uint64)
        summed = np.add.reduce(lanes.reshape(-1, 255, words), axis=1)
        totals = summed.view(np.uint8).reshape(-1, per_word_row * width).sum(
            axis=0, dtype=np.int64)
        counts += totals.reshape(per_word_row, width).sum(axis=0)
    if whole < n_rows:
        counts += np.add.reduce(passes[whole:].view(np.uint8), axis=0, dtype=np.int64)
    return counts


def _float16_floor_bits(floors: np.ndarray) -> np.ndarray:
    """int16 bit patterns of float16 floors (0 where the floor is at most 0: every value
    passes). Non-negative float16 values are ordered like their bit patterns read as int16,
    and -0.0 reads as negative: it fails every positive floor, as +0.0 does."""
    floors = np.asarray(floors)
    bits = np.where(floors <= 0, np.float16(0), floors.astype(np.float16))
    return bits.astype(np.float16).view(np.int16)


def count_at_least(probabilities: np.ndarray | PlaneRows, columns: np.ndarray,
                   floors: np.ndarray) -> np.ndarray:
    """``(m,)`` int64: per class ``columns[j]``, the rows whose probability of it is at least
    ``floors[j]`` (the floors in the rows' dtype; for float16 the comparison of
    :meth:`_SizeStage._passes`, -0.0 read as +0.0). Rows of checked calibration data: their
    values are non-negative (or -0.0) and finite.

    Examples
    --------
    >>> P = np.array([[0.5, 0.25], [0.125, 0.75], [0.0, 1.0]], dtype=np.float32)
    >>> count_at_least(P, np.array([1, 0]), np.array([0.5, 0.1], dtype=np.float32)).tolist()
    [2, 2]
    """
    n_rows = probabilities.shape[0]
    counts = np.zeros(columns.shape[0], dtype=np.int64)
    if n_rows == 0 or columns.size == 0:
        return counts
    if probabilities.dtype == np.float16:
        bits = _float16_floor_bits(floors)
        everything = bits <= 0  # a floor at most 0: every row
        counts[everything] = n_rows
        wanted = np.flatnonzero(~everything)
        if wanted.size:
            counts[wanted] = _count_float16(probabilities, columns[wanted], bits[wanted])
        return counts
    if isinstance(probabilities, PlaneRows):  # only float16 rows are kept as planes
        probabilities = probabilities.materialize()
    return _count_rows(probabilities, columns, floors)


def _count_float16(probabilities: np.ndarray | PlaneRows, columns: np.ndarray,
                   bits: np.ndarray) -> np.ndarray:
    """:func:`count_at_least` of float16 rows against positive floors given as int16 bits."""
    if isinstance(probabilities, PlaneRows):
        planes, index = probabilities.planes, probabilities.index
        if probabilities._rows is not None or not planes.flags.c_contiguous or (
                3 * index.shape[0] < planes.shape[1]):
            # few kept voxels: the kept values of each plane, gathered
            values = probabilities[np.arange(index.shape[0])]
            return _count_rows(values.view(np.int16), columns, bits)
        kept = np.zeros(planes.shape[1], dtype=bool)
        kept[index] = True
        signed = planes.view(np.int16)
        work = np.empty(planes.shape[1], dtype=bool)
        counts = np.zeros(columns.shape[0], dtype=np.int64)
        for j, (column, floor) in enumerate(zip(columns.tolist(), bits.tolist(), strict=True)):
            np.greater_equal(signed[column], floor, out=work)  # one plane at a time
            work &= kept
            counts[j] = np.count_nonzero(work)
        return counts
    return _count_rows(probabilities.view(np.int16), columns, bits)


def _count_rows(rows: np.ndarray, columns: np.ndarray, floors: np.ndarray) -> np.ndarray:
    """Per ``columns[j]``, the rows of a 2-D array with a value ``>= floors[j]``."""
    if rows.flags.f_contiguous and not rows.flags.c_contiguous:  # contiguous columns
        return np.array([np.count_nonzero(rows[:, c] >= f)
                         for c, f in zip(columns.tolist(), floors, strict=True)],
                        dtype=np.int64)
    # every column compared (no gather of the wanted ones), the others against the top value
    width = rows.shape[1]
    if rows.dtype.kind == "f":
        full = np.full(width, np.inf, dtype=rows.dtype)
    else:
        full = np.full(width, np.iinfo(rows.dtype).max, dtype=rows.dtype)
    full[columns] = floors
    counts = np.zeros(width, dtype=np.int64)
    work = np.empty((min(_COUNT_BLOCK_ROWS, rows.shape[0]), width), dtype=bool)
    for start in range(0, rows.shape[0], _COUNT_BLOCK_ROWS):
        block = rows[start : start + _COUNT_BLOCK_ROWS]
        out = work[: block.shape[0]]
        np.greater_equal(block, full[None, :], out=out)
        counts += column_counts(out)
    return counts[columns]


class _SizeStage(CalibrationStage):
    """The direct rule's last check (``unattainable="cccp"``): per candidate class, the set
    entries its gated threshold and its CCCP threshold give on all calibration rows. A class
    whose gated sets are larger than ``SIZE_MARGIN`` times its CCCP sets is calibrated without
    the gate, like an unreachable one.

    Nothing is selected: the counts are the stage's tally (``2K``: gated, then CCCP)."""

    n_groups = 1
    # A scan's class planes are read as they are: the CCCP entries plane by plane, the rows
    # the gate may flag gathered.
    codes_plane_rows = scores_plane_rows = True

    def __init__(self, model: Any, semantic: Any):
        self.model = model
        self.tally_size = 2 * model.n_classes_
        self.classes = semantic.size_candidates
        self.gated = semantic.gated_thresholds[self.classes]
        self.cccp = semantic.cccp_thresholds[self.classes]
        self.fallback = semantic.fallback_thresholds
        self.occupied_of: dict = {}
        self.floors: dict = {}
        self.screens: dict = {}
        self.any_namespace = not model.gated_nodes_.size  # as the semantic stage
        # An in-memory fit's semantic stage kept the rows the gate flags: the gated entries
        # are counted on them now, and only the CCCP entries are left for the rows.
        flagged = semantic.flagged if semantic.single_pass else None
        self.known_gated: np.ndarray | None = None
        if flagged is not None:
            self._from_flagged(flagged)

    def _floors(self, dtype):
        if dtype not in self.floors:
            # occupied_of and the screen first: Dask's threads share this stage, and a thread
            # that finds the floors goes on to read them
            self.occupied_of[dtype] = self.model._occupied_builder(dtype)
            self.screens[dtype] = self.model._gate_screen(dtype)
            self.floors[dtype] = (lac_floors(self.gated, dtype), lac_floors(self.cccp, dtype))
        return self.floors[dtype]

    @staticmethod
    def _passes(columns, floors):
        """(n, m) bool: the candidate columns at or above their floors. float16 columns come
        as their bit patterns with the sign bit dropped (-0.0 read as +0.0), whose order is
        that of the non-negative float16 values: several times faster than numpy's float16
        comparison."""
        if columns.dtype != np.uint16:  # not float16 bit patterns: compare the values
            return columns >= floors[None, :]
        floor_bits = np.where(floors <= 0, 0, floors.astype(np.float16).view(np.uint16))
        return columns >= floor_bits.astype(np.uint16)[None, :]

    def _inside(self, rows: np.ndarray, dtype) -> np.ndarray:
        """``(m, c)`` bool: of rows the top gate flags, the candidate classes whose gated
        floor they reach (and, in a tree, whose path's gates they pass)."""
        columns = np.take(rows, self.classes, axis=1)
        if columns.dtype == np.float16:
            columns = columns.view(np.uint16) & np.uint16(0x7FFF)
        passing = self._passes(columns, self._floors(dtype)[0])
        if self.model.gated_nodes_.size:
            path = self.model._path_passes(rows)
            passing &= path[:, self.classes]
        return passing

    def _from_flagged(self, flagged: list) -> None:
        """The gated set entries of each candidate class on the flagged rows the semantic
        stage kept (``(block rows, flagged rows)`` per block, in order), and each block's
        CCCP entries on its flagged rows (a lower bound of the CCCP entries of the blocks not
        yet counted, see :meth:`_cccp_entries`)."""
        m = self.classes.shape[0]
        self.known_gated = np.zeros(m, dtype=np.int64)
        self.block_rows = [n for n, _ in flagged]
        by_block = np.zeros((len(flagged) + 1, m), dtype=np.int64)
        for i, (_, rows) in enumerate(flagged):
            if rows.shape[0]:
                self.known_gated += column_counts(self._inside(rows, rows.dtype))
                by_block[i] = count_at_least(rows, self.classes, self._floors(rows.dtype)[1])
        # the flagged rows' CCCP entries of blocks i, i+1, ...
        self.flagged_after = np.cumsum(by_block[::-1], axis=0)[::-1]
        self.counted = np.zeros(m, dtype=np.int64)
        self.decided = np.zeros(m, dtype=bool)  # proved to keep the gate
        self.block = 0

    def _screened(self, probabilities, dtype):
        """The rows the gate may flag (all rows without a screen), as an array."""
        screen = self.screens[dtype]
        if screen is None or screen[1] == np.inf:  # no screen, or one that keeps every row
            return probabilities.materialize() if isinstance(probabilities, PlaneRows) else (
                probabilities)
        background, floor, floor_in_dtype = screen
        if isinstance(probabilities, PlaneRows) and floor_in_dtype is not None:
            # the background plane's kept values alone (float16 bits: ordered as int16)
            column = np.take(probabilities.planes[background[0]], probabilities.index)
            bound = np.float16(floor_in_dtype).view(np.int16)
            unsure = np.flatnonzero(column.view(np.int16) < bound)
        elif isinstance(probabilities, PlaneRows):
            unsure = _unsure_rows(probabilities.materialize(), background, floor, None)
        else:
            unsure = _unsure_rows(probabilities, background, floor, floor_in_dtype)
        return take_rows(probabilities, unsure)

    def score_rows(self, probabilities, labels):
        xp = foreign_namespace(probabilities)
        if xp is not None:
            return self._device_rows(probabilities, xp)
        k = self.model.n_classes_
        dtype = probabilities.dtype
        gated_floors, cccp_floors = self._floors(dtype)
        tally = np.zeros(2 * k, dtype=np.int64)
        if self.known_gated is not None:
            return np.empty(0), None, self._cccp_entries(probabilities, cccp_floors, tally)
        tally[k + self.classes] = count_at_least(probabilities, self.classes, cccp_floors)
        rows = self._screened(probabilities, dtype)
        columns = np.take(rows, self.classes, axis=1)
        if columns.dtype == np.float16:
            columns = columns.view(np.uint16) & np.uint16(0x7FFF)
        passing = self._passes(columns, gated_floors)
        # The gate is evaluated only on rows where some candidate passes its gated floor.
        some = np.flatnonzero(passing.any(axis=1))
        if some.size:
            kept = some[self.occupied_of[dtype](take_rows(rows, some))]
            inside = passing[kept]
            if self.model.gated_nodes_.size:  # a tree: the gates on each class's path too
                path = self.model._path_passes(take_rows(rows, kept))
                inside = inside & path[:, self.classes]
            tally[self.classes] = column_counts(inside)
        return np.empty(0), None, tally

    def _cccp_entries(self, probabilities, cccp_floors, tally):
        """With the gated entries known: the CCCP entries of these rows. In one pass over
        rows in memory a class stops being counted once its entries so far prove it keeps
        the gate (gated <= SIZE_MARGIN x CCCP entries holds for every row count beyond);
        a class that falls back is counted on every row, so its reported entries are exact."""
        k = self.model.n_classes_
        if self.single_pass:
            # The blocks are the semantic stage's, in its order (run_stages scores both
            # stages in the same blocks); the rows counted so far and the flagged rows of
            # the blocks to come are a lower bound of the class's CCCP entries.
            aligned = (self.block < len(self.block_rows)
                       and self.block_rows[self.block] == probabilities.shape[0])
            bound = self.counted + (self.flagged_after[self.block] if aligned else 0)
            self.decided |= self.known_gated <= SIZE_MARGIN * bound
            self.block += 1
        wanted = ~self.decided
        if wanted.any():
            counts = count_at_least(probabilities, self.classes[wanted], cccp_floors[wanted])
            self.counted[wanted] += counts
            tally[k + self.classes[wanted]] = counts
        return tally

    def _device_rows(self, probabilities, xp):
        """The size tally of device rows, counted on the device (the same counts)."""
        k = self.model.n_classes_
        device = device_of(probabilities)
        dtype = numpy_dtype(xp, probabilities.dtype)
        gated_floors, cccp_floors = (from_numpy(f, xp, device)[None, :]
                                     for f in self._floors(dtype))
        occupied = self.model._occupied_builder(dtype, xp, device)(probabilities)
        columns = xp.take(probabilities, from_numpy(self.classes, xp, device), axis=1)
        inside = (columns >= gated_floors) & occupied[:, None]
        tally = np.zeros(2 * k, dtype=np.int64)
        tally[self.classes] = to_numpy(xp.sum(xp.astype(inside, xp.int64), axis=0))
        tally[k + self.classes] = to_numpy(
            xp.sum(xp.astype(columns >= cccp_floors, xp.int64), axis=0))
        return np.empty(0), None, tally

    def ranks(self, counts, tally):
        return np.zeros(1, dtype=np.int64)

    def finish(self, thresholds, counts, tally):
        k = self.model.n_classes_
        decided = np.zeros(self.classes.shape[0], dtype=bool)
        if self.known_gated is not None:
            tally = tally.copy()
            tally[self.classes] += self.known_gated
            decided = self.decided  # the others were counted on every row
        larger = ~decided & (tally[self.classes] > SIZE_MARGIN * tally[k + self.classes])
        switched = self.classes[larger]
        self.entries = {int(c): (int(tally[c]), int(tally[k + c])) for c in switched}
        fallback = self.fallback.copy()
        fallback[switched] = self.cccp[larger]
        return {"fallback_thresholds_": fallback,
                "fallback_classes_": np.flatnonzero(~np.isnan(fallback))}


def label_codes_of_rows(probabilities: Any, rows: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The float16 bit patterns (uint16) of ``p_y`` of the rows ``rows`` (labels ``labels``)
    of float16 rows (an array or :class:`hcp._plane_rows.PlaneRows`), gathered one value per
    row."""
    if isinstance(probabilities, PlaneRows) and probabilities._rows is None and (
            probabilities.planes.flags.c_contiguous):
        flat = probabilities.planes.view(np.uint16).reshape(-1)
        position = labels.astype(np.intp)
        position *= probabilities.planes.shape[1]
        position += probabilities.index[rows]
        return np.take(flat, position, mode="clip")
    if isinstance(probabilities, PlaneRows):
        probabilities = probabilities.materialize()
    return probabilities[rows, labels].view(np.uint16)


def _cccp_from_codes(model: Any, tally: np.ndarray) -> np.ndarray:
    """Every non-background class's CCCP threshold (``1 - p_y`` at its conformal rank among
    its rows) from the counts of (class, float16 code of ``p_y``), selected as the semantic
    stage's fallback groups are from their codes (:func:`hcp.selection.select_from_codes`);
    NaN for the background."""
    k = model.n_classes_
    table = tally.reshape(k, N_CODES)
    counts = table.sum(axis=1)
    alphas = np.where(model.background_, np.nan, model.alpha_)
    return select_from_codes(table, counts, conformal_ranks(counts, alphas))


class _SizeCounts:
    """The size check's counts taken in the semantic pass (float16 rows, no tree gates).

    Given every class's CCCP threshold from the first pass (``cccp_hint``), each chunk adds,
    for every non-background class ``c`` with a finite one, its CCCP set entries (rows with
    ``p_c`` at or above the CCCP floor, :func:`hcp.hierarchical._size.count_at_least`) and,
    over the rows the top gate flags (every label's), the counts of the float16 codes of
    ``p_c``: once the gated thresholds are selected, the gated set entries are the counts at
    codes from the gated floor up. The tally is ``[CCCP entries (m), code counts (K x 2^16),
    chunks not counted (1)]``. :meth:`decide` accepts the counts only where every chunk was
    counted and the first pass's CCCP thresholds equal the semantic pass's own: then its
    decisions are the size stage's, exactly; otherwise the size stage runs as a pass of its
    own."""

    def __init__(self, model: Any, cccp_hint: np.ndarray):
        self.model = model
        self.hint = cccp_hint
        self.classes = np.flatnonzero(~model.background_ & np.isfinite(cccp_hint))
        self.floors = lac_floors(cccp_hint[self.classes], np.float16)
        self.others = np.flatnonzero(~model.background_)
        self.tally_size = self.classes.shape[0] + model.n_classes_ * N_CODES + 1
        self.screens: dict = {}

    def rows(self, probabilities, labels, labelled, flags, occupied_of) -> np.ndarray:
        """This chunk's tally: ``labelled`` are its non-background rows and ``flags`` which of
        them the gate flags; its background rows the gate flags are found here."""
        tally = np.zeros(self.tally_size, dtype=np.int64)
        if probabilities.dtype != np.float16:
            tally[-1] = 1  # no float16 codes: the size stage counts these rows
            return tally
        m = self.classes.shape[0]
        tally[:m] = count_at_least(probabilities, self.classes, self.floors)
        is_background = self.model.background_[labels]
        screen = self.screens.get(probabilities.dtype, False)
        if screen is False:
            screen = self.screens[probabilities.dtype] = self.model._gate_screen(np.float16)
        if screen is not None and screen[2] is not None and isinstance(probabilities,
                                                                        PlaneRows):
            planes, index = probabilities.planes, probabilities.index
            column = np.take(planes[screen[0][0]], index)  # every kept voxel: no index gather
            bound = np.float16(screen[2]).view(np.int16)
            unsure = column.view(np.int16) < bound
            unsure &= is_background
            background = np.flatnonzero(unsure)
        elif screen is not None:
            background = np.flatnonzero(is_background)
            background = background[_unsure_rows(take_rows(probabilities, background),
                                                 *screen)]
        else:  # no screen: every background row is a candidate
            background = np.flatnonzero(is_background)
        candidates = take_rows(probabilities, background)
        # the flagged rows class by class: one column of codes at a time (the gathered rows
        # of class planes are F-ordered: each column is contiguous)
        counts = tally[m:-1].reshape(-1, N_CODES)
        for rows, passed in ((labelled, flags), (candidates, occupied_of(candidates))):
            if not passed.any():
                continue
            codes = take_rows(rows.view(np.uint16), np.flatnonzero(passed))
            codes &= np.uint16(0x7FFF)  # -0.0 counted as +0.0, as the size stage reads it
            for c in self.others.tolist():
                counts[c, : 1 << 15] += np.bincount(codes[:, c], minlength=1 << 15)
        return tally

    def decide(self, candidates: np.ndarray, gated: np.ndarray, cccp: np.ndarray,
               tally: np.ndarray) -> tuple[np.ndarray, dict] | None:
        """The candidates that fall back by size and their entries (as
        :class:`hcp.hierarchical._size._SizeStage`), or ``None`` where the counts of this pass
        cannot tell (the size stage then counts)."""
        m = self.classes.shape[0]
        if tally[-1] or not np.isin(candidates, self.classes).all() or not np.array_equal(
                self.hint[candidates], cccp[candidates]):
            return None
        k = self.model.n_classes_
        codes = tally[m:-1].reshape(k, N_CODES)
        floors = lac_floors(gated[candidates], np.float16)
        bits = np.where(floors <= 0, 0, floors.astype(np.float16).view(np.uint16))
        inside = np.array([codes[c, int(b):].sum() for c, b in
                           zip(candidates.tolist(), bits.tolist(), strict=True)], dtype=np.int64)
        without = tally[:m][np.searchsorted(self.classes, candidates)]
        larger = inside > SIZE_MARGIN * without
        entries = {int(c): (int(g), int(w)) for c, g, w in
                   zip(candidates[larger], inside[larger], without[larger], strict=True)}
        return candidates[larger], entries


#: Bits of a float16 code (a class's codes are its bins ``c * N_CODES + code``).
CODE_BITS = N_CODES.bit_length() - 1
