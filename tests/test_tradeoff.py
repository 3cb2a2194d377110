import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from rowdata import make_rows  # noqa: E402

from hcp import HierarchicalConformalClassifier  # noqa: E402
from hcp.tradeoff import geometric_tradeoff, geometry_scores, plot_geometric_tradeoff  # noqa: E402


def test_geometry_scores_equal_counting_reference():
    rng = np.random.default_rng(0)
    pred, truth = rng.random(1000) < 0.3, rng.random(1000) < 0.2
    tp = sum(p and t for p, t in zip(pred, truth, strict=True))
    fp = sum(p and not t for p, t in zip(pred, truth, strict=True))
    fn = sum(t and not p for p, t in zip(pred, truth, strict=True))
    assert geometry_scores(pred, truth) == {
        "iou": tp / (tp + fp + fn), "precision": tp / (tp + fp), "recall": tp / (tp + fn)}


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
def test_tradeoff_rows_match_a_direct_fit_and_move_the_right_way():
    p, y = make_rows(20000, 6, seed=4, rare=[5], empty_share=0.85)
    table = geometric_tradeoff(p[:10000], y[:10000], p[10000:], y[10000:], rare_class=5,
                               targets=[0.2, 0.4, 0.6])
    assert list(table.columns) == ["score", "target_recall", "achieved_recall", "iou",
                                   "precision", "recall", "threshold"]
    assert len(table) == 9
    row = table[(table.score == "kl") & (table.target_recall == 0.4)].iloc[0]
    model = HierarchicalConformalClassifier(alpha=0.5, rare_classes=[5], occupied_alpha=0.6)
    model.fit(p[:10000], y[:10000])
    occupied = model.predict_occupied(p[10000:])
    assert row.achieved_recall == occupied[y[10000:] == 5].mean()
    assert row.iou == geometry_scores(occupied, y[10000:] != 0)["iou"]
    for _, part in table.groupby("score"):
        assert np.all(np.diff(part["threshold"].to_numpy()) >= 0)  # wider gate for more recall
        assert np.all(np.diff(part["recall"].to_numpy()) >= 0)
        # achieved recall tracks the target (calibration split ~ 150 rare rows)
        assert np.all(np.abs(part["achieved_recall"] - part["target_recall"]) < 0.15)


def test_plot_draws_one_line_per_score_and_the_baseline():
    p, y = make_rows(6000, 5, seed=5, rare=[4], empty_share=0.8)
    table = geometric_tradeoff(p[:3000], y[:3000], p[3000:], y[3000:], rare_class=4,
                               targets=[0.3, 0.5])
    ax = plot_geometric_tradeoff(table, no_cp_iou=0.4, title="rare class 4")
    assert len(ax.get_lines()) == 4
    assert ax.get_title() == "rare class 4"


def test_bad_target():
    p, y = make_rows(3000, 5, seed=5, rare=[4], empty_share=0.8)
    with pytest.raises(ValueError, match="targets: 1.2"):
        geometric_tradeoff(p, y, p, y, rare_class=4, targets=[1.2])


def headroom_rows(seed=0, n=6000):
    rng = np.random.default_rng(seed)
    y = rng.choice(4, size=n, p=[0.85, 0.1, 0.03, 0.02])
    p = rng.dirichlet(np.ones(4), size=n) * 0.5
    p[np.arange(n), y] += 0.5
    return p, y


def slow_auc(positive, negative):
    wins = sum((a > b) + 0.5 * (a == b) for a in positive for b in negative)
    return wins / (len(positive) * len(negative))


def test_gate_headroom_equals_a_slow_reference():
    from hcp.quantile import conformal_quantile
    from hcp.tradeoff import gate_headroom

    p, y = headroom_rows(n=3000)
    alpha = np.array([np.nan, 0.1, 0.2, 0.1])
    table = gate_headroom(p, y, rare_classes=[2, 3], alpha=alpha, occupied_alpha=[0.1, 0.4],
                          epsilon=0.01)
    kl = np.array([sum(v * math.log(v / 0.01) if i == 0 else v * math.log(v)
                       for i, v in enumerate(row) if v > 0) for row in p])
    thresholds = [conformal_quantile(1.0 - p[y == c, c], a) for c, a in ((1, 0.1), (2, 0.2),
                                                                         (3, 0.1))]
    entries = sum(1.0 - p[:, c] <= t for c, t in zip((1, 2, 3), thresholds, strict=True))
    for row, level in zip(table.itertuples(), (0.1, 0.4), strict=True):
        gate = max(conformal_quantile(kl[y == c], level) for c in (2, 3))
        flagged = kl <= gate + 1e-12
        assert row.occupied_alpha == level
        assert row.flagged_share == pytest.approx(flagged.mean())
        assert row.occupied_share == pytest.approx(flagged[y != 0].mean())
        assert row.cccp_mass_outside_gate == pytest.approx(entries[~flagged].sum() / entries.sum())
    auc = table.attrs["rare_vs_empty_auc"]
    rows = np.flatnonzero(y == 3)[:40], np.flatnonzero(y == 0)[:300]
    small = gate_headroom(p[np.r_[rows]], y[np.r_[rows]], rare_classes=[3], alpha=0.1,
                          occupied_alpha=[0.1], epsilon=0.01).attrs["rare_vs_empty_auc"][3]
    assert small["geometric"] == pytest.approx(slow_auc(-kl[rows[0]], -kl[rows[1]]))
    assert small["probability"] == pytest.approx(slow_auc(p[rows[0], 3], p[rows[1], 3]))
    assert set(auc) == {2, 3} and 0.5 < auc[3]["probability"] <= 1.0


def test_gate_headroom_shrinks_as_the_gate_opens_and_plots():
    import matplotlib

    matplotlib.use("Agg")
    from hcp.tradeoff import gate_headroom, plot_gate_headroom

    p, y = headroom_rows()
    table = gate_headroom(p, y, rare_classes=[3], alpha=0.1)
    flagged = table["flagged_share"].to_numpy()
    outside = table["cccp_mass_outside_gate"].to_numpy()
    assert (np.diff(flagged) <= 0).all() and (np.diff(outside) >= 0).all()  # α_o ascending
    assert plot_gate_headroom(table, title="headroom").get_title() == "headroom"


def test_gate_headroom_names_the_unattainable_targets_and_their_mass():
    from hcp.tradeoff import gate_headroom

    p, y = headroom_rows(n=3000)
    n1 = int((y == 1).sum())  # about 300 rows: a target of 1 - 1e-4 needs 9999
    alpha = np.array([np.nan, 1e-4, 0.2, 0.1])
    table = gate_headroom(p, y, rare_classes=[3], alpha=alpha, occupied_alpha=[0.1])
    assert table.attrs["unattainable_classes"] == {1: {"rows": n1, "rows_needed": 9999}}
    # CCCP puts class 1 in every set: its entries over all non-background entries
    from hcp import ClassConditionalConformalClassifier

    sets = ClassConditionalConformalClassifier(alpha=np.where(np.isnan(alpha), 0.5, alpha)
                                               ).fit(p, y).predict_set(p)
    assert sets[:, 1].all()
    expected = sets[:, 1].sum() / sets[:, 1:].sum()
    assert table.attrs["cccp_mass_unattainable"] == pytest.approx(expected)
    # and HCP's two rules part exactly there: Algorithm 1 keeps class 1 inside the gate only
    from hcp import HierarchicalConformalClassifier

    hcp_alpha = np.where(np.isnan(alpha), 0.5, alpha)  # HCP reads the background's entry too
    with pytest.warns(UserWarning, match=rf"class 1 \({n1} calibration rows, target 0.9999"):
        direct = HierarchicalConformalClassifier(alpha=hcp_alpha, rare_classes=[3],
                                                 occupied_alpha=0.1).fit(p, y)
    with pytest.warns(UserWarning, match="class 1: target coverage 0.9999 is unattainable"):
        paper = HierarchicalConformalClassifier(alpha=hcp_alpha, rare_classes=[3],
                                                occupied_alpha=0.1, rule="paper",
                                                unattainable="keep").fit(p, y)
    assert 1 in direct.fallback_classes_.tolist()
    assert direct.predict_set(p)[:, 1].all()
    assert not paper.predict_set(p)[:, 1].all()
    reachable = gate_headroom(p, y, rare_classes=[3], alpha=0.1, occupied_alpha=[0.1])
    assert reachable.attrs["unattainable_classes"] == {}
    assert reachable.attrs["cccp_mass_unattainable"] == 0.0


@pytest.mark.parametrize("kwargs, message", [
    ({"occupied_alpha": []}, "occupied_alpha: expected at least one"),
    ({"occupied_alpha": [0.1, 1.2]}, r"occupied_alpha\[1\]: must lie strictly between"),
    ({"geometric_score": "entropy"}, "geometric_score: unknown score 'entropy'"),
    ({"rare_classes": [7]}, "rare_classes"),
])
def test_gate_headroom_bad_input(kwargs, message):
    from hcp.tradeoff import gate_headroom

    p, y = headroom_rows(n=500)
    arguments = {"rare_classes": [3], "alpha": 0.1, **kwargs}
    with pytest.raises((ValueError, TypeError), match=message):
        gate_headroom(p, y, **arguments)
