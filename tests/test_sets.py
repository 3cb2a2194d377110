import numpy as np
import pytest
from guards import no_hang
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.tree import DecisionTreeClassifier

from hcp import (
    ClassConditionalConformalClassifier,
    HierarchicalConformalClassifier,
    SplitConformalClassifier,
)
from hcp._sets import lac_floors, lac_probability_floor


def every_float16_ascending():
    values = np.arange(1 << 16, dtype=np.uint16).view(np.float16)
    return np.sort(values[~np.isnan(values)].astype(np.float64))


FLOAT16 = every_float16_ascending()


def slow_floor(threshold):
    """The smallest float16 value passing ``1 - v <= t``, found by trying every value."""
    passing = FLOAT16[1.0 - FLOAT16 <= threshold]
    return passing[0] if passing.size else np.inf


def special_thresholds():
    tiny = np.finfo(np.float64).smallest_subnormal
    return [1.0, np.nextafter(1.0, 0), np.nextafter(1.0, 2), 1 - 1e-17, 1 + 1e-17, 0.0, -0.0,
            tiny, -tiny, 1e-300, 0.5, 2.0, 65505.0, 1e300, -1e300, np.inf, -np.inf]


def test_float16_floors_equal_exhaustive_search():
    rng = np.random.default_rng(0)
    # The critical thresholds 1 - v of every float16 v, their float64 neighbours, and specials.
    critical = 1.0 - rng.choice(FLOAT16[np.isfinite(FLOAT16)], 1500, replace=False)
    thresholds = np.concatenate([critical, np.nextafter(critical, -np.inf),
                                 np.nextafter(critical, np.inf), special_thresholds()])
    got = lac_floors(thresholds, np.float16)
    assert got.dtype == np.float16
    want = np.array([slow_floor(t) for t in thresholds])
    np.testing.assert_array_equal(got.astype(np.float64), want)


def is_floor(value, threshold):
    """``value`` passes and its predecessor in its dtype does not (or there is none)."""
    def passes(v):
        return 1.0 - np.float64(v) <= threshold

    if value == np.inf and not passes(value):
        return True  # nothing passes
    with np.errstate(over="ignore"):
        below = np.nextafter(value, value.dtype.type(-np.inf))
    return passes(value) and (value == -np.inf or not passes(below))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@given(st.lists(st.floats(allow_nan=False) | st.sampled_from(special_thresholds()),
                min_size=1, max_size=40))
@settings(max_examples=40, deadline=None)
def test_float32_and_float64_floors_are_the_first_passing_value(dtype, thresholds):
    floors = lac_floors(thresholds, dtype)
    assert floors.dtype == dtype
    for floor, threshold in zip(floors, thresholds, strict=True):
        assert is_floor(floor, threshold), (floor, threshold)
    assert lac_probability_floor(thresholds[0], np.dtype(dtype)) == floors[0]


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_threshold_of_one_keeps_every_non_negative_probability(dtype):
    with no_hang():
        floor = lac_probability_floor(1.0, np.dtype(dtype))
    assert floor <= 0  # every probability, 0 included, passes 1 - p <= 1
    assert is_floor(floor, 1.0)


def test_nan_threshold_is_refused():
    with pytest.raises(ValueError, match="thresholds: NaN at index 1"):
        lac_floors([0.5, np.nan], np.float32)


def tree_and_data(seed=0, n=600, k=4):
    """A decision tree's 0/1 probabilities: calibration rows whose true-class p is 0 give
    LAC scores of exactly 1.0."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    y = rng.integers(0, k, size=n)  # labels unrelated to X: the tree is often wrong
    tree = DecisionTreeClassifier(random_state=seed).fit(X[: n // 2], y[: n // 2])
    return tree, X[n // 2 :], y[n // 2 :]


def tiny_probability_rows(dtype, n=400, k=4, seed=0):
    """Rows whose true-class probability is below 1e-16 for many rows (1 - p rounds to 1)."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, k, size=n)
    p = np.full((n, k), 1e-20)
    p[np.arange(n), rng.integers(0, k, size=n)] = 1.0
    p /= p.sum(axis=1, keepdims=True)
    return p.astype(dtype), y


def expected_sets(model, p, X=None):
    """The sets by their definition, from float64 scores (HCP: the gate, then the classes)."""
    score = 1.0 - p.astype(np.float64)
    if isinstance(model, SplitConformalClassifier):
        return score <= model.threshold_
    if isinstance(model, ClassConditionalConformalClassifier):
        return score <= model.thresholds_
    rare = model.rare_classes_
    if model.geometric_score == "lac":
        occupied = (score[:, rare] <= model.occupied_thresholds_[rare]).any(axis=1)
    else:
        occupied = model._label_free_scores(p) <= np.max(model.occupied_thresholds_[rare])
    np.testing.assert_array_equal(model.predict_occupied(p if X is None else X), occupied)
    background = model.background_
    sets = np.where(occupied[:, None], (score <= model.semantic_thresholds_) & ~background,
                    background[None, :])
    return sets


ESTIMATORS = [
    lambda est: SplitConformalClassifier(est, alpha=0.1),
    lambda est: ClassConditionalConformalClassifier(est, alpha=0.1),
    lambda est: HierarchicalConformalClassifier(est, alpha=0.1, rare_classes=[3],
                                                geometric_score="lac"),
    lambda est: HierarchicalConformalClassifier(est, alpha=0.1, rare_classes=[3],
                                                geometric_score="kl"),
]


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("make_model", ESTIMATORS)
def test_decision_tree_probabilities_give_sets_promptly(make_model):
    tree, X, y = tree_and_data()
    with no_hang():
        model = make_model(tree).fit(X[:200], y[:200])
        sets = model.predict_set(X[200:])
    p = tree.predict_proba(X[200:])
    assert set(np.unique(p).tolist()) == {0.0, 1.0}
    # The case of the hang: a threshold of exactly 1.0, which keeps every label (1 - p <= 1).
    if isinstance(model, SplitConformalClassifier):
        assert model.threshold_ == 1.0
    elif isinstance(model, ClassConditionalConformalClassifier):
        assert (model.thresholds_ == 1.0).all()
    else:  # the lac gate, or the semantic level behind the kl gate
        assert model.occupied_thresholds_[3] == 1.0 or (model.semantic_thresholds_ == 1.0).any()
    want = expected_sets(model, p, X[200:])
    np.testing.assert_array_equal(sets, want)


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
@pytest.mark.parametrize("make_model", ESTIMATORS)
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_probabilities_below_1e_16_give_the_float64_sets_promptly(make_model, dtype):
    p, y = tiny_probability_rows(dtype)
    with no_hang():
        model = make_model(None).fit(p[:200], y[:200])
        sets = model.predict_set(p[200:])
    np.testing.assert_array_equal(sets, expected_sets(model, p[200:]))


def adversarial_block(dtype, floors, rows=300, seed=0):
    """Rows of the floors themselves, their neighbours, zeros, subnormals, ones and noise."""
    rng = np.random.default_rng(seed)
    kind = np.dtype(dtype).type
    k = floors.shape[0]
    finite = np.where(np.isfinite(floors), floors, kind(0.5)).astype(dtype)
    pool = np.concatenate([
        finite, np.nextafter(finite, kind(np.inf)), np.nextafter(finite, kind(-np.inf)),
        np.array([0.0, -0.0, 1.0, np.finfo(dtype).smallest_subnormal], dtype=dtype),
        rng.random(40).astype(dtype),
    ])
    block = rng.choice(pool, size=(rows, k)).astype(dtype)
    block[:5] = finite  # every entry exactly on its floor
    return block


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("layout", ["C", "F", "view"])
def test_floor_comparison_equals_broadcast_comparison(dtype, layout):
    from hcp._sets import FloorComparison

    thresholds = np.array([0.25, 1.0, np.inf, -np.inf, 0.5, 1e-3, 0.0, 0.9, 2.0, 0.125])
    floors = lac_floors(thresholds, dtype)
    block = adversarial_block(dtype, floors)
    if layout == "F":
        block = np.asfortranarray(block)
    elif layout == "view":
        wide = np.zeros((block.shape[0], 2 * block.shape[1]), dtype=dtype)
        wide[:, ::2] = block
        block = wide[:, ::2]
    compare = FloorComparison(floors, block_rows=64)  # blocks longer than the tile, too
    want = block >= floors[None, :]
    np.testing.assert_array_equal(compare(block), want)
    out = np.ones((block.shape[0] + 4, block.shape[1]), dtype=bool)
    assert compare(block, out[2:-2]) is not None
    np.testing.assert_array_equal(out[2:-2], want)
    assert out[:2].all() and out[-2:].all()  # nothing written outside ``out``
    np.testing.assert_array_equal(compare(block[:0]), want[:0])


@pytest.mark.parametrize("contiguous", [True, False])
def test_row_fill_sets_every_row_to_the_pattern(contiguous):
    from hcp._sets import RowFill

    pattern = np.array([True, False, False, True, False])
    fill = RowFill(pattern, block_rows=3)
    out = np.zeros((7, 10), dtype=bool)
    target = out[:, :5] if not contiguous else np.zeros((7, 5), dtype=bool)
    fill(target)
    np.testing.assert_array_equal(target, np.tile(pattern, (7, 1)))
    if not contiguous:
        assert not out[:, 5:].any()
