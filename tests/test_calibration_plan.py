"""The calibration plan (hcp.calibration.CalibrationPlan): fit, fit_streaming and fit_stream
run it and give identical models; a runner of one's own gives them too."""

from __future__ import annotations

import numpy as np
import pytest

import hcp
from hcp.calibration import CalibrationPlan, group_counts
from hcp.occ import fit_stream
from hcp.quantile import kth_smallest_by_group
from hcp.streaming import fit_streaming

K = 5


def _rows(n: int, seed: int):
    rng = np.random.default_rng(seed)
    y = rng.choice(K, size=n, p=[0.6, 0.2, 0.1, 0.06, 0.04])
    P = rng.dirichlet(np.ones(K), size=n) * 0.5
    P[np.arange(n), y] += 0.5
    return P.astype(np.float32), y


MODELS = {
    "scp": lambda: hcp.SplitConformalClassifier(alpha=0.1),
    "scp-aps": lambda: hcp.SplitConformalClassifier(alpha=0.1, score="aps"),
    "cccp": lambda: hcp.ClassConditionalConformalClassifier(alpha=0.1),
    "hcp": lambda: hcp.HierarchicalConformalClassifier(alpha=0.1, rare_classes=[3, 4],
                                                       occupied_alpha=0.1),
}


def _own_runner(model, P, y, group_values=None):
    """The simplest runner: every stage on all rows at once, one exact selection each."""
    plan = model.calibration_plan(K, group_values)
    plan.set_rows(P.shape[0])
    for stage in plan:
        scores, groups, tally = stage.score_rows(P, y)
        counts = group_counts(groups, scores.shape[0], stage.n_groups)
        ranks = stage.ranks(counts, tally)
        plan.record(stage, kth_smallest_by_group(scores, groups, ranks, stage.n_groups),
                    counts, tally)
    return plan.done()


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_runner_of_the_plan_fits_the_same_model(name):
    P, y = _rows(4000, 3)
    reference = MODELS[name]().fit(P, y).to_json()
    assert _own_runner(MODELS[name](), P, y).to_json() == reference
    chunks = [(P[i:i + 1000], y[i:i + 1000]) for i in range(0, 4000, 1000)]
    assert fit_streaming(MODELS[name](), chunks, max_candidates=300).to_json() == reference
    scans = [(np.ascontiguousarray(P[i:i + 1000].T.reshape(K, 10, 10, 10)),
              y[i:i + 1000].reshape(10, 10, 10)) for i in range(0, 4000, 1000)]
    assert fit_stream(MODELS[name](), scans).to_json() == reference


@pytest.mark.parametrize("name", ["scp", "cccp"])
def test_the_plan_with_groups_fits_the_model_of_fit_with_groups(name):
    P, y = _rows(3000, 4)
    g = np.random.default_rng(5).integers(0, 3, size=3000) * 10
    reference = MODELS[name]().fit(P, y, groups=g)
    values, positions = np.unique(g, return_inverse=True)
    codes = y + K * positions
    own = _own_runner(MODELS[name](), P, codes, values)
    assert own.to_json() == reference.to_json()
    np.testing.assert_array_equal(own.predict_set(P[:50], groups=g[:50]),
                                  reference.predict_set(P[:50], groups=g[:50]))


@pytest.mark.parametrize("name", ["scp", "scp-aps", "cccp"])
def test_stages_rank_without_side_effects_and_finish_returns_the_attributes(name):
    P, y = _rows(1500, 6)
    model = MODELS[name]()
    plan = model.calibration_plan(K)
    (stage,) = list(plan)
    scores, groups, tally = stage.score_rows(P, y)
    counts = np.bincount(y, minlength=K) if groups is not None else np.array([1500])
    before = dict(vars(model))
    first = stage.ranks(counts, tally)
    np.testing.assert_array_equal(stage.ranks(counts, tally), first)
    thresholds = kth_smallest_by_group(scores, groups, first, stage.n_groups)
    fitted = stage.finish(thresholds, counts, tally)
    assert vars(model).keys() == before.keys()  # ranks and finish set nothing
    assert set(fitted) == ({"threshold_", "alpha_"} if name.startswith("scp")
                           else {"thresholds_", "class_counts_"})
    plan.record(stage, thresholds, counts, tally)
    for key, value in fitted.items():
        np.testing.assert_array_equal(getattr(model, key), value)


def test_the_plan_refuses_groups_for_an_estimator_without_them_and_resets_state():
    P, y = _rows(600, 7)
    with pytest.raises(ValueError, match="does not calibrate by groups"):
        CalibrationPlan(hcp.risk.ConformalRiskControl(alpha=0.1), K, np.array([0, 1]))
    model = hcp.SplitConformalClassifier(alpha=0.2).fit(P, y, groups=np.arange(600) % 2)
    assert model.group_values_ is not None
    model.fit(P, y)  # the plan without groups clears them
    assert model.group_values_ is None
    with pytest.raises(ValueError, match="alpha"):
        hcp.SplitConformalClassifier(alpha=2.0).calibration_plan(K)


def _snapshot(model) -> dict:
    return {key: np.array(value, copy=True) if isinstance(value, np.ndarray) else value
            for key, value in vars(model).items()}


def _same(before: dict, after: dict) -> bool:
    return before.keys() == after.keys() and all(
        np.array_equal(value, after[key], equal_nan=True) if isinstance(value, np.ndarray)
        else value is after[key] or value == after[key] for key, value in before.items())


@pytest.mark.parametrize("rule", ["direct", "paper"])
def test_hcp_stages_rank_and_finish_without_touching_the_model(rule):
    """Every HCP stage's ranks and finish leave the estimator as it was; only the plan's
    record stores what finish returns — and the model is fit's."""
    P, y = _rows(5000, 8)
    make = lambda: hcp.HierarchicalConformalClassifier(  # noqa: E731
        alpha=0.1, rare_classes=[3, 4], occupied_alpha=0.1, rule=rule,
        unattainable="cccp" if rule == "direct" else "keep")
    model = make()
    plan = model.calibration_plan(K)
    plan.set_rows(P.shape[0])
    kinds = []
    for stage in plan:
        kinds.append(type(stage).__name__)
        scores, groups, tally = stage.score_rows(P, y)
        counts = group_counts(groups, scores.shape[0], stage.n_groups)
        before = _snapshot(model)
        ranks = stage.ranks(counts, tally)
        np.testing.assert_array_equal(stage.ranks(counts, tally), ranks)
        thresholds = kth_smallest_by_group(scores, groups, ranks, stage.n_groups)
        fitted = stage.finish(thresholds, counts, tally)
        assert _same(before, _snapshot(model)), type(stage).__name__
        assert isinstance(fitted, dict) and fitted
        plan.record(stage, thresholds, counts, tally)
    assert kinds[:2] == ["_GeometricStage", "_SemanticStage"]
    assert plan.done().to_json() == make().fit(P, y).to_json()
