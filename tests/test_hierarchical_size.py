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
