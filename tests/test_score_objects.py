"""Score objects (hcp/score_objects.py): by name and by object the same models, custom scores,
persistence by name."""

import numpy as np
import pytest
from rowdata import make_rows

import hcp
from hcp import ClassConditionalConformalClassifier, SplitConformalClassifier
from hcp.occ.risk import GateMiss, OccupiedMiss
from hcp.score_objects import (
    APS,
    KL,
    LABEL_SCORE_TYPES,
    LAC,
    RAPS,
    ClassScore,
    GeometricScore,
    LabelScore,
    Occupied,
    TopK,
    geometric_score,
    label_score,
)
from hcp.scores import (
    GEOMETRIC_SCORE_NAMES,
    LABEL_SCORES,
    aps_scores,
    kl_scores,
    lac_scores,
    occupied_scores,
    raps_scores,
    topk_scores,
)

ESTIMATORS = [SplitConformalClassifier, ClassConditionalConformalClassifier]
BY_NAME = [("lac", None, LAC()), ("aps", None, APS()),
           ("aps", {"randomized": True, "random_state": 4}, APS(randomized=True, random_state=4)),
           ("raps", {"penalty": 0.05, "k_reg": 2}, RAPS(penalty=0.05, k_reg=2)),
           ("topk", None, TopK())]


def test_the_tables_name_the_same_scores():
    assert list(LABEL_SCORE_TYPES) == list(LABEL_SCORES)
    assert tuple(geometric_score(name).name for name in GEOMETRIC_SCORE_NAMES) == (
        GEOMETRIC_SCORE_NAMES)


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
def test_label_score_methods_equal_the_score_functions(dtype):
    p, y = make_rows(400, 5, seed=3, dtype=dtype)
    functions = {"lac": lac_scores, "aps": aps_scores, "raps": raps_scores, "topk": topk_scores}
    for name, params, obj in BY_NAME:
        function = functions[name]
        extra = params or {}
        np.testing.assert_array_equal(obj.all_label_scores(p), function(p, **extra))
        np.testing.assert_array_equal(obj.true_label_scores(p, y), function(p, y, **extra))
        assert label_score(name, params) == obj


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_name_and_its_object_give_identical_models(cls, dtype):
    p, y = make_rows(1200, 5, seed=11, dtype=dtype)
    for name, params, obj in BY_NAME:
        by_name = cls(alpha=0.1, score=name, score_params=params).fit(p[:600], y[:600])
        by_object = cls(alpha=0.1, score=obj).fit(p[:600], y[:600])
        np.testing.assert_array_equal(by_object.predict_set(p[600:]),
                                      by_name.predict_set(p[600:]))
        fitted = "threshold_" if cls is SplitConformalClassifier else "thresholds_"
        np.testing.assert_array_equal(getattr(by_object, fitted), getattr(by_name, fitted))
        # saved by name: the two files are the same text
        assert by_object.to_json() == by_name.to_json()


def test_a_loaded_object_model_has_the_name_and_the_same_sets():
    p, y = make_rows(800, 4, seed=5)
    model = SplitConformalClassifier(alpha=0.2, score=RAPS(penalty=0.1)).fit(p[:400], y[:400])
    loaded = hcp.load_json(model.to_json())
    assert loaded.score == "raps" and loaded.score_params == {"penalty": 0.1}
    np.testing.assert_array_equal(loaded.predict_set(p[400:]), model.predict_set(p[400:]))


class Squared(LabelScore):
    """A custom score: ``1 - p_y^3`` (the same order as LAC, so the same sets)."""

    def all_label_scores(self, probabilities):
        return 1.0 - np.asarray(probabilities, dtype=np.float64) ** 3


def _squared_reference(p_cal, y_cal, p_test, alpha):
    scores = sorted(1.0 - float(p_cal[i, y_cal[i]]) ** 3 for i in range(len(y_cal)))
    k = int(np.ceil((len(scores) + 1) * (1 - alpha)))
    q = np.inf if k > len(scores) else scores[k - 1]
    return (1.0 - p_test.astype(np.float64) ** 3) <= q, q


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_custom_score_object_calibrates_and_refuses_to_be_saved(cls):
    p, y = make_rows(1000, 4, seed=8)
    model = cls(alpha=0.1, score=Squared()).fit(p[:500], y[:500])
    sets = model.predict_set(p[500:])
    if cls is SplitConformalClassifier:
        want, q = _squared_reference(p[:500], y[:500], p[500:], 0.1)
        assert model.threshold_ == q
        np.testing.assert_array_equal(sets, want)
    else:
        for c in range(4):
            rows = y[:500] == c
            want, q = _squared_reference(p[:500][rows], y[:500][rows], p[500:], 0.1)
            assert model.thresholds_[c] == q
            np.testing.assert_array_equal(sets[:, c], want[:, c])
    with pytest.raises(ValueError, match="custom score object, which a JSON file cannot hold"):
        model.to_json()


def test_score_params_with_an_object_and_unknown_names_are_refused():
    p, y = make_rows(100, 3, seed=1)
    with pytest.raises(ValueError, match="score_params: must be None when score is an object"):
        SplitConformalClassifier(score=APS(), score_params={"randomized": True}).fit(p, y)
    with pytest.raises(ValueError, match="unknown score 'median'"):
        SplitConformalClassifier(score="median").fit(p, y)
    with pytest.raises(ValueError, match="not accepted by score 'topk'"):
        TopK(penalty=0.1)
    with pytest.raises(TypeError, match="random_state"):
        APS(random_state=1.5)


def test_a_subclass_with_a_taken_name_is_custom_for_saving():
    class Lac2(LAC):
        pass

    p, y = make_rows(200, 3, seed=2)
    model = SplitConformalClassifier(score=Lac2()).fit(p, y)
    with pytest.raises(ValueError, match="custom score object"):
        model.to_json()


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
def test_geometric_score_objects_equal_the_functions(dtype):
    p, y = make_rows(300, 5, seed=9, dtype=dtype)
    np.testing.assert_array_equal(KL().scores(p, empty_class=[0, 4], epsilon=0.01),
                                  kl_scores(p, [0, 4], 0.01))
    np.testing.assert_array_equal(Occupied().scores(p, y, empty_class=1),
                                  occupied_scores(p, 1))
    np.testing.assert_array_equal(ClassScore().scores(p, y), lac_scores(p, y))
    with pytest.raises(ValueError, match="needs each row's rare class"):
        ClassScore().scores(p)
    assert [geometric_score(n) for n in ("kl", "lac", "occupied")] == [KL(), ClassScore(),
                                                                     Occupied()]
    with pytest.raises(ValueError, match="unknown score 'entropy'"):
        geometric_score("entropy")


def test_the_gate_losses_take_a_name_or_an_object():
    rng = np.random.default_rng(6)
    probs = rng.dirichlet(np.ones(4), size=(6, 5, 2)).transpose(3, 0, 1, 2)
    labels = rng.choice(4, size=(6, 5, 2), p=[0.4, 0.2, 0.2, 0.2])
    for name, obj in (("kl", KL()), ("lac", ClassScore()), ("occupied", Occupied())):
        np.testing.assert_array_equal(GateMiss(2, obj).voxel_scores(probs, labels),
                                      GateMiss(2, name).voxel_scores(probs, labels))
        np.testing.assert_array_equal(
            OccupiedMiss(obj, rare_classes=[2, 3]).voxel_scores(probs, labels),
            OccupiedMiss(name, rare_classes=[2, 3]).voxel_scores(probs, labels))


def test_the_occupied_miss_of_the_class_gate_is_one_minus_the_largest_rare_probability():
    rng = np.random.default_rng(12)
    probs = rng.dirichlet(np.ones(5), size=(4, 4, 3)).transpose(3, 0, 1, 2).astype(np.float32)
    labels = rng.choice(5, size=(4, 4, 3))
    got = OccupiedMiss("lac", rare_classes=[1, 3]).voxel_scores(probs, labels)
    rows = probs.reshape(5, -1).T[labels.reshape(-1) != 0].astype(np.float64)
    np.testing.assert_array_equal(got, 1.0 - np.maximum(rows[:, 1], rows[:, 3]))


def test_a_custom_geometric_score_is_a_gate_score():
    class Entropy(GeometricScore):
        def scores(self, probabilities, labels=None, *, empty_class=0, epsilon=1e-3):
            p = np.asarray(probabilities, dtype=np.float64)
            return np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0), axis=1)

    rng = np.random.default_rng(2)
    probs = rng.dirichlet(np.ones(3), size=(3, 3, 1)).transpose(3, 0, 1, 2)
    labels = np.full((3, 3, 1), 1)
    rows = probs.reshape(3, -1).T.astype(np.float64)
    np.testing.assert_allclose(GateMiss(1, Entropy()).voxel_scores(probs, labels),
                               np.sum(rows * np.log(rows), axis=1))
    assert repr(Entropy()) == "Entropy()"


HCP_GATES = [("kl", KL()), ("lac", ClassScore()), ("occupied", Occupied())]


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.float16])
@pytest.mark.parametrize("name, obj", HCP_GATES)
def test_hcp_takes_a_geometric_name_or_its_object_with_identical_models(name, obj, dtype):
    from hcp import HierarchicalConformalClassifier

    p, y = make_rows(3000, 5, seed=21, dtype=dtype)
    make = lambda score: HierarchicalConformalClassifier(  # noqa: E731
        alpha=0.15, rare_classes=[3, 4], occupied_alpha=0.1, geometric_score=score)
    by_name, by_object = make(name).fit(p[:2000], y[:2000]), make(obj).fit(p[:2000], y[:2000])
    assert by_object.to_json() == by_name.to_json()
    np.testing.assert_array_equal(by_object.predict_set(p[2000:]), by_name.predict_set(p[2000:]))
    np.testing.assert_array_equal(by_object.predict_occupied(p[2000:]),
                                  by_name.predict_occupied(p[2000:]))


class MaxProbability(GeometricScore):
    """A custom label-free gate: ``1 - max non-background probability``."""

    def scores(self, probabilities, labels=None, *, empty_class=0, epsilon=1e-3):
        p = np.asarray(probabilities, dtype=np.float64)
        keep = np.ones(p.shape[1], dtype=bool)
        keep[np.atleast_1d(empty_class)] = False
        return 1.0 - p[:, keep].max(axis=1)


class RareClassSquared(GeometricScore):
    """A custom per-class gate without floors: ``1 - p_y^2``."""

    per_class = True

    def scores(self, probabilities, labels=None, *, empty_class=0, epsilon=1e-3):
        p = np.asarray(probabilities, dtype=np.float64)
        return 1.0 - p[np.arange(p.shape[0]), labels] ** 2


@pytest.mark.parametrize("gate", [MaxProbability(), RareClassSquared()])
def test_a_custom_geometric_score_gates_hcp_exactly_and_is_not_saved(gate):
    from hcp import HierarchicalConformalClassifier

    p, y = make_rows(3000, 5, seed=22)
    model = HierarchicalConformalClassifier(alpha=0.15, rare_classes=[3, 4], occupied_alpha=0.1,
                                            geometric_score=gate).fit(p[:2000], y[:2000])
    test = p[2000:]
    background = [0]
    if gate.per_class:  # some rare class passes its own threshold
        want = np.zeros(test.shape[0], dtype=bool)
        for r in (3, 4):
            want |= gate.scores(test, np.full(test.shape[0], r)) <= model.occupied_thresholds_[r]
    else:
        want = gate.scores(test, empty_class=background) <= np.nanmax(model.occupied_thresholds_)
    np.testing.assert_array_equal(model.predict_occupied(test), want)
    for r in (3, 4):  # each rare class's threshold: the conformal quantile of its own rows
        rows = y[:2000] == r
        scores = np.sort(gate.scores(p[:2000][rows], np.full(int(rows.sum()), r),
                                     empty_class=background))
        k = int(np.ceil((rows.sum() + 1) * 0.9))
        assert model.occupied_thresholds_[r] == (scores[k - 1] if k <= rows.sum() else np.inf)
    with pytest.raises(ValueError, match="geometric_score: .* custom score object"):
        model.to_json()


@pytest.mark.parametrize("gate", [MaxProbability(), RareClassSquared(), KL()])
def test_score_objects_on_device_arrays_give_the_numpy_sets(gate):
    torch = pytest.importorskip("torch")
    from hcp import HierarchicalConformalClassifier

    p, y = make_rows(2000, 5, seed=23)
    model = HierarchicalConformalClassifier(alpha=0.15, rare_classes=[3, 4], occupied_alpha=0.1,
                                            geometric_score=gate).fit(p[:1000], y[:1000])
    with hcp.config_context(cpu_tensors="torch"):  # the device code on CPU tensors
        on_device = HierarchicalConformalClassifier(
            alpha=0.15, rare_classes=[3, 4], occupied_alpha=0.1, geometric_score=gate).fit(
            torch.from_numpy(p[:1000]), torch.from_numpy(y[:1000]))
        sets = on_device.predict_set(torch.from_numpy(p[1000:]))
        occupied = on_device.predict_occupied(torch.from_numpy(p[1000:]))
    np.testing.assert_array_equal(on_device.occupied_thresholds_, model.occupied_thresholds_)
    np.testing.assert_array_equal(sets.numpy(), model.predict_set(p[1000:]))
    np.testing.assert_array_equal(occupied.numpy(), model.predict_occupied(p[1000:]))
    scp = SplitConformalClassifier(alpha=0.1, score=Squared()).fit(p[:1000], y[:1000])
    with hcp.config_context(cpu_tensors="torch"):
        device_scp = SplitConformalClassifier(alpha=0.1, score=Squared()).fit(
            torch.from_numpy(p[:1000]), torch.from_numpy(y[:1000]))
        device_sets = device_scp.predict_set(torch.from_numpy(p[1000:]))
    assert device_scp.threshold_ == scp.threshold_
    np.testing.assert_array_equal(device_sets.numpy(), scp.predict_set(p[1000:]))
