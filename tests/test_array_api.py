"""Array in, same array out: torch tensors and array-api-strict arrays give the numpy path's
decisions bit for bit, in their own namespace and on their own device."""

from __future__ import annotations

import numpy as np
import pytest

import hcp
from hcp import metrics

torch = pytest.importorskip("torch")
strict = pytest.importorskip("array_api_strict")

N_CLASSES = 6
RARE = [4, 5]


@pytest.fixture(autouse=True)
def device_code_on_cpu_tensors():
    """These tests run the device code on CPU tensors (by default those take the numpy path,
    see hcp.config; the tests of that route say so)."""
    with hcp.config_context(cpu_tensors="torch"):
        yield


def _data(n: int, seed: int, dtype=np.float32):
    """Softmax-like rows with a dominant empty class and two rare classes."""
    rng = np.random.default_rng(seed)
    y = rng.choice(N_CLASSES, size=n, p=[0.6, 0.15, 0.1, 0.07, 0.04, 0.04])
    logits = rng.normal(size=(n, N_CLASSES)) * 1.5
    logits[np.arange(n), y] += rng.uniform(0.0, 3.0, size=n)
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    return p.astype(dtype), y


def _estimators():
    alpha = np.array([0.1, 0.2, 0.15, 0.1, 0.1, 0.05])
    yield "scp-lac", lambda: hcp.SplitConformalClassifier(alpha=0.1)
    yield "scp-aps", lambda: hcp.SplitConformalClassifier(alpha=0.1, score="aps")
    yield "scp-raps", lambda: hcp.SplitConformalClassifier(
        alpha=0.1, score="raps", score_params={"penalty": 0.05, "k_reg": 1})
    yield "scp-topk", lambda: hcp.SplitConformalClassifier(alpha=0.1, score="topk")
    yield "cccp-lac", lambda: hcp.ClassConditionalConformalClassifier(alpha=alpha)
    yield "cccp-aps", lambda: hcp.ClassConditionalConformalClassifier(alpha=alpha, score="aps")
    for score in ("kl", "lac", "occupied"):
        yield f"hcp-{score}", lambda score=score: hcp.HierarchicalConformalClassifier(
            alpha=alpha, rare_classes=RARE, occupied_alpha=0.1, geometric_score=score)
    yield "hcp-fallback", lambda: hcp.HierarchicalConformalClassifier(
        alpha=alpha, rare_classes=RARE, occupied_alpha=0.15)  # classes 2-5 fall back
    yield "hcp-paper", lambda: hcp.HierarchicalConformalClassifier(
        alpha=alpha, rare_classes=RARE, occupied_alpha=0.1, rule="paper", unattainable="keep")


ESTIMATORS = dict(_estimators())


def _torch(array):
    return torch.from_numpy(np.ascontiguousarray(array))


def _strict(array):
    return strict.asarray(np.ascontiguousarray(array))


NAMESPACES = {"torch": _torch, "array-api-strict": _strict}


def _host(array) -> np.ndarray:
    if isinstance(array, torch.Tensor):
        return array.numpy()
    return np.asarray(strict.asarray(array, copy=True)._array) if hasattr(array, "_array") else (
        np.asarray(array))


# array-api-strict has no float16 (the standard does not define it); torch covers it.
CASES = [
    (namespace, dtype)
    for namespace in sorted(NAMESPACES)
    for dtype in (np.float16, np.float32, np.float64)
    if not (namespace == "array-api-strict" and dtype == np.float16)
]


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
@pytest.mark.parametrize(("namespace", "dtype"), CASES)
def test_fit_and_predict_match_numpy_bit_for_bit(name, namespace, dtype):
    convert = NAMESPACES[namespace]
    P, y = _data(3000, seed=1, dtype=dtype)
    reference = ESTIMATORS[name]().fit(P[:2000], y[:2000])
    on_device = ESTIMATORS[name]().fit(convert(P[:2000]), convert(y[:2000]))
    assert on_device.to_json() == reference.to_json()

    sets = on_device.predict_set(convert(P[2000:]))
    assert type(sets) is type(convert(P[:1]))
    assert str(sets.dtype).endswith("bool")
    np.testing.assert_array_equal(_host(sets), reference.predict_set(P[2000:]))
    np.testing.assert_array_equal(_host(on_device.predict(convert(P[2000:]))),
                                  reference.predict(P[2000:]))
    if hasattr(reference, "predict_occupied"):
        np.testing.assert_array_equal(_host(on_device.predict_occupied(convert(P[2000:]))),
                                      reference.predict_occupied(P[2000:]))


@pytest.mark.parametrize("score", ["kl", "occupied"])
def test_rows_exactly_at_the_gate_are_decided_like_numpy(score):
    """Rows whose geometric score equals the gate (calibration rows themselves, and their
    neighbours one float32 step away) sit inside the screening margin and are rescored on the
    host: the device decision cannot drift by a rounding difference."""
    P, y = _data(4000, seed=2)
    model = hcp.HierarchicalConformalClassifier(
        alpha=0.1, rare_classes=RARE, occupied_alpha=0.2, geometric_score=score).fit(P, y)
    gate = np.max(model.occupied_thresholds_[RARE])
    assert np.isfinite(gate)
    scores = model._label_free_scores(P)
    nearest = np.argsort(np.abs(scores - gate))[:50]
    border = P[nearest]
    nudged = np.nextafter(border, np.float32(1.0)).astype(np.float32)
    rows = np.concatenate([border, nudged])
    expected = model.predict_occupied(rows)
    assert expected.any() and not expected.all()
    np.testing.assert_array_equal(model.predict_occupied(_torch(rows)).numpy(), expected)
    np.testing.assert_array_equal(model.predict_set(_torch(rows)).numpy(),
                                  model.predict_set(rows))


def test_bfloat16_tensors_are_accepted_exactly():
    """bfloat16 is converted to float32 without rounding (k / 256 is exact in both)."""
    P, y = _data(2000, seed=3)
    rng = np.random.default_rng(3)
    counts = np.stack([rng.multinomial(256, row) for row in P.astype(np.float64)])
    as_float32 = (counts / 256).astype(np.float32)
    bf16 = torch.from_numpy(as_float32).to(torch.bfloat16)
    assert np.array_equal(bf16.float().numpy(), as_float32)
    model = hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(bf16[:1000], y[:1000])
    reference = hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(as_float32[:1000],
                                                                       y[:1000])
    assert model.to_json() == reference.to_json()
    np.testing.assert_array_equal(model.predict_set(bf16[1000:]).numpy(),
                                  reference.predict_set(as_float32[1000:]))
    # Rows rounded to bfloat16 are checked with bfloat16's tolerance, not float32's.
    rounded = torch.from_numpy(P).to(torch.bfloat16)
    assert tuple(model.predict_set(rounded).shape) == P.shape


def test_a_model_fitted_on_tensors_predicts_numpy_input_and_back():
    P, y = _data(2000, seed=4)
    model = hcp.HierarchicalConformalClassifier(alpha=0.1, rare_classes=RARE).fit(
        _torch(P[:1000]), _torch(y[:1000]))
    restored = hcp.load_json(model.to_json())
    np.testing.assert_array_equal(restored.predict_set(P[1000:]),
                                  model.predict_set(_torch(P[1000:])).numpy())
    assert isinstance(restored.predict_set(P[1000:]), np.ndarray)


@pytest.mark.parametrize("namespace", sorted(NAMESPACES))
def test_metrics_follow_the_input_namespace(namespace):
    convert = NAMESPACES[namespace]
    P, y = _data(3000, seed=5)
    model = hcp.HierarchicalConformalClassifier(alpha=0.1, rare_classes=RARE).fit(
        P[:1500], y[:1500])
    sets, occupied = model.predict_set(P[1500:]), model.predict_occupied(P[1500:])
    device_sets, labels = convert(sets), convert(y[1500:])
    assert metrics.coverage(device_sets, labels) == metrics.coverage(sets, y[1500:])
    assert metrics.average_set_size(device_sets) == metrics.average_set_size(sets)
    assert metrics.coverage_gap(device_sets, labels, 0.1) == metrics.coverage_gap(
        sets, y[1500:], 0.1)
    per_class = metrics.class_coverage(device_sets, labels)
    assert type(per_class) is type(device_sets)
    np.testing.assert_array_equal(_host(per_class), metrics.class_coverage(sets, y[1500:]))
    recall = metrics.occupied_recall(convert(occupied), labels, N_CLASSES)
    np.testing.assert_array_equal(_host(recall),
                                  metrics.occupied_recall(occupied, y[1500:], N_CLASSES))
    table = metrics.report(device_sets, labels, 0.1, occupied=convert(occupied))
    assert table.equals(metrics.report(sets, y[1500:], 0.1, occupied=occupied))


@pytest.mark.parametrize("namespace", sorted(NAMESPACES))
def test_bad_device_input_gives_the_numpy_message(namespace):
    convert = NAMESPACES[namespace]
    P, y = _data(500, seed=6, dtype=np.float64)
    model = hcp.SplitConformalClassifier(alpha=0.1).fit(P, y)
    for corrupt, message in [
        (lambda a: a.__setitem__((7, 2), np.nan), "non-finite value nan at row 7, column 2"),
        (lambda a: a.__setitem__((9, 1), -0.5), "negative probability -0.5 at row 9"),
        (lambda a: a.__setitem__((11, 0), a[11, 0] + 0.5), "row 11 sums to"),
    ]:
        bad = P.copy()
        corrupt(bad)
        with pytest.raises(ValueError, match=message):
            model.predict_set(convert(bad))
        with pytest.raises(ValueError, match=message):
            hcp.SplitConformalClassifier(alpha=0.1).fit(convert(bad), y)
    with pytest.raises(ValueError, match=r"y: value 9 at index 3 is outside 0..5"):
        labels = y.copy()
        labels[3] = 9
        hcp.SplitConformalClassifier(alpha=0.1).fit(convert(P), convert(labels))
    with pytest.raises(ValueError, match="has 5 classes, the estimator was fitted with 6"):
        model.predict_set(convert(P[:, :5]))


def test_empty_device_input():
    P, y = _data(500, seed=7)
    model = hcp.HierarchicalConformalClassifier(alpha=0.1, rare_classes=RARE).fit(P, y)
    sets = model.predict_set(_torch(P[:0]))
    assert tuple(sets.shape) == (0, N_CLASSES) and sets.dtype == torch.bool


@pytest.mark.parametrize("with_valid", [False, True])
def test_predict_scan_on_a_tensor_volume(with_valid):
    from hcp.occ import predict_scan
    from hcp.occ.sets import unpack_sets

    rng = np.random.default_rng(8)
    P, y = _data(6 * 5 * 4, seed=8)
    volume = np.ascontiguousarray(P.T.reshape(N_CLASSES, 6, 5, 4))
    valid = rng.random((6, 5, 4)) < 0.7 if with_valid else None
    model = hcp.HierarchicalConformalClassifier(alpha=0.2, rare_classes=RARE).fit(P, y)
    packed, occupied = predict_scan(model, volume, valid)
    device_valid = None if valid is None else torch.from_numpy(valid)
    packed_t, occupied_t = predict_scan(model, torch.from_numpy(volume), device_valid)
    assert isinstance(packed_t, torch.Tensor) and isinstance(occupied_t, torch.Tensor)
    np.testing.assert_array_equal(packed_t.numpy().astype(np.uint32), packed)
    np.testing.assert_array_equal(occupied_t.numpy(), occupied)
    # The packed bits are the sets of the rows, voxel by voxel.
    sets = unpack_sets(packed_t.numpy().astype(np.uint32).reshape(-1), N_CLASSES)
    expected = model.predict_set(P)
    if valid is not None:
        expected[~valid.reshape(-1)] = False
    np.testing.assert_array_equal(sets, expected)
    strict_packed, strict_occupied = predict_scan(model, _strict(volume),
                                                  None if valid is None else _strict(valid))
    np.testing.assert_array_equal(_host(strict_packed), packed)
    np.testing.assert_array_equal(_host(strict_occupied), occupied)


@pytest.mark.parametrize("namespace", sorted(NAMESPACES))
def test_grid_adapters_on_device_match_numpy(namespace):
    from hcp.occ import grid_to_rows, rows_to_grid

    convert = NAMESPACES[namespace]
    rng = np.random.default_rng(9)
    P, _ = _data(5 * 4 * 3, seed=9)
    volume = np.ascontiguousarray(P.T.reshape(N_CLASSES, 5, 4, 3))
    labels = rng.integers(0, N_CLASSES, size=(5, 4, 3)).astype(np.int64)
    labels[rng.random((5, 4, 3)) < 0.2] = 255
    valid = rng.random((5, 4, 3)) < 0.8
    expected = grid_to_rows(volume, labels, valid)
    got = grid_to_rows(convert(volume), convert(labels), convert(valid))
    for mine, theirs in zip(got, expected, strict=True):
        assert type(mine) is type(convert(volume))
        np.testing.assert_array_equal(_host(mine), theirs)
    back = rows_to_grid(got.rows, got.index, (5, 4, 3), fill=0.0)
    np.testing.assert_array_equal(_host(back),
                                  rows_to_grid(expected.rows, expected.index, (5, 4, 3), 0.0))
    sizes = rows_to_grid(got.labels, got.index, (5, 4, 3), fill=255)
    np.testing.assert_array_equal(_host(sizes),
                                  rows_to_grid(expected.labels, expected.index, (5, 4, 3), 255))
    bad = labels.copy()
    bad[1, 2, 0] = 7
    with pytest.raises(ValueError, match=r"value 7 at position \(1, 2, 0\) is outside 0..5"):
        grid_to_rows(convert(volume), convert(bad))
    with pytest.raises(ValueError, match="index: contains duplicate voxel indices"):
        rows_to_grid(got.labels, convert(np.zeros(got.labels.shape[0], dtype=np.int64)),
                     (5, 4, 3), fill=255)


@pytest.mark.parametrize("namespace", sorted(NAMESPACES))
def test_the_grid_contract_is_the_same_for_numpy_and_device_arrays(namespace):
    """One contract (hcp/occ/grid.py): indices unique in any order, float16/32/64 volumes,
    representable fills — the same answers and the same errors for every namespace."""
    from hcp.occ import grid_to_rows, rows_to_grid, softmax

    convert = NAMESPACES[namespace]
    rng = np.random.default_rng(13)
    values = rng.integers(0, 9, size=7).astype(np.uint8)
    index = rng.permutation(24)[:7].astype(np.int64)  # unique, not increasing
    expected = rows_to_grid(values, index, (2, 3, 4), fill=255)
    got = rows_to_grid(convert(values), convert(index), (2, 3, 4), fill=255)
    np.testing.assert_array_equal(_host(got), expected)
    assert expected[np.unravel_index(index, (2, 3, 4))].tolist() == values.tolist()
    wide = rng.random((7, 3)).astype(np.float32)
    np.testing.assert_array_equal(_host(rows_to_grid(convert(wide), convert(index), (2, 3, 4))),
                                  rows_to_grid(wide, index, (2, 3, 4)))
    twice = index.copy()
    twice[3] = twice[5]
    for source in (np, convert):
        array = (lambda a: a) if source is np else convert
        with pytest.raises(ValueError, match="index: contains duplicate voxel indices"):
            rows_to_grid(array(values), array(twice), (2, 3, 4), fill=255)
        with pytest.raises(ValueError, match="index: value 30 at position 1 is outside 0..23"):
            rows_to_grid(array(values[:2]), array(np.array([0, 30])), (2, 3, 4))
        with pytest.raises(ValueError, match="fill: 300"):
            rows_to_grid(array(values), array(index), (2, 3, 4), fill=300)
        with pytest.raises(TypeError, match="probs: dtype .*int64 is not float16, float32"):
            grid_to_rows(array(np.zeros((2, 1, 1, 1), dtype=np.int64)))
        with pytest.raises(TypeError, match="logits: dtype .*int32 is not float16, float32"):
            softmax(array(np.zeros((2, 3), dtype=np.int32)))
    logits = (rng.normal(size=(4, 6)) * 20).astype(np.float32)
    np.testing.assert_allclose(_host(softmax(convert(logits), axis=1)), softmax(logits, axis=1),
                               rtol=1e-6)


def test_bfloat16_volumes_are_tensors_only_and_exact():
    from hcp.occ import grid_to_rows

    volume = torch.rand(3, 2, 2, 2).to(torch.bfloat16)
    rows = grid_to_rows(volume)
    assert rows.rows.dtype == torch.bfloat16
    np.testing.assert_array_equal(
        rows.rows.float().numpy(),
        grid_to_rows(volume.float().numpy()).rows)


def test_predict_scan_on_device_beyond_32_classes():
    """33 classes pack into 64-bit masks like the numpy path; 64 classes are refused on a
    device (int64 holds 63 bits) instead of wrapping around."""
    from hcp.occ import predict_scan

    rng = np.random.default_rng(10)
    for n_classes in (33, 64):
        P = rng.dirichlet(np.ones(n_classes), size=60)
        y = rng.integers(0, n_classes, size=60)
        volume = np.ascontiguousarray(P.T.reshape(n_classes, 5, 4, 3))
        model = hcp.SplitConformalClassifier(alpha=0.3).fit(P, y)
        packed, _ = predict_scan(model, volume)
        if n_classes == 33:
            device_packed, _ = predict_scan(model, torch.from_numpy(volume))
            np.testing.assert_array_equal(device_packed.numpy().astype(packed.dtype), packed)
            strict_packed, _ = predict_scan(model, _strict(volume))
            np.testing.assert_array_equal(_host(strict_packed), packed)
        else:
            with pytest.raises(ValueError, match="at most 63"):
                predict_scan(model, torch.from_numpy(volume))


@pytest.mark.parametrize("namespace", sorted(NAMESPACES))
def test_score_functions_follow_the_input_namespace(namespace):
    from hcp import scores

    convert = NAMESPACES[namespace]
    P, y = _data(400, seed=11, dtype=np.float64)
    cases = [
        (scores.lac_scores, (), {}),
        (scores.lac_scores, (y,), {}),
        (scores.aps_scores, (y,), {"randomized": True, "random_state": 3}),
        (scores.raps_scores, (), {"penalty": 0.1, "k_reg": 2}),
        (scores.topk_scores, (y,), {}),
        (scores.occupied_scores, (), {"empty_class": 0}),
        (scores.kl_scores, (), {"epsilon": 0.01}),
    ]
    for function, args, kwargs in cases:
        expected = function(P, *args, **kwargs)
        got = function(convert(P), *(convert(a) for a in args), **kwargs)
        assert type(got) is type(convert(P))
        np.testing.assert_array_equal(_host(got), expected)


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_cpu_tensors_take_the_numpy_path_and_give_tensors(name, dtype, monkeypatch):
    from hcp import _base

    hcp.set_config(cpu_tensors="numpy")  # inside the fixture's context, which restores it

    def refuse(*args, **kwargs):
        raise AssertionError("a CPU tensor went through the device code")

    # the device code's entry point, in fit and in every prediction
    monkeypatch.setattr(_base, "device_probabilities", refuse)
    p, y = _data(3000, seed=21, dtype=dtype)
    reference = ESTIMATORS[name]().fit(p[:2000], y[:2000])
    model = ESTIMATORS[name]().fit(_torch(p[:2000]), torch.from_numpy(y[:2000]))
    assert model.to_json() == reference.to_json()
    tensor = _torch(p[2000:])
    sets = model.predict_set(tensor)
    assert isinstance(sets, torch.Tensor) and sets.dtype == torch.bool
    np.testing.assert_array_equal(sets.numpy(), reference.predict_set(p[2000:]))
    predicted = model.predict(tensor)
    assert isinstance(predicted, torch.Tensor)
    np.testing.assert_array_equal(predicted.numpy(), reference.predict(p[2000:]))
    if hasattr(model, "predict_occupied"):
        occupied = model.predict_occupied(tensor)
        assert isinstance(occupied, torch.Tensor)
        np.testing.assert_array_equal(occupied.numpy(), reference.predict_occupied(p[2000:]))
    # a tensor that needs its gradient, and a non-contiguous view, read the same way
    np.testing.assert_array_equal(
        model.predict_set(tensor.clone().requires_grad_(dtype != np.float16)).numpy(),
        sets.numpy())
    wide = torch.cat([tensor, tensor], dim=1)[:, :N_CLASSES]
    np.testing.assert_array_equal(model.predict_set(wide).numpy(), sets.numpy())


def test_cpu_tensors_on_the_numpy_path_are_refused_like_numpy():
    hcp.set_config(cpu_tensors="numpy")  # inside the fixture's context, which restores it
    p, y = _data(500, seed=22)
    model = hcp.ClassConditionalConformalClassifier(alpha=0.1).fit(p, y)
    bad = p.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError) as expected:
        model.predict_set(bad)
    with pytest.raises(ValueError) as got:
        model.predict_set(_torch(bad))
    assert str(got.value) == str(expected.value)
    with pytest.raises(ValueError, match="classes"):
        model.predict_set(_torch(p[:, :4]))


def test_meta_tensors_are_refused_with_a_clear_error():
    from hcp.occ import grid_to_rows
    from hcp.scores import lac_scores

    P, y = _data(40, 3)
    fitted = hcp.SplitConformalClassifier(alpha=0.2).fit(P, y)
    meta = torch.empty((10, N_CLASSES), device="meta")
    calls = [lambda: hcp.SplitConformalClassifier(alpha=0.2).fit(meta, torch.zeros(10)),
             lambda: fitted.predict_set(meta), lambda: fitted.predict(meta),
             lambda: lac_scores(meta), lambda: grid_to_rows(torch.empty((3, 2, 2, 2),
                                                                        device="meta"), None)]
    for call in calls:
        with pytest.raises(ValueError, match=r"tensor of shape \(.*\) on the 'meta' device "
                                             r"holds no values"):
            call()
    from hcp._validation import as_numpy

    with pytest.raises(ValueError, match=r"^X: a tensor on the 'meta' device holds no values"):
        as_numpy(meta, "X")


class _TensorEstimator:
    """A classifier whose predict_proba returns CPU tensors, with string classes."""

    classes_ = np.array(["empty", "car", "road", "pole", "person", "bicyclist"])

    def __init__(self, probabilities):
        self.probabilities = probabilities

    def predict_proba(self, X):
        return torch.from_numpy(self.probabilities[np.asarray(X)[:, 0].astype(int)])


@pytest.mark.parametrize("on_host", [True, False])
def test_an_estimator_returning_cpu_tensors_with_string_classes_predicts(on_host):
    hcp.set_config(cpu_tensors="numpy" if on_host else "torch")  # the fixture restores it
    P, y = _data(120, 3)
    estimator = _TensorEstimator(P)
    index = np.arange(120)[:, None]
    model = hcp.SplitConformalClassifier(estimator, alpha=0.2).fit(index[:60],
                                                                   estimator.classes_[y[:60]])
    reference = hcp.SplitConformalClassifier(alpha=0.2).fit(P[:60], y[:60])
    predicted = model.predict(index[60:])
    assert isinstance(predicted, np.ndarray)  # no tensor holds strings
    np.testing.assert_array_equal(predicted, estimator.classes_[np.argmax(P[60:], axis=1)])
    np.testing.assert_array_equal(np.asarray(model.predict_set(index[60:])),
                                  reference.predict_set(P[60:]))
