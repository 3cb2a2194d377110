import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rowdata import make_rows
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.linear_model import LogisticRegression

from hcp import ClassConditionalConformalClassifier, SplitConformalClassifier
from hcp.scores import LABEL_SCORES


def reference_sets(p_cal, y_cal, p_test, alpha, score="lac"):
    """Slow SCP: Python loops, float64 values of the inputs."""
    p_cal = p_cal.astype(np.float64)
    p_test = p_test.astype(np.float64)
    score_fn = LABEL_SCORES[score]
    cal = [float(score_fn(p_cal[i : i + 1], [y_cal[i]])[0]) for i in range(len(y_cal))]
    k = math.ceil((len(cal) + 1) * (1 - alpha) - 1e-9)
    q = math.inf if k > len(cal) else sorted(cal)[k - 1]
    sets = np.zeros(p_test.shape, dtype=bool)
    for i in range(p_test.shape[0]):
        row_scores = score_fn(p_test[i : i + 1])[0]
        for c in range(p_test.shape[1]):
            sets[i, c] = row_scores[c] <= q
    return sets, q


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
@pytest.mark.parametrize("score", ["lac", "aps", "raps", "topk"])
def test_sets_equal_slow_reference(dtype, score):
    p, y = make_rows(600, 5, seed=7, dtype=dtype)
    model = SplitConformalClassifier(alpha=0.1, score=score).fit(p[:300], y[:300])
    want, q = reference_sets(p[:300], y[:300], p[300:], 0.1, score)
    assert model.threshold_ == q
    np.testing.assert_array_equal(model.predict_set(p[300:]), want)


def test_float32_input_gives_sets_of_its_float64_values():
    p, y = make_rows(2000, 20, seed=2, dtype=np.float32)
    a = SplitConformalClassifier(alpha=0.1).fit(p[:1000], y[:1000]).predict_set(p[1000:])
    b = SplitConformalClassifier(alpha=0.1).fit(p[:1000].astype(np.float64), y[:1000])
    np.testing.assert_array_equal(a, b.predict_set(p[1000:].astype(np.float64)))


def test_threshold_is_exact_order_statistic():
    p, y = make_rows(99, 3, seed=0)
    model = SplitConformalClassifier(alpha=0.1).fit(p, y)
    scores = np.sort(1 - p[np.arange(99), y])
    assert model.threshold_ == scores[89]  # k = ceil(100 * 0.9) = 90


def test_too_few_rows_keep_every_label():
    p, y = make_rows(5, 3, seed=0)
    model = SplitConformalClassifier(alpha=0.1).fit(p, y)
    assert model.threshold_ == math.inf
    assert model.predict_set(p).all()


@given(st.integers(0, 1000), st.sampled_from(["lac", "aps", "topk"]))
@settings(max_examples=25, deadline=None)
def test_sets_shrink_as_alpha_grows(seed, score):
    p, y = make_rows(200, 4, seed=seed)
    previous = None
    for alpha in (0.05, 0.1, 0.2, 0.4):
        sets = SplitConformalClassifier(alpha=alpha, score=score).fit(p[:100], y[:100])
        sets = sets.predict_set(p[100:])
        if previous is not None:
            assert not (sets & ~previous).any()
        previous = sets


@given(st.integers(0, 1000))
@settings(max_examples=25, deadline=None)
def test_calibration_is_row_permutation_invariant(seed):
    p, y = make_rows(300, 4, seed=seed)
    order = np.random.default_rng(seed).permutation(300)
    for cls in (SplitConformalClassifier, ClassConditionalConformalClassifier):
        a = cls(alpha=0.1).fit(p, y)
        b = cls(alpha=0.1).fit(p[order], y[order])
        np.testing.assert_array_equal(a.predict_set(p), b.predict_set(p))


def test_sklearn_conventions():
    model = SplitConformalClassifier(alpha=0.2, score="aps", score_params={"randomized": False})
    assert model.get_params()["alpha"] == 0.2
    twin = clone(model)
    assert twin.get_params() == model.get_params() and twin is not model
    with pytest.raises(NotFittedError):
        model.predict_set(np.array([[0.5, 0.5]]))
    assert not hasattr(clone(model.fit(*make_rows(50, 2, seed=0))), "threshold_")


def test_wraps_a_fitted_classifier():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(900, 3))
    y = np.where(X[:, 0] + 0.5 * rng.normal(size=900) > 0, "yes", "no")
    base = LogisticRegression().fit(X[:300], y[:300])
    model = SplitConformalClassifier(estimator=base, alpha=0.1).fit(X[300:600], y[300:600])
    want = SplitConformalClassifier(alpha=0.1).fit(
        base.predict_proba(X[300:600]), (y[300:600] == "yes").astype(int)
    )
    np.testing.assert_array_equal(
        model.predict_set(X[600:]), want.predict_set(base.predict_proba(X[600:]))
    )
    assert set(model.predict(X[600:])) <= {"yes", "no"}
    with pytest.raises(ValueError, match="not among estimator.classes_"):
        model.fit(X[:3], ["yes", "no", "maybe"])


def test_json_round_trip_is_bit_exact():
    p, y = make_rows(500, 6, seed=4, dtype=np.float32)
    for model in (
        SplitConformalClassifier(alpha=0.1, score="raps", score_params={"penalty": 0.05}),
        ClassConditionalConformalClassifier(alpha=np.linspace(0.05, 0.3, 6)),
    ):
        model.fit(p[:250], y[:250])
        loaded = type(model).from_json(model.to_json())
        np.testing.assert_array_equal(loaded.predict_set(p[250:]), model.predict_set(p[250:]))
        for key, value in model.get_params().items():
            np.testing.assert_array_equal(loaded.get_params()[key], value)


def test_json_keeps_infinite_thresholds_and_rejects_garbage():
    p, y = make_rows(5, 3, seed=0)
    model = SplitConformalClassifier(alpha=0.1).fit(p, y)
    assert SplitConformalClassifier.from_json(model.to_json()).threshold_ == math.inf
    with pytest.raises(ValueError, match="not valid JSON"):
        SplitConformalClassifier.from_json("{")
    with pytest.raises(ValueError, match="not a SplitConformalClassifier"):
        SplitConformalClassifier.from_json(
            ClassConditionalConformalClassifier().fit(p, y).to_json()
        )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"alpha": 0.0}, "alpha: must lie strictly between 0 and 1"),
        ({"alpha": 1.0}, "alpha: must lie strictly between 0 and 1"),
        ({"score": "nope"}, "score: unknown score"),
        ({"score": "lac", "score_params": {"penalty": 1}}, "score_params"),
    ],
)
def test_bad_parameters(kwargs, message):
    p, y = make_rows(20, 3, seed=0)
    with pytest.raises(ValueError, match=message):
        SplitConformalClassifier(**kwargs).fit(p, y)


def test_predict_checks_class_count():
    p, y = make_rows(20, 3, seed=0)
    model = SplitConformalClassifier().fit(p, y)
    with pytest.raises(ValueError, match="has 2 classes"):
        model.predict_set(np.array([[0.5, 0.5]]))


def test_each_method_calls_predict_proba_once():
    class Counting:
        classes_ = np.array(["no", "yes"])

        def __init__(self):
            self.calls = 0

        def predict_proba(self, X):
            self.calls += 1
            X = np.asarray(X, dtype=float)
            return np.column_stack([1 - X[:, 0], X[:, 0]])

    rng = np.random.default_rng(5)
    X = rng.uniform(size=(200, 1))
    y = np.where(rng.uniform(size=200) < X[:, 0], "yes", "no")
    base = Counting()
    model = SplitConformalClassifier(base, alpha=0.2).fit(X, y)
    for method in (model.predict_set, model.predict):
        before = base.calls
        method(X)
        assert base.calls == before + 1
    assert base.calls == 3  # fit, predict_set, predict
