"""HCP with groups (Mondrian): both levels calibrated per (class, group).

Coverage per (class, group) over repeated splits, exact equality with per-group fits without
groups (the definition when no cell is too small), the pooled fallback of too-small cells,
the single-group identity, bad groups, persistence, and streaming / Dask / tensor identity."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcp import HierarchicalConformalClassifier, LabelTree, load_json
from hcp.quantile import conformal_rank

TREE = {"empty": [0], "occupied": {"vehicle": [1, 2], "human": [3, 4]}}


def _banded(rng, n, n_classes=4, far_shift=2.0):
    """Rows in three range bands, sharp near and blurred far; far away the rare class (the
    last one) looks empty: its rows put extra mass on the empty class 0."""
    band = rng.choice(3, size=n, p=[0.3, 0.35, 0.35])
    weights = {4: [0.6, 0.2, 0.12, 0.08], 5: [0.5, 0.2, 0.12, 0.1, 0.08]}[n_classes]
    y = rng.choice(n_classes, size=n, p=weights)
    logits = rng.normal(size=(n, n_classes))
    logits[np.arange(n), y] += np.array([3.0, 2.0, 1.2])[band]
    logits[(band == 2) & (y == n_classes - 1), 0] += far_shift
    P = np.exp(logits)
    return P / P.sum(axis=1, keepdims=True), y, band * 5 + 2  # group values 2, 7, 12


def _model(**extra):
    params = {"alpha": 0.1, "rare_classes": [3], "occupied_alpha": 0.05, **extra}
    return HierarchicalConformalClassifier(**params)


def _tree_model():
    return HierarchicalConformalClassifier(alpha=0.1, rare_classes=[4], occupied_alpha=0.05,
                                           tree=TREE)


def _quiet(function, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return function(*args, **kwargs)


def _same(a, b, name):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=name)
    else:
        assert a == b, name


def _same_fit(a, b):
    """Every fitted attribute, and every group's fitted state, the same."""
    for name in a._fitted_attributes:
        left, right = getattr(a, name), getattr(b, name)
        if name == "group_fitted_" and left is not None:
            assert len(left) == len(right)
            for one, other in zip(left, right, strict=True):
                assert one.keys() == other.keys()
                for key in one:
                    _same(one[key], other[key], f"{name}.{key}")
        else:
            _same(left, right, name)


PER_GROUP = ("occupied_thresholds_", "semantic_thresholds_", "fallback_thresholds_",
             "occupied_hits_", "occupied_misses_", "occupied_alpha_", "node_gate_thresholds_")


@pytest.mark.parametrize("make", [_model, _tree_model])
def test_one_group_gives_the_fit_without_groups(make):
    rng = np.random.default_rng(1)
    P, y, _ = _banded(rng, 4000, n_classes=5 if make is _tree_model else 4)
    P = P.astype(np.float32)
    P /= P.sum(axis=1, keepdims=True)
    one = np.full(4000, 3)
    plain = _quiet(make().fit, P, y)
    grouped = _quiet(make().fit, P, y, groups=one)
    for name in plain._fitted_attributes:  # the pooled attributes are the plain fit's
        if not name.startswith("group_"):
            _same(getattr(grouped, name), getattr(plain, name), name)
    np.testing.assert_array_equal(grouped.predict_set(P, groups=one), plain.predict_set(P))
    np.testing.assert_array_equal(grouped.predict_occupied(P, groups=one),
                                  plain.predict_occupied(P))
    np.testing.assert_array_equal(grouped.predict_node(P, groups=one), plain.predict_node(P))


@pytest.mark.parametrize("make", [_model, _tree_model])
def test_thresholds_equal_fits_without_groups_on_each_groups_rows(make):
    """With no cell too small, each group's fit IS the fit without groups on its rows (gates,
    plug-in miss rates, direct-rule and fallback thresholds), and the pooled attributes are
    the fit without groups on all rows."""
    rng = np.random.default_rng(2)
    P, y, g = _banded(rng, 9000, n_classes=5 if make is _tree_model else 4)
    grouped = _quiet(make().fit, P, y, groups=g)
    assert not grouped.group_fallback_.any() and not grouped.group_gate_fallback_.any()
    _same_fit(_quiet(make().fit, P, y), _with_pooled_only(grouped))
    sets = grouped.predict_set(P, groups=g)
    occupied = grouped.predict_occupied(P, groups=g)
    for j, value in enumerate(np.unique(g)):
        rows = g == value
        alone = _quiet(make().fit, P[rows], y[rows])
        state = grouped.group_fitted_[j]
        for name in PER_GROUP:
            _same(state[name], getattr(alone, name), name)
        np.testing.assert_array_equal(grouped.group_thresholds_[:, j], alone.semantic_thresholds_)
        np.testing.assert_array_equal(grouped.group_counts_[:, j],
                                      np.bincount(y[rows], minlength=P.shape[1]))
        np.testing.assert_array_equal(sets[rows], alone.predict_set(P[rows]))
        np.testing.assert_array_equal(occupied[rows], alone.predict_occupied(P[rows]))


def _with_pooled_only(model):
    """A copy of a grouped model's attributes with the group attributes cleared."""
    twin = _model() if model.tree is None else _tree_model()
    for name in model._fitted_attributes:
        setattr(twin, name, None if name.startswith("group_") else getattr(model, name))
    return twin


def test_small_cells_fall_back_to_the_pooled_model_and_are_named():
    rng = np.random.default_rng(3)
    P, y, g = _banded(rng, 6000)
    small = np.flatnonzero(g == 12)[:40]
    g[small] = 99  # 40 rows: every rare cell too small for alpha_o = 0.05 (needs 19 + rows)
    n_rare = int((y[small] == 3).sum())
    with pytest.warns(UserWarning, match=rf"class 3 in group 99 \({n_rare} rows, gate level "
                                         r"alpha_o 0.05 needs 19\): too few rows"):
        model = _model().fit(P, y, groups=g)
    column = list(model.group_values_).index(99)
    counts = model.group_counts_[:, column]
    expected = np.array([False] + [conformal_rank(int(n), 0.1) > n for n in counts[1:]])
    expected[3] = True
    np.testing.assert_array_equal(model.group_fallback_[:, column], expected)
    assert model.group_gate_fallback_[:, column].tolist() == [False, False, False, True]
    assert model.group_occupied_thresholds_[3, column] == model.occupied_thresholds_[3]
    voxel = model.guarantees()["voxel"]
    assert voxel[2].startswith("class 3: P(y in set | voxel of class y in group g) >= 0.9 for "
                               "groups [2, 7, 12] ")
    assert "groups [99] have too few rows and use the fit without groups" in voxel[2]
    assert voxel[3].endswith("for groups [2, 7, 12] (voxel quantile of the gate in the group); "
                             "groups [99] use the gate without groups")
    rows = g == 99
    pooled = _quiet(_model().fit, P, y)
    sets = model.predict_set(P[rows], groups=g[rows])
    np.testing.assert_array_equal(sets[:, expected], pooled.predict_set(P[rows])[:, expected])
    # the other classes: the direct rule on the group's rows through the group's gate (here
    # the pooled gate, its only rare class having fallen back), computed slowly
    gate = pooled.predict_occupied(P[rows])
    np.testing.assert_array_equal(model.predict_occupied(P[rows], groups=g[rows]), gate)
    state = model.group_fitted_[column]
    for c in np.flatnonzero(~expected & ~model.background_):
        mine = y[rows] == c
        composite = np.where(gate[mine], 1.0 - P[rows][mine, c], np.inf)
        k = conformal_rank(int(mine.sum()), 0.1)
        assert state["semantic_thresholds_"][c] == np.sort(composite)[k - 1]


def _coverage(sets, y, g, values, n_classes):
    """(class, group) coverage table."""
    out = np.full((n_classes, len(values)), np.nan)
    for j, value in enumerate(values):
        for c in range(1, n_classes):
            rows = (g == value) & (y == c)
            out[c, j] = sets[rows, c].mean()
    return out


def test_coverage_per_class_and_group_over_repeated_splits():
    """Grouped HCP meets every (class, group) target; pooled HCP misses the rare class far
    away (where it looks empty), by far more than the tolerance."""
    rng = np.random.default_rng(4)
    n_splits, n_cal, n_test, alpha = 30, 4000, 20000, 0.1
    values = np.array([2, 7, 12])
    grouped_cov, pooled_cov, cal_counts = [], [], []
    for _ in range(n_splits):
        P, y, g = _banded(rng, n_cal)
        Pt, yt, gt = _banded(rng, n_test)
        grouped = _quiet(_model().fit, P, y, groups=g)
        pooled = _quiet(_model().fit, P, y)
        assert not grouped.group_fallback_.any()
        grouped_cov.append(_coverage(grouped.predict_set(Pt, groups=gt), yt, gt, values, 4))
        pooled_cov.append(_coverage(pooled.predict_set(Pt), yt, gt, values, 4))
        cal_counts.append(grouped.group_counts_)
    grouped_mean = np.mean(grouped_cov, axis=0)[1:]
    pooled_mean = np.mean(pooled_cov, axis=0)[1:]
    # Per split, a cell's coverage has variance at most about a(1-a)/(n+2) (its Beta law)
    # plus the test rows' a(1-a)/m; the mean over splits divides both by the split count.
    n_cell = np.mean(cal_counts, axis=0)[1:]
    test_cell = n_cell * n_test / n_cal
    sd = np.sqrt(alpha * (1 - alpha) * (1 / (n_cell + 2) + 1 / test_cell) / n_splits)
    assert (grouped_mean >= 1 - alpha - 4 * sd).all(), grouped_mean
    assert pooled_mean[2, 2] < 1 - alpha - 10 * sd[2, 2], pooled_mean


def test_bad_groups_are_clear_errors():
    rng = np.random.default_rng(5)
    P, y, g = _banded(rng, 2000)
    with pytest.raises(ValueError, match=r"groups: expected shape \(2000,\)"):
        _model().fit(P, y, groups=g[:-1])
    bad = g.astype(float)
    bad[7] = np.nan
    with pytest.raises(ValueError, match="groups: row 7 is nan"):
        _model().fit(P, y, groups=bad)
    bad[7] = 2.5
    with pytest.raises(ValueError, match="groups: row 7 is 2.5, expected a whole number"):
        _model().fit(P, y, groups=bad)
    with pytest.raises(TypeError, match="groups: expected integer group values"):
        _model().fit(P, y, groups=g > 5)
    with pytest.raises(ValueError, match="rule='direct' only"):
        _model(rule="paper").fit(P, y, groups=g)
    with pytest.raises(ValueError, match="groups: not combined with occupied_risk"):
        _model(occupied_risk=0.1).fit(P, y, groups=g, scan_index=np.arange(2000) // 100)
    model = _quiet(_model().fit, P, y, groups=g)
    for predict in (model.predict_set, model.predict_occupied, model.predict_node):
        with pytest.raises(ValueError, match="row 1 has group 5, which the model was not "
                                             r"calibrated on \(groups \[2, 7, 12\]\)"):
            predict(P[:2], groups=[2, 5])
        with pytest.raises(ValueError, match="calibrated with groups; pass the group"):
            predict(P[:2])
    plain = _quiet(_model().fit, P, y)
    with pytest.raises(ValueError, match="calibrated without groups"):
        plain.predict_occupied(P[:2], groups=[2, 2])


@pytest.mark.parametrize("make", [_model, _tree_model])
def test_persistence_round_trip_with_groups(make):
    rng = np.random.default_rng(6)
    P, y, g = _banded(rng, 5000, n_classes=5 if make is _tree_model else 4)
    g[:30] = 40  # a small group: fallback cells
    y[:2] = P.shape[1] - 1
    model = _quiet(make().fit, P, y, groups=g)
    assert model.group_fallback_.any() and model.group_gate_fallback_.any()
    text = model.to_json()
    loaded = load_json(text)
    _same_fit(loaded, model)
    np.testing.assert_array_equal(loaded.predict_set(P, groups=g), model.predict_set(P, groups=g))
    np.testing.assert_array_equal(loaded.predict_occupied(P, groups=g),
                                  model.predict_occupied(P, groups=g))
    assert load_json(loaded.to_json()).to_json() == text


def test_tampered_group_state_is_refused():
    import json

    rng = np.random.default_rng(7)
    P, y, g = _banded(rng, 4000)
    payload = json.loads(_quiet(_model().fit, P, y, groups=g).to_json())

    def loads_with(change):
        copy = json.loads(json.dumps(payload))
        change(copy["fitted"])
        return load_json(json.dumps(copy))

    def flip_fallback(fitted):
        fitted["group_fallback_"]["__ndarray__"][5] = True

    def move_threshold(fitted):  # the table no longer agrees with the group's state
        fitted["group_fitted_"][1]["semantic_thresholds_"]["__ndarray__"][1] = 0.01

    def infinite_threshold(fitted):  # +inf where the group's counts give a finite one
        fitted["group_fitted_"][1]["semantic_thresholds_"]["__ndarray__"][1] = {
            "__float__": "inf"}

    def drop_groups(fitted):
        fitted["group_fitted_"] = None

    def shift_counts(fitted):
        fitted["group_counts_"]["__ndarray__"][3] += 1

    with pytest.raises(ValueError, match="group_fallback_"):
        loads_with(flip_fallback)
    with pytest.raises(ValueError, match="group_thresholds_: .* inconsistent with the saved "
                                         "group states"):
        loads_with(move_threshold)
    with pytest.raises(ValueError, match="group_fitted_\\[1\\]: fitted.semantic_thresholds_"):
        loads_with(infinite_threshold)
    with pytest.raises(ValueError, match="fitted.group_fitted_: null, but"):
        loads_with(drop_groups)
    with pytest.raises(ValueError, match="group_counts_"):
        loads_with(shift_counts)


def _float_rows(rng, n, dtype, n_classes=4):
    P, y, g = _banded(rng, n, n_classes)
    P = P.astype(dtype)
    return (P / P.sum(axis=1, keepdims=True)).astype(dtype), y, g


@pytest.mark.parametrize(("dtype", "gate"), [(np.float16, "kl"), (np.float16, "lac"),
                                            (np.float32, "kl"), (np.float64, "occupied")])
def test_fit_streaming_with_groups_equals_fit(dtype, gate):
    """float16 rows take the code histograms (every stage, with the LAC gate), the others the
    radix passes."""
    from hcp.streaming import fit_streaming

    rng = np.random.default_rng(8)
    P, y, g = _float_rows(rng, 5000, dtype)
    g[:25] = 40  # fallback cells too
    chunks = [(P[i:i + 900], y[i:i + 900], g[i:i + 900]) for i in range(0, 5000, 900)]
    streamed = _quiet(fit_streaming, _model(geometric_score=gate), chunks,
                      group_values=np.unique(g), max_candidates=64)  # small: radix passes too
    reference = _quiet(_model(geometric_score=gate).fit, P, y, groups=g)
    _same_fit(streamed, reference)
    np.testing.assert_array_equal(streamed.predict_set(P, groups=g),
                                  reference.predict_set(P, groups=g))


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_occ_fit_stream_with_range_groups_equals_fit(dtype):
    from hcp.occ import fit_stream, grid_to_rows, range_groups

    rng = np.random.default_rng(9)
    shape = (32, 32, 2)
    scans = []
    for _ in range(3):
        labels = rng.choice(4, size=shape, p=[0.6, 0.2, 0.12, 0.08])
        logits = rng.normal(size=(4, *shape))
        np.put_along_axis(logits, labels[None], np.take_along_axis(logits, labels[None], 0)
                          + 2.0, axis=0)
        P = np.exp(logits)
        labels[0, :3, 0] = 255
        scans.append(((P / P.sum(axis=0, keepdims=True)).astype(dtype), labels))
    bands = range_groups(shape, ranges=(1.6, 3.2, 6.4), voxel_size=0.2)
    model = _quiet(fit_stream, _model(), scans, groups=bands)
    rows = [grid_to_rows(P, labels) for P, labels in scans]
    reference = _quiet(
        _model().fit, np.concatenate([r.rows for r in rows]),
        np.concatenate([r.labels for r in rows]).astype(np.int64),
        groups=np.concatenate([bands.reshape(-1)[r.index] for r in rows]))
    _same_fit(model, reference)


@pytest.mark.parametrize("dtype", [np.float16, np.float64])
def test_fit_dask_with_groups_equals_fit(dtype):
    da = pytest.importorskip("dask.array")
    from hcp.occ.distributed import fit_dask

    rng = np.random.default_rng(10)
    P, y, g = _float_rows(rng, 4000, dtype, n_classes=5)
    valid = rng.random(4000) < 0.85
    for make in (_model, _tree_model):
        model = _quiet(fit_dask, make(), da.from_array(P, chunks=(900, 5)),
                       da.from_array(y, chunks=900), da.from_array(valid, chunks=900),
                       groups=da.from_array(g, chunks=900), max_candidates=64)
        _same_fit(model, _quiet(make().fit, P[valid], y[valid], groups=g[valid]))


def test_torch_input_with_groups_gives_the_numpy_fit_and_sets():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(11)
    P, y, g = _float_rows(rng, 3000, np.float32)
    model = _quiet(_model().fit, P, y, groups=g)
    on_torch = _quiet(_model().fit, torch.from_numpy(P), torch.from_numpy(y),
                      groups=torch.from_numpy(g))
    _same_fit(on_torch, model)
    sets = on_torch.predict_set(torch.from_numpy(P), groups=torch.from_numpy(g))
    assert isinstance(sets, torch.Tensor)
    np.testing.assert_array_equal(sets.numpy(), model.predict_set(P, groups=g))
    nodes = on_torch.predict_node(torch.from_numpy(P), groups=torch.from_numpy(g))
    np.testing.assert_array_equal(nodes.numpy(), model.predict_node(P, groups=g))


def test_predict_node_with_groups_reads_the_grouped_sets():
    from hcp.tree import deepest_nodes

    rng = np.random.default_rng(12)
    P, y, g = _banded(rng, 5000, n_classes=5)
    model = _quiet(_tree_model().fit, P, y, groups=g)
    tree = LabelTree.from_dict(TREE)
    np.testing.assert_array_equal(model.predict_node(P, groups=g),
                                  deepest_nodes(model.predict_set(P, groups=g), tree))


def test_tree_model_whose_rare_leaf_lacks_only_its_extra_ranks_loads():
    """A rare leaf under two gates takes its rank two higher; a file whose leaf has rows for
    one extra rank but not two (threshold +inf) loads (the check counts both gates)."""
    rng = np.random.default_rng(6)
    P, y, _ = _banded(rng, 300, n_classes=5)
    model = _quiet(_tree_model().fit, P, y)
    n = int((y == 4).sum())
    hits = int(model.occupied_hits_[4])
    assert conformal_rank(n, 0.1) + 1 <= hits < conformal_rank(n, 0.1) + 2
    assert model.semantic_thresholds_[4] == np.inf
    np.testing.assert_array_equal(load_json(model.to_json()).predict_set(P),
                                  model.predict_set(P))


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), shift=st.integers(-50, 50),
       scale=st.sampled_from([1, 3, 1000]))
def test_row_order_and_group_names_do_not_change_the_sets(seed, shift, scale):
    """The fit depends on the rows of each cell, not on the row order or the group values
    (any strictly increasing renaming gives the same sets)."""
    rng = np.random.default_rng(seed)
    P, y, g = _banded(rng, 1500)
    order = rng.permutation(1500)
    renamed = g * scale + shift
    model = _quiet(_model().fit, P, y, groups=g)
    other = _quiet(_model().fit, P[order], y[order], groups=renamed[order])
    for name in ("group_thresholds_", "group_occupied_thresholds_", "group_fallback_",
                 "group_counts_", "semantic_thresholds_", "occupied_thresholds_"):
        np.testing.assert_array_equal(getattr(other, name), getattr(model, name), name)
    np.testing.assert_array_equal(other.predict_set(P, groups=renamed),
                                  model.predict_set(P, groups=g))
