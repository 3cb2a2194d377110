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
