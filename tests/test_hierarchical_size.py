"""The direct rule's size check, however it is counted: in memory (the flagged rows kept, the
CCCP entries stopped once proved), in a pass of its own, or in float16 streaming's semantic pass
(two reads per scan) — always the decision and the entries of a slow count of every row."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hcp.calibration
from hcp import ClassConditionalConformalClassifier, HierarchicalConformalClassifier
from hcp._plane_rows import PlaneRows
from hcp.hierarchical import SIZE_MARGIN
from hcp.hierarchical._size import column_counts, count_at_least
from hcp.occ import LazyScans, fit_stream, grid_to_rows
from hcp.scores import kl_scores
from hcp.streaming import fit_streaming
from tests.rowdata import make_rows

#: α_o = 0.25 gates away about a quarter of each class: several classes fall back by size.
FALLBACK = dict(alpha=np.array([0.1, 0.1, 0.3, 0.3, 0.1, 0.3]), rare_classes=[5],
                occupied_alpha={5: 0.25}, epsilon=0.01)
#: A narrow gate: classes whose gated threshold is above CCCP's keep the gate.
KEEPS = dict(alpha=0.2, rare_classes=[5], occupied_alpha=0.05)


def fit_quietly(fit):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = fit()
    return model, [str(w.message) for w in caught]


def slow_size_check(model, p, y):
    """Per size candidate (a non-background class whose gated threshold is finite and above
    its CCCP one): (set entries through the gate, set entries of CCCP) on every row of ``p``,
    by float64 comparisons of each row (the gate from float64 KL scores)."""
    p64 = p.astype(np.float64)
    background = np.flatnonzero(model.background_)
    gate = kl_scores(p64, background, model.epsilon) <= np.max(
        model.occupied_thresholds_[model.rare_classes_])
    cccp = ClassConditionalConformalClassifier(alpha=model.alpha).fit(p, y).thresholds_
    out = {}
    for c in np.flatnonzero(~model.background_).tolist():
        gated = model.semantic_thresholds_[c]
        if np.isfinite(gated) and gated > cccp[c]:
            out[c] = (int(np.sum(gate & (1.0 - p64[:, c] <= gated))),
                      int(np.sum(1.0 - p64[:, c] <= cccp[c])), float(cccp[c]))
    return out


# -- the counting helpers ----------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.integers(1, 23), st.integers(0, 1300), st.integers(0, 2**32 - 1))
def test_column_counts_equal_a_sum_over_rows(width, rows, seed):
    passes = np.random.default_rng(seed).random((rows, width)) < 0.4
    np.testing.assert_array_equal(column_counts(passes), passes.sum(axis=0))
    np.testing.assert_array_equal(column_counts(np.asfortranarray(passes)), passes.sum(axis=0))


@pytest.mark.parametrize("dtype, layout", [
    (dtype, layout) for dtype in (np.float16, np.float32, np.float64) for layout in ("C", "F")
] + [(np.float16, "planes"), (np.float16, "sparse planes")])  # only float16 stays as planes
def test_count_at_least_equals_the_comparison_of_every_row(dtype, layout):
    rng = np.random.default_rng(3)
    p, _ = make_rows(5000, 7, seed=4, dtype=dtype)
    p[:40, 2] = -0.0  # -0.0 reads as +0.0
    columns = np.array([1, 2, 5, 6])
    floors = np.array([0.05, 0.0, -1e-9, 0.3]).astype(dtype)
    floors[0] = p[7, 1]  # a floor some rows equal
    if layout == "F":
        rows = np.asfortranarray(p)
    elif layout.endswith("planes"):
        voxels = 5000 if layout == "planes" else 40000
        planes = np.zeros((7, voxels), dtype=np.float16)
        index = np.sort(rng.choice(voxels, size=5000, replace=False))
        planes[:, index] = p.T
        rows = PlaneRows(planes, index)
    else:
        rows = p
    want = [int(np.sum(np.where(p[:, c] == 0, 0, p[:, c]) >= f)) for c, f in
            zip(columns, floors, strict=True)]
    assert count_at_least(rows, columns, floors).tolist() == want


# -- every way of counting decides as the slow count -------------------------------------------
@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
@pytest.mark.parametrize("block_rows", [None, 257])
def test_in_memory_size_check_equals_the_slow_count(dtype, block_rows, monkeypatch):
    # A block size of 257 rows makes the in-memory CCCP count stop early on some classes.
    if block_rows is not None:
        monkeypatch.setattr(hcp.calibration, "LATER_BLOCK_ROWS", block_rows)
    switched = kept = 0
    for seed, params in ((40, FALLBACK), (41, FALLBACK), (42, KEEPS), (43, KEEPS)):
        p, y = make_rows(3000, 6, seed=seed, rare=[4, 5], empty_share=0.5, dtype=dtype)
        model, messages = fit_quietly(
            lambda p=p, y=y, params=params: HierarchicalConformalClassifier(**params).fit(p, y))
        for c, (inside, without, cccp) in slow_size_check(model, p, y).items():
            by_size = inside > SIZE_MARGIN * without
            assert (c in model.fallback_classes_.tolist()) == by_size
            named = any(f"class {c} ({inside} set entries through the gate on the calibration "
                        f"rows, {without} without)" in text for text in messages)
            assert named == by_size
            if by_size:
                assert model.fallback_thresholds_[c] == cccp
            switched += by_size
            kept += not by_size
    assert switched and kept  # the data exercise both outcomes


def _scans(seed, dtype, n_scans=3, shape=(8, 8, 16)):
    rng = np.random.default_rng(seed)
    scans = []
    for s in range(n_scans):
        p, y = make_rows(math.prod(shape), 6, seed=100 * seed + s, rare=[4, 5], empty_share=0.5,
                         dtype=dtype[s % len(dtype)] if isinstance(dtype, list) else dtype)
        labels = y.copy()
        labels[rng.random(labels.size) < 0.3] = 255
        scans.append((p.T.reshape(6, *shape).copy(), labels.reshape(shape).astype(np.uint8)))
    return scans


@pytest.mark.parametrize("dtype, reads", [(np.float16, 2), (np.float32, 4),
                                          ([np.float16, np.float32], 4)])
def test_fit_stream_size_check_equals_fit_with_its_reads(dtype, reads):
    # float16 scans: the semantic pass counts the size check (2 reads per scan); a float32 scan
    # among them sends the check to a pass of its own (the models are the same either way).
    for seed in range(2):
        scans = _scans(seed, dtype)
        loads = []

        def load(i, scans=scans, loads=loads):
            loads.append(i)
            return scans[i]

        streamed, stream_messages = fit_quietly(
            lambda scans=scans, load=load: fit_stream(
                HierarchicalConformalClassifier(**FALLBACK), LazyScans(range(len(scans)), load)))
        rows = [grid_to_rows(*scan) for scan in scans]
        # mixed scans: their rows as float32, which holds every value (the same scores)
        p = np.concatenate([r.rows.astype(np.float32) if isinstance(dtype, list) else r.rows
                            for r in rows])
        y = np.concatenate([r.labels for r in rows])
        reference, messages = fit_quietly(
            lambda p=p, y=y: HierarchicalConformalClassifier(**FALLBACK).fit(p, y))
        assert streamed.to_json() == reference.to_json()
        assert stream_messages == messages
        assert any("set entries through the gate" in text for text in messages)
        assert len(loads) == reads * len(scans)


def test_in_memory_fit_equals_chunked_streaming_on_size_fallbacks():
    p, y = make_rows(4000, 6, seed=9, rare=[4, 5], empty_share=0.5, dtype=np.float16)
    chunks = [(p[i : i + 700], y[i : i + 700]) for i in range(0, 4000, 700)]
    memory, memory_messages = fit_quietly(
        lambda: HierarchicalConformalClassifier(**FALLBACK).fit(p, y))
    streamed, stream_messages = fit_quietly(
        lambda: fit_streaming(HierarchicalConformalClassifier(**FALLBACK), chunks))
    assert memory.to_json() == streamed.to_json()
    assert memory_messages == stream_messages


# -- edges the counts must hold to (each found by a planted bug the tests above let through) ----
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_count_at_least_counts_every_row_of_every_block(dtype, monkeypatch):
    # 1000 C-ordered rows in blocks of 64 (the last one short): no row of a block left out.
    monkeypatch.setattr(hcp.hierarchical._size, "_COUNT_BLOCK_ROWS", 64)
    p, _ = make_rows(1000, 7, seed=5, dtype=dtype)
    columns = np.array([0, 3, 6])
    floors = np.array([0.0, 0.1, 0.2]).astype(dtype)
    floors[0] = np.finfo(dtype).smallest_subnormal  # every row but the zeros
    want = [int(np.sum(p[:, c].astype(np.float64) >= float(f)))
            for c, f in zip(columns, floors, strict=True)]
    assert count_at_least(p, columns, floors).tolist() == want


def _negative_zeros(p, seed):
    """``p`` with about a third of its values below 0.03 written as -0.0 (a valid probability,
    read as +0.0), their mass moved onto each row's largest entry."""
    rng = np.random.default_rng(seed)
    small = (p < 0.03) & (rng.random(p.shape) < 0.35)
    moved = np.where(small, p.astype(np.float64), 0.0).sum(axis=1)
    top = p.argmax(axis=1)
    out = p.astype(np.float64)
    out[np.arange(p.shape[0]), top] += moved
    out = out.astype(p.dtype)
    out[small & (np.arange(p.shape[1]) != top[:, None])] = -0.0
    return out


def test_size_check_reads_negative_zeros_as_zeros_in_memory_and_streamed():
    # float16 rows: -0.0 has the sign bit set, so its bit pattern is above every positive
    # floor's unless the sign is dropped. In memory the gated entries are counted on the
    # flagged rows; chunked streaming counts codes in the semantic pass: both as +0.0.
    for seed in (40, 41):
        p, y = make_rows(3000, 6, seed=seed, rare=[4, 5], empty_share=0.5, dtype=np.float16)
        p = _negative_zeros(p, seed)
        assert np.signbit(p[:, 1:][p[:, 1:] == 0]).sum() > 500
        memory, messages = fit_quietly(
            lambda p=p, y=y: HierarchicalConformalClassifier(**FALLBACK).fit(p, y))
        slow = slow_size_check(memory, p, y)
        assert slow
        for c, (inside, without, _) in slow.items():
            by_size = inside > SIZE_MARGIN * without
            assert (c in memory.fallback_classes_.tolist()) == by_size
            assert by_size == any(f"class {c} ({inside} set entries through the gate"
                                  in text for text in messages)
        chunks = [(p[i : i + 700], y[i : i + 700]) for i in range(0, 3000, 700)]
        streamed, stream_messages = fit_quietly(
            lambda chunks=chunks: fit_streaming(HierarchicalConformalClassifier(**FALLBACK),
                                                chunks))
        assert streamed.to_json() == memory.to_json()
        assert stream_messages == messages


def test_size_decisions_at_a_tie_keep_the_gate():
    # Gated entries exactly SIZE_MARGIN x the CCCP entries are not "larger": the class keeps
    # its gate, whichever way the entries were counted (the size stage or the semantic pass).
    from types import SimpleNamespace

    from hcp.calibration import N_CODES
    from hcp.hierarchical._size import _SizeCounts, _SizeStage

    assert SIZE_MARGIN * 4 == 5  # 5 entries against 4 is a tie
    model = SimpleNamespace(n_classes_=3, background_=np.array([True, False, False]))
    cccp = np.array([np.nan, 0.8, 0.8])
    gated = np.array([np.nan, 0.5, 0.5])
    counts = _SizeCounts(model, cccp)
    tally = np.zeros(counts.tally_size, dtype=np.int64)
    tally[:2] = [4, 4]  # CCCP entries of classes 1 and 2
    codes = tally[2:-1].reshape(3, N_CODES)
    floor_bit = int(np.float16(0.5).view(np.uint16))  # 1 - 0.5 <= 0.5: the gated floor
    codes[1, floor_bit] = 5  # a tie: keeps the gate
    codes[2, floor_bit] = 5
    codes[2, floor_bit - 1] = 9  # below the floor: not a set entry
    codes[2, floor_bit + 3] = 1  # 6 entries > 5: falls back
    candidates = np.array([1, 2])
    switched, entries = counts.decide(candidates, gated, cccp, tally)
    assert switched.tolist() == [2] and entries == {2: (6, 4)}

    stage = _SizeStage.__new__(_SizeStage)
    stage.model, stage.known_gated = model, None
    stage.classes, stage.cccp = candidates, cccp[candidates]
    stage.fallback = np.full(3, np.nan)
    out = stage.finish(None, None, np.array([0, 5, 6, 0, 4, 4]))
    assert out["fallback_classes_"].tolist() == [2] and stage.entries == {2: (6, 4)}
