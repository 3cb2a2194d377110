"""Groups (Mondrian categories) on SCP and CCCP: crepes agreement, exact per-cell quantiles,
coverage within groups, fallback, persistence, bad groups."""

import warnings

import numpy as np
import pytest
from crepes import ConformalClassifier

from hcp import (
    ClassConditionalConformalClassifier,
    HierarchicalConformalClassifier,
    SplitConformalClassifier,
    load_json,
)
from hcp.quantile import conformal_quantile


def _group_shifted_data(rng, n, n_classes=3, n_groups=3):
    """Rows whose probabilities are sharper in some groups than in others, so one pooled
    threshold per class over-covers one group and under-covers another."""
    groups = rng.integers(0, n_groups, n)
    labels = rng.integers(0, n_classes, n)
    sharpness = np.array([4.0, 1.5, 0.6])[groups]
    logits = rng.normal(size=(n, n_classes))
    logits[np.arange(n), labels] += sharpness
    P = np.exp(logits)
    return P / P.sum(axis=1, keepdims=True), labels, groups * 7 - 3  # arbitrary group values


def test_cccp_with_groups_equals_crepes_mondrian():
    rng = np.random.default_rng(11)
    P, y, g = _group_shifted_data(rng, 6000)
    cal, test = slice(0, 3000), slice(3000, None)
    # crepes keeps a label when its p-value (1 + #{cal >= s}) / (n + 1) is >= alpha, one
    # order statistic more than the conformal rank ceil((n + 1)(1 - alpha)) where
    # alpha (n + 1) is a whole number; at this alpha it never is (n < 10**7), so the two rules
    # are the same cut
    alpha = 0.1234567
    model = ClassConditionalConformalClassifier(alpha=alpha).fit(P[cal], y[cal], groups=g[cal])
    ours = model.predict_set(P[test], groups=g[test])
    values = np.unique(g)
    cell = lambda labels, groups: labels * len(values) + np.searchsorted(values, groups)  # noqa: E731
    crepes = ConformalClassifier().fit(1.0 - P[cal][np.arange(3000), y[cal]],
                                       bins=cell(y[cal], g[cal]))
    theirs = np.stack(
        [crepes.predict_set(1.0 - P[test][:, [k]], bins=cell(np.full(3000, k), g[test]),
                            confidence=1 - alpha, smoothing=False)[:, 0]
         for k in range(3)], axis=1).astype(bool)
    assert not model.group_fallback_.any()
    np.testing.assert_array_equal(ours, theirs)


def test_scp_with_groups_equals_crepes_mondrian():
    rng = np.random.default_rng(12)
    P, y, g = _group_shifted_data(rng, 4000)
    alpha = 0.2345671  # alpha (n + 1) not whole: see the CCCP test
    model = SplitConformalClassifier(alpha=alpha).fit(P[:2000], y[:2000], groups=g[:2000])
    crepes = ConformalClassifier().fit(1.0 - P[:2000][np.arange(2000), y[:2000]],
                                       bins=g[:2000])
    theirs = crepes.predict_set(1.0 - P[2000:], bins=g[2000:], confidence=1 - alpha,
                                smoothing=False).astype(bool)
    np.testing.assert_array_equal(model.predict_set(P[2000:], groups=g[2000:]), theirs)


def test_cell_thresholds_are_the_per_cell_conformal_quantiles():
    rng = np.random.default_rng(3)
    P, y, g = _group_shifted_data(rng, 2500)
    alpha = np.array([0.1, 0.2, 0.05])
    model = ClassConditionalConformalClassifier(alpha=alpha).fit(P, y, groups=g)
    scores = 1.0 - P[np.arange(y.size), y]
    for j, value in enumerate(model.group_values_):  # slow reference, one cell at a time
        for k in range(3):
            rows = (y == k) & (g == value)
            assert model.group_counts_[k, j] == rows.sum()
            assert model.group_thresholds_[k, j] == conformal_quantile(scores[rows], alpha[k])
    pooled = ClassConditionalConformalClassifier(alpha=alpha).fit(P, y)
    np.testing.assert_array_equal(model.thresholds_, pooled.thresholds_)


def test_coverage_within_each_class_and_group_over_repeated_splits():
    rng = np.random.default_rng(2024)
    n_splits, n_cal, n_test, alpha = 80, 1500, 1500, 0.1
    covered = np.zeros((3, 3))
    support = np.zeros((3, 3))
    pooled_covered = np.zeros((3, 3))
    for _ in range(n_splits):
        P, y, g = _group_shifted_data(rng, n_cal + n_test)
        cal, test = slice(0, n_cal), slice(n_cal, None)
        model = ClassConditionalConformalClassifier(alpha=alpha).fit(P[cal], y[cal],
                                                                     groups=g[cal])
        pooled = ClassConditionalConformalClassifier(alpha=alpha).fit(P[cal], y[cal])
        hit = model.predict_set(P[test], groups=g[test])[np.arange(n_test), y[test]]
        pooled_hit = pooled.predict_set(P[test])[np.arange(n_test), y[test]]
        cell = y[test] * 3 + np.searchsorted(model.group_values_, g[test])
        covered += np.bincount(cell, weights=hit, minlength=9).reshape(3, 3)
        pooled_covered += np.bincount(cell, weights=pooled_hit, minlength=9).reshape(3, 3)
        support += np.bincount(cell, minlength=9).reshape(3, 3)
    rate = covered / support
    se = np.sqrt(alpha * (1 - alpha) / support)
    assert (rate >= 1 - alpha - 3 * se).all(), rate
    # each cell has ~167 rows: coverage at most 1 - alpha + 1/(n+1) on average, plus noise
    assert (rate <= 1 - alpha + 1 / 150 + 4 * se).all(), rate
    # the groups matter here: one pooled threshold per class misses the hardest group
    assert (pooled_covered / support)[:, 2].max() < 1 - alpha - 3 * se.max()


def test_a_cell_whose_rank_equals_its_count_keeps_its_own_threshold():
    # alpha = 0.1 and 9 rows: rank ceil(10 * 0.9) = 9 = n, the cell's largest score (finite)
    rng = np.random.default_rng(6)
    P, y, g = _group_shifted_data(rng, 3000)
    g[:9] = 1000
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback warning either
        model = SplitConformalClassifier(alpha=0.1).fit(P, y, groups=g)
    last = model.group_values_.tolist().index(1000)
    assert model.group_counts_[last] == 9 and not model.group_fallback_.any()
    assert model.group_thresholds_[last] == (1.0 - P[np.arange(9), y[:9]]).max()


def test_small_cells_fall_back_to_the_pooled_threshold_and_are_reported():
    rng = np.random.default_rng(5)
    P, y, g = _group_shifted_data(rng, 3000)
    g[:4] = 1000  # a group of four rows: no class reaches rank <= count at alpha = 0.1
    with pytest.warns(UserWarning, match="group 1000"):
        model = ClassConditionalConformalClassifier(alpha=0.1).fit(P, y, groups=g)
    last = model.group_values_.tolist().index(1000)
    assert model.group_fallback_[:, last].all() and not model.group_fallback_[:, :last].any()
    np.testing.assert_array_equal(model.group_thresholds_[:, last], model.thresholds_)
    sets = model.predict_set(P[:4], groups=g[:4])
    np.testing.assert_array_equal(sets, model.predict_set(P[:4], groups=g[:4]))
    pooled = ClassConditionalConformalClassifier(alpha=0.1).fit(P, y)
    np.testing.assert_array_equal(sets, pooled.predict_set(P[:4]))


@pytest.mark.parametrize("cls", [SplitConformalClassifier, ClassConditionalConformalClassifier])
def test_json_round_trip_with_and_without_groups(cls):
    rng = np.random.default_rng(8)
    P, y, g = _group_shifted_data(rng, 1200)
    g[:3] = 50
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = cls(alpha=0.2).fit(P, y, groups=g)
    loaded = load_json(model.to_json())
    for name in ("group_values_", "group_thresholds_", "group_counts_", "group_fallback_"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
    np.testing.assert_array_equal(loaded.predict_set(P, groups=g), model.predict_set(P, groups=g))
    plain = load_json(cls(alpha=0.2).fit(P, y).to_json())
    assert plain.group_values_ is None
    # a file from before groups existed (no group keys) still loads
    import json

    payload = json.loads(cls(alpha=0.2).fit(P, y).to_json())
    for name in ("group_values_", "group_thresholds_", "group_counts_", "group_fallback_"):
        del payload["fitted"][name]
    assert load_json(json.dumps(payload)).group_values_ is None


def test_tampered_group_state_is_refused():
    import json

    rng = np.random.default_rng(9)
    P, y, g = _group_shifted_data(rng, 1500)
    payload = json.loads(ClassConditionalConformalClassifier(alpha=0.2).fit(
        P, y, groups=g).to_json())
    payload["fitted"]["group_counts_"]["__ndarray__"][0] += 1
    with pytest.raises(ValueError, match="group_counts_"):
        load_json(json.dumps(payload))
    payload = json.loads(ClassConditionalConformalClassifier(alpha=0.2).fit(
        P, y, groups=g).to_json())
    payload["fitted"]["group_fallback_"] = None
    with pytest.raises(ValueError, match="group_fallback_: null"):
        load_json(json.dumps(payload))


def test_bad_groups():
    rng = np.random.default_rng(1)
    P, y, g = _group_shifted_data(rng, 300)
    model = ClassConditionalConformalClassifier(alpha=0.2)
    with pytest.raises(ValueError, match=r"groups: expected shape \(300,\)"):
        model.fit(P, y, groups=g[:10])
    with pytest.raises(ValueError, match="groups: row 2 is nan"):
        model.fit(P, y, groups=np.where(np.arange(300) == 2, np.nan, 1.0))
    with pytest.raises(ValueError, match="groups: row 0 is 0.5"):
        model.fit(P, y, groups=np.full(300, 0.5))
    with pytest.raises(TypeError, match="integer group values"):
        model.fit(P, y, groups=np.array(["a"] * 300))
    with pytest.raises(TypeError, match="integer group values"):
        model.fit(P, y, groups=np.ones(300, dtype=bool))
    plain = ClassConditionalConformalClassifier(alpha=0.2).fit(P, y)
    with pytest.raises(ValueError, match="calibrated without groups"):
        plain.predict_set(P, groups=g)
    grouped = ClassConditionalConformalClassifier(alpha=0.2).fit(P, y, groups=g)
    with pytest.raises(ValueError, match="calibrated with groups"):
        grouped.predict_set(P)
    with pytest.raises(ValueError, match="row 1 has group 99"):
        grouped.predict_set(P[:2], groups=[g[0], 99])
    with pytest.raises(ValueError, match=r"groups: expected shape \(2,\)"):
        grouped.predict_set(P[:2], groups=g[:3])
    hcp = HierarchicalConformalClassifier(alpha=0.2, rare_classes=[2], rule="paper")
    with pytest.raises(ValueError, match="rule='direct' only"):
        hcp.fit(P, y, groups=g)


def test_torch_input_with_groups_gives_the_numpy_sets():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(4)
    P, y, g = _group_shifted_data(rng, 1000)
    P32 = P.astype(np.float32)
    P32 /= P32.sum(axis=1, keepdims=True)
    model = ClassConditionalConformalClassifier(alpha=0.2).fit(P32, y, groups=g)
    on_torch = ClassConditionalConformalClassifier(alpha=0.2).fit(
        torch.from_numpy(P32), torch.from_numpy(y), groups=torch.from_numpy(g))
    np.testing.assert_array_equal(on_torch.group_thresholds_, model.group_thresholds_)
    sets = on_torch.predict_set(torch.from_numpy(P32), groups=torch.from_numpy(g))
    assert isinstance(sets, torch.Tensor)
    np.testing.assert_array_equal(sets.numpy(), model.predict_set(P32, groups=g))


def _float_rows(rng, n, dtype):
    P, y, g = _group_shifted_data(rng, n)
    P = P.astype(dtype)
    return (P / P.sum(axis=1, keepdims=True)).astype(dtype), y, g


def _same_group_fit(a, b):
    for name in ("group_values_", "group_thresholds_", "group_counts_", "group_fallback_"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.n_calibration_ == b.n_calibration_


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("cls", [SplitConformalClassifier, ClassConditionalConformalClassifier])
def test_fit_streaming_with_groups_equals_fit(dtype, cls):
    from hcp.streaming import fit_streaming

    rng = np.random.default_rng(21)
    P, y, g = _float_rows(rng, 4000, dtype)
    g[:3] = 40  # a small group: fallback cells too
    chunks = [(P[i:i + 700], y[i:i + 700], g[i:i + 700]) for i in range(0, 4000, 700)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        streamed = fit_streaming(cls(alpha=0.1), chunks, group_values=np.unique(g),
                                 max_candidates=64)  # small: radix passes run too
        reference = cls(alpha=0.1).fit(P, y, groups=g)
    _same_group_fit(streamed, reference)
    np.testing.assert_array_equal(streamed.predict_set(P, groups=g),
                                  reference.predict_set(P, groups=g))


def test_fit_streaming_group_errors():
    from hcp.streaming import fit_streaming

    rng = np.random.default_rng(22)
    P, y, g = _float_rows(rng, 600, np.float64)
    chunks = [(P[:300], y[:300], g[:300]), (P[300:], y[300:], g[300:])]
    with pytest.raises(ValueError, match="chunk 0 groups: row .* which group_values does not"):
        fit_streaming(ClassConditionalConformalClassifier(alpha=0.2), chunks,
                      group_values=np.unique(g)[:-1])
    with pytest.raises(TypeError, match="not a .probabilities, labels, groups. triple"):
        fit_streaming(ClassConditionalConformalClassifier(alpha=0.2), [(P, y)],
                      group_values=[0])
    with pytest.raises(ValueError, match="group_values: .* repeats"):
        fit_streaming(ClassConditionalConformalClassifier(alpha=0.2), chunks,
                      group_values=[1, 1])
    with pytest.raises(ValueError, match="rule='direct' only"):
        fit_streaming(HierarchicalConformalClassifier(alpha=0.2, rare_classes=[2],
                                                      rule="paper"), chunks,
                      group_values=np.unique(g))


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_occ_fit_stream_with_range_groups_equals_fit(dtype):
    from hcp.occ import fit_stream, grid_to_rows, range_groups

    rng = np.random.default_rng(23)
    shape = (32, 32, 2)
    scans = []
    for _ in range(3):
        P = rng.dirichlet(np.full(4, 0.5), size=shape).transpose(3, 0, 1, 2).astype(dtype)
        labels = rng.integers(0, 4, shape)
        labels[0, :3, 0] = 255
        scans.append(((P / P.sum(axis=0, keepdims=True)).astype(dtype), labels))
    bands = range_groups(shape, ranges=(1.6, 3.2, 6.4), voxel_size=0.2)
    model = fit_stream(ClassConditionalConformalClassifier(alpha=0.1), scans, groups=bands)
    rows = [grid_to_rows(P, labels) for P, labels in scans]
    reference = ClassConditionalConformalClassifier(alpha=0.1).fit(
        np.concatenate([r.rows for r in rows]),
        np.concatenate([r.labels for r in rows]).astype(np.int64),
        groups=np.concatenate([bands.reshape(-1)[r.index] for r in rows]))
    _same_group_fit(model, reference)
    with pytest.raises(ValueError, match="groups: expected an .X, Y, Z. grid"):
        fit_stream(ClassConditionalConformalClassifier(alpha=0.1), scans,
                   groups=bands.reshape(-1))


@pytest.mark.parametrize("dtype", [np.float16, np.float64])
def test_fit_dask_with_groups_equals_fit(dtype):
    da = pytest.importorskip("dask.array")
    from hcp.occ.distributed import fit_dask

    rng = np.random.default_rng(24)
    P, y, g = _float_rows(rng, 3000, dtype)
    valid = rng.random(3000) < 0.8
    for cls in (SplitConformalClassifier, ClassConditionalConformalClassifier):
        model = fit_dask(cls(alpha=0.1), da.from_array(P, chunks=(700, 3)),
                         da.from_array(y, chunks=700), da.from_array(valid, chunks=700),
                         groups=da.from_array(g, chunks=700), max_candidates=64)
        _same_group_fit(model, cls(alpha=0.1).fit(P[valid], y[valid], groups=g[valid]))
    bad = g.astype(float)
    bad[5] = np.nan
    with pytest.raises(ValueError, match=r"groups \(block 0\): row 5 is nan"):
        fit_dask(ClassConditionalConformalClassifier(alpha=0.1), da.from_array(P, chunks=(700, 3)),
                 da.from_array(y, chunks=700), groups=da.from_array(bad, chunks=700))


def test_array_api_input_with_groups_gives_the_numpy_sets():
    xp = pytest.importorskip("array_api_strict")
    rng = np.random.default_rng(14)
    P, y, g = _group_shifted_data(rng, 1500)
    host = ClassConditionalConformalClassifier(alpha=0.2).fit(P, y, groups=g)
    device = ClassConditionalConformalClassifier(alpha=0.2).fit(
        xp.asarray(P), xp.asarray(y), groups=xp.asarray(g))
    np.testing.assert_array_equal(device.group_thresholds_, host.group_thresholds_)
    sets = device.predict_set(xp.asarray(P), groups=xp.asarray(g))
    np.testing.assert_array_equal(np.asarray(sets), host.predict_set(P, groups=g))


@pytest.mark.parametrize("score", ["lac", "aps"])
@pytest.mark.parametrize("cls", [SplitConformalClassifier, ClassConditionalConformalClassifier])
def test_grouped_sets_equal_each_groups_own_threshold_sets(cls, score):
    """The table path (LAC) and the group-by-group path (other scores) give, row by row, the
    sets of the row's group's thresholds."""
    from hcp.score_objects import label_score

    rng = np.random.default_rng(31)
    P, y, g = _group_shifted_data(rng, 3000)
    P = P.astype(np.float32)
    P /= P.sum(axis=1, keepdims=True)
    model = cls(alpha=0.15, score=score).fit(P, y, groups=g)
    sets = model.predict_set(P, groups=g)
    rule_of = label_score(score).set_rule
    for j, value in enumerate(model.group_values_):
        rows = g == value
        own = rule_of(model.group_thresholds_[..., j], P.dtype)(P[rows])
        np.testing.assert_array_equal(sets[rows], own)
