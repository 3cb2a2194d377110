"""The demo's per-scan (risk control) and label-tree sections (hcp.demo.per_scan)."""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pandas as pd
import pytest

from hcp import ConformalRiskControl, HierarchicalConformalClassifier
from hcp.alpha import scaled_error_alpha
from hcp.demo.evaluation import VoxelRows
from hcp.demo.label_tree import tree_section
from hcp.demo.per_scan import (
    METHODS,
    aggregate_risk,
    per_scan_miss_rates,
    plot_risk_per_scan,
    risk_section,
    scan_index,
)
from hcp.occ.datasets import semantickitti
from hcp.occ.synthetic import CLASS_NAMES

K, RARE, TARGET = 20, (6, 7), 0.1


@dataclasses.dataclass
class RowsWithCalibrationScans(VoxelRows):
    """VoxelRows as demo3 will extend it: the calibration rows' scan blocks too."""

    calibration_frames: np.ndarray | None = None
    calibration_offsets: np.ndarray | None = None


def synthetic_rows(seed=0, n_scans=40, n_calibration=16, voxels=300, present=0.7, far=0.4,
                   rare=RARE, n_rare_near=30, n_rare_far=3):
    """Scans with a per-scan difficulty shared by a rare object's voxels: in each scan that
    holds a rare class, its object is near (many clear voxels) or far (a few faint voxels that
    look empty). Returns rows of a random scene split and the calibration offsets."""
    rng = np.random.default_rng([seed, 23])
    share = np.r_[0.6, np.full(K - 1, 0.4 / (K - 1))]
    share[list(rare)] = 0
    share /= share.sum()
    probabilities, labels = [], []
    for _ in range(n_scans):
        y = rng.choice(K, size=voxels, p=share)
        logits = rng.normal(size=(voxels, K))
        logits[np.arange(voxels), y] += 2.5
        for c in rare:
            if rng.random() < present:
                is_far = rng.random() < far
                n = n_rare_far if is_far else n_rare_near
                where = rng.choice(np.flatnonzero(y == 0), n, replace=False)
                y[where] = c
                logits[where] = rng.normal(size=(n, K))
                logits[where, 0] += 3.5 if is_far else 0.0
                logits[where, c] += 0.5 if is_far else 3.0
        p = np.exp(logits - logits.max(axis=1, keepdims=True))
        probabilities.append((p / p.sum(axis=1, keepdims=True)).astype(np.float32))
        labels.append(y)
    order = rng.permutation(n_scans)
    cal, test = np.sort(order[:n_calibration]), np.sort(order[n_calibration:])

    def join(ids, parts):
        return np.concatenate([parts[i] for i in ids])

    def offsets(ids):
        return np.r_[0, np.cumsum([labels[i].size for i in ids])].astype(np.int64)

    n_cal, n_test = int(offsets(cal)[-1]), int(offsets(test)[-1])
    rows = RowsWithCalibrationScans(
        join(cal, probabilities), join(cal, labels), np.arange(n_cal), np.ones(n_cal, bool),
        join(test, probabilities), join(test, labels), np.arange(n_test), np.ones(n_test, bool),
        test, offsets(test))
    return rows, offsets(cal), cal


def targets(rows):
    return scaled_error_alpha(rows.calibration_probabilities, rows.calibration_labels,
                              scale=0.86)


def fitted(rows, scans=None, **params):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = HierarchicalConformalClassifier(alpha=targets(rows), rare_classes=list(RARE),
                                                epsilon=1e-3, **params)
        return model.fit(rows.calibration_probabilities, rows.calibration_labels,
                         scan_index=scans)


@pytest.fixture(scope="module")
def rows_and_offsets():
    rows, offsets, _ = synthetic_rows(seed=0)
    return rows, offsets


@pytest.fixture(scope="module")
def section(rows_and_offsets):
    rows, offsets = rows_and_offsets
    return risk_section(rows, targets(rows), RARE, TARGET, calibration_offsets=offsets,
                        model="base")


@pytest.fixture(scope="module")
def tree(rows_and_offsets):
    rows, _ = rows_and_offsets
    return tree_section(rows, targets(rows), RARE, model="base")


# -- the per-scan section --------------------------------------------------------------------
def test_risk_summary_schema_is_json_ready_and_finite(section):
    summary, table = section
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text) == summary
    assert summary["target"] == TARGET and summary["model"] == "base"
    assert summary["n_test_scans"] == 24 and summary["n_calibration_scans"] == 16
    assert set(summary["statements"]) == set(METHODS)
    assert set(summary["classes"]) == {"person", "bicyclist"}
    for entry in summary["classes"].values():
        for key in METHODS:
            method = entry[key]
            assert method["status"] == "ok" and method["message"] is None
            for part in ("all_scans", "scans_with_class"):
                stats = method[part]
                for name in ("mean", "median", "p90", "share_above_target"):
                    assert 0 <= stats[name] <= 1
            assert method["all_scans"]["n_scans"] == 24
            assert method["scans_with_class"]["n_scans"] == entry["test_scans_with_class"]
        voxel, risk = entry["voxel_gate"], entry["risk_control"]
        assert voxel["fitted_occupied_alpha"] == TARGET and voxel["fitted_gate_scan_risk"] is None
        assert risk["fitted_gate_scan_risk"] <= TARGET
        assert risk["min_alpha"] <= risk["fitted_gate_scan_risk"]
        c = entry["class_index"]
        assert voxel["model_statement"] == (f"class {c}: P(gate flags a voxel of class y) >= "
                                            "0.9 (voxel quantile of the gate)")
        assert risk["model_statement"].startswith(
            f"class {c}: on a new scan exchangeable with the 16 calibration scans")
        assert 0 <= risk["fitted_occupied_alpha"] <= 1
    assert list(table.columns) == ["model", "class", "class_index", "method", "scan",
                                   "scan_position", "class_voxels", "missed_voxels",
                                   "miss_rate", "above_target", "target"]
    assert len(table) == 2 * 2 * 24 and set(table["method"]) == set(METHODS.values())
    assert np.isfinite(table["miss_rate"]).all()
    assert (table["missed_voxels"] <= table["class_voxels"]).all()


def test_statistics_are_those_of_the_table(section):
    summary, table = section
    for name, entry in summary["classes"].items():
        for key, label in METHODS.items():
            part = table[(table["class"] == name) & (table["method"] == label)]
            rates = part["miss_rate"].to_numpy()
            holding = rates[part["class_voxels"].to_numpy() > 0]
            stats = entry[key]["all_scans"]
            assert stats["mean"] == rates.mean() and stats["median"] == np.median(rates)
            assert stats["p90"] == np.quantile(rates, 0.9)
            assert stats["share_above_target"] == np.mean(rates > TARGET)
            assert entry[key]["scans_with_class"]["mean"] == holding.mean()
            assert entry[key]["pooled_miss_rate"] == (part["missed_voxels"].sum()
                                                      / part["class_voxels"].sum())


def test_miss_rates_equal_a_slow_per_scan_loop(rows_and_offsets, section):
    rows, offsets = rows_and_offsets
    scans = scan_index(offsets, rows.calibration_labels.size)
    models = {"voxel-level gate": fitted(rows, occupied_alpha=TARGET),
              "risk control": fitted(rows, occupied_risk=TARGET, scans=scans)}
    table = section.table
    for label, model in models.items():
        flagged = model.predict_occupied(rows.test_probabilities)  # rows are independent
        for c in RARE:
            expected = []
            for i in range(rows.test_offsets.size - 1):
                start, stop = rows.test_offsets[i], rows.test_offsets[i + 1]
                count = missed = 0
                for row in range(start, stop):
                    if rows.test_labels[row] == c:
                        count += 1
                        missed += not flagged[row]
                expected.append(missed / count if count else 0.0)
            part = table[(table["class_index"] == c) & (table["method"] == label)]
            assert part["miss_rate"].tolist() == expected
            assert part["scan"].tolist() == rows.test_frames.tolist()


def test_risk_control_gate_is_hcp_fitted_with_scan_index(rows_and_offsets, section):
    rows, offsets = rows_and_offsets
    scans = scan_index(offsets, rows.calibration_labels.size) * 3 + 100  # any scan ids
    model = fitted(rows, occupied_risk=TARGET, scans=scans)
    for c in RARE:
        entry = section.summary["classes"][CLASS_NAMES[c]]["risk_control"]
        assert entry["threshold"] == model.occupied_thresholds_[c]
        assert entry["fitted_gate_scan_risk"] == model.gate_scan_risk_[c]
        assert entry["fitted_gate_scan_empirical_risk"] == model.gate_scan_empirical_risk_[c]
    voxel = fitted(rows, occupied_alpha=TARGET)
    for c in RARE:
        entry = section.summary["classes"][CLASS_NAMES[c]]["voxel_gate"]
        assert entry["threshold"] == voxel.occupied_thresholds_[c]


def test_the_per_scan_effect_over_split_seeds():
    # A voxel guarantee is pooled over voxels, dominated by the near objects' many clear
    # voxels: the far objects' scans are missed and the average scan misses far more than
    # alpha_o. Risk control counts each scan once and meets alpha_o on the average scan.
    summaries = []
    for seed in range(6):
        rows, offsets, _ = synthetic_rows(seed=seed)
        summaries.append(risk_section(rows, targets(rows), RARE, TARGET,
                                      calibration_offsets=offsets).summary)
    pooled = aggregate_risk(summaries)
    assert pooled["n_splits"] == 6
    for name in ("person", "bicyclist"):
        voxel = pooled["classes"][name]["voxel_gate"]
        risk = pooled["classes"][name]["risk_control"]
        assert voxel["n_ok"] == risk["n_ok"] == 6
        assert voxel["mean_miss_rate"]["mean"] > 1.5 * TARGET
        assert risk["mean_miss_rate"]["mean"] <= TARGET
        assert voxel["share_above_target"]["mean"] > risk["share_above_target"]["mean"]
        # the voxel gate keeps its own, pooled promise (loosely: 16 scenes of calibration)
        assert voxel["pooled_miss_rate"]["mean"] < 2 * TARGET
        values = [s["classes"][name]["voxel_gate"]["all_scans"]["mean"] for s in summaries]
        assert voxel["mean_miss_rate"]["mean"] == pytest.approx(np.mean(values), rel=1e-12)
        assert voxel["mean_miss_rate"]["std"] == pytest.approx(np.std(values, ddof=1),
                                                               rel=1e-12)


def test_calibration_offsets_from_the_rows(rows_and_offsets, section):
    rows, offsets = rows_and_offsets
    with_scans = dataclasses.replace(rows, calibration_offsets=offsets)
    again = risk_section(with_scans, targets(rows), RARE, TARGET, model="base")
    assert again.summary == section.summary
    pd.testing.assert_frame_equal(again.table, section.table)
    with pytest.raises(ValueError, match="calibration_offsets: differ"):
        risk_section(with_scans, targets(rows), RARE, TARGET,
                     calibration_offsets=offsets[::-1])
    with pytest.raises(ValueError, match="calibration_offsets: the calibration rows"):
        risk_section(rows, targets(rows), RARE, TARGET)


def test_a_rare_class_absent_from_calibration_or_test_is_reported():
    rows, offsets, _ = synthetic_rows(seed=1)
    # relabel bicyclist as empty on the calibration rows, person on the test rows
    cal_y, test_y = rows.calibration_labels.copy(), rows.test_labels.copy()
    cal_y[cal_y == 7] = 0
    test_y[test_y == 6] = 0
    changed = dataclasses.replace(rows, calibration_labels=cal_y, test_labels=test_y)
    summary, table = risk_section(changed, targets(changed), RARE, TARGET,
                                  calibration_offsets=offsets)
    json.dumps(summary, allow_nan=False)
    bicyclist, person = summary["classes"]["bicyclist"], summary["classes"]["person"]
    assert bicyclist["calibration_voxels"] == 0
    for key in METHODS:
        assert bicyclist[key]["status"] == "absent_from_calibration"
        assert bicyclist[key]["all_scans"]["mean"] is None
        assert person[key]["status"] == "ok"
        assert person[key]["all_scans"]["mean"] == 0.0
        assert person[key]["scans_with_class"]["n_scans"] == 0
        assert person[key]["scans_with_class"]["mean"] is None
        assert person[key]["pooled_miss_rate"] is None
    assert person["test_scans_with_class"] == 0
    assert any("bicyclist: no calibration voxel" in note for note in summary["notes"])
    assert any("person: no test voxel" in note for note in summary["notes"])
    assert set(table["class"]) == {"person"}
    tree_summary, _ = tree_section(changed, targets(changed), RARE)
    assert tree_summary["status"] == "ok" and tree_summary["rare_classes"] == [6]
    assert tree_summary["methods"]["HCP tree"]["rare_answers"]["person"]["n_rows"] == 0


def test_too_few_calibration_scans_for_the_risk_target_is_reported():
    # 5 calibration scans certify nothing below 1/6: risk control refuses, the voxel gate runs
    rows, offsets, _ = synthetic_rows(seed=2, n_calibration=5, present=1.0)
    summary, table = risk_section(rows, targets(rows), RARE, TARGET, calibration_offsets=offsets)
    json.dumps(summary, allow_nan=False)
    for name in ("person", "bicyclist"):
        refused = summary["classes"][name]["risk_control"]
        assert refused["status"] == "refused"
        assert "cannot be certified" in refused["message"]
        assert refused["min_alpha"] == pytest.approx(1 / 6)
        assert summary["classes"][name]["voxel_gate"]["status"] == "ok"
    assert set(table["method"]) == {"voxel-level gate"}
    with pytest.raises(ValueError, match="cannot be certified"):
        ConformalRiskControl(alpha=TARGET).fit(np.zeros((5, 1)), [0.0])


def test_per_scan_miss_rates_and_scan_index():
    voxels, missed, rate = per_scan_miss_rates([False, True, False, False], [6, 6, 6, 7],
                                               [0, 0, 2, 2], 6, 4)
    assert voxels.tolist() == [2, 0, 1, 0] and missed.tolist() == [1, 0, 1, 0]
    assert rate.tolist() == [0.5, 0.0, 1.0, 0.0]
    assert scan_index([0, 0, 3], 3).tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="offsets: must start at 0 and end at the 4 rows"):
        scan_index([0, 3], 4)
    with pytest.raises(ValueError, match="offsets: decreases from 3 at position 1"):
        scan_index([0, 3, 2, 4], 4)
    with pytest.raises(ValueError, match="integer offsets"):
        scan_index([0.0, 4.0], 4)
    with pytest.raises(ValueError, match="three"):
        per_scan_miss_rates([True], [6, 6], [0, 0], 6, 1)


def test_bad_inputs_are_value_errors(rows_and_offsets):
    rows, offsets = rows_and_offsets
    alpha = targets(rows)
    for rare, match in (([6, 25], "entry 1 is 25"),
                        ([0], "entry 0 is 0, expected an occupied class"),
                        ([6, 6], "expected distinct")):
        with pytest.raises(ValueError, match=f"rare_classes: {match}"):
            risk_section(rows, alpha, rare, TARGET, calibration_offsets=offsets)
        with pytest.raises(ValueError, match=f"rare_classes: {match}"):
            tree_section(rows, alpha, rare)
    with pytest.raises(ValueError, match="calibration_offsets: must start at 0"):
        risk_section(rows, alpha, RARE, TARGET, calibration_offsets=offsets[:-1])
    short = dataclasses.replace(rows, test_frames=rows.test_frames[:-1])
    with pytest.raises(ValueError, match="rows.test_frames: 23 frames for 24 test blocks"):
        risk_section(short, alpha, RARE, TARGET, calibration_offsets=offsets)
    shifted = dataclasses.replace(rows, test_offsets=rows.test_offsets + 1)
    with pytest.raises(ValueError, match="rows.test_offsets: must start at 0"):
        risk_section(shifted, alpha, RARE, TARGET, calibration_offsets=offsets)
    with pytest.raises(ValueError, match="alpha: expected one target error rate per class"):
        risk_section(rows, alpha[:-1], RARE, TARGET, calibration_offsets=offsets)
    with pytest.raises(ValueError, match="occupied_alpha: expected a number in"):
        risk_section(rows, alpha, RARE, 1.5, calibration_offsets=offsets)
    with pytest.raises(ValueError, match="class_names: 3 names for 20 classes"):
        tree_section(rows, alpha, RARE, class_names=["a", "b", "c"])
    with pytest.raises(ValueError, match="tree: has 3 classes"):
        from hcp import LabelTree

        tree_section(rows, alpha, RARE, tree=LabelTree.from_dict({"e": [0], "o": [1, 2]}))
    with pytest.raises(ValueError, match="summaries: expected at least one"):
        aggregate_risk([])


def test_plot_writes_a_png(section, tmp_path):
    path = plot_risk_per_scan(section.table, tmp_path / "fig" / "risk_per_scan.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    two = pd.concat([section.table, section.table.assign(model="other")])
    with pytest.raises(ValueError, match="table: rows of several models"):
        plot_risk_per_scan(two, tmp_path / "x.png")
    with pytest.raises(ValueError, match="table: missing columns"):
        plot_risk_per_scan(section.table.drop(columns="target"), tmp_path / "x.png")


# -- the label-tree section ------------------------------------------------------------------
def test_tree_summary_schema(tree):
    summary, table = tree
    json.loads(json.dumps(summary, allow_nan=False))
    assert summary["status"] == "ok" and summary["message"] is None
    assert summary["gated_nodes"] == ["occupied", "human"]
    assert summary["tree"]["internal_nodes"] == list(semantickitti.label_tree().internal_nodes)
    assert set(summary["methods"]) == {"HCP tree", "HCP"}
    for method in summary["methods"].values():
        answers = method["answers"]
        shares = [answers[k] for k in ("background_leaf", "occupied_leaf", "internal", "root",
                                       "empty_set")]
        assert sum(shares) == pytest.approx(1.0) and answers["n_rows"] > 0
        assert sum(answers["by_node"].values()) == pytest.approx(1.0)
        assert set(method["rare_answers"]) == {"person", "bicyclist"}
        assert method["AvgSize"] > 0 and 0 <= method["CovGap"] <= 1
    assert summary["avgsize_change"] == pytest.approx(
        summary["methods"]["HCP tree"]["AvgSize"] - summary["methods"]["HCP"]["AvgSize"])
    assert 0 <= summary["identical_sets_share"] <= 1
    assert set(summary["nodes"]) == set(summary["tree"]["internal_nodes"])
    assert summary["nodes"]["root"]["target_coverage"] is None  # holds the empty class
    assert len(summary["leaves"]) == K - 1
    assert list(table.columns) == ["model", "method", "kind", "node", "depth", "n_leaves",
                                   "support", "coverage", "target_coverage", "n_predicted",
                                   "precision"]
    assert len(table) == 2 * (len(summary["nodes"]) + K)


def test_node_coverage_and_answers_equal_a_direct_computation(rows_and_offsets, tree):
    rows, _ = rows_and_offsets
    taxonomy = semantickitti.label_tree()
    models = {"HCP tree": fitted(rows, occupied_alpha=TARGET, tree=taxonomy),
              "HCP": fitted(rows, occupied_alpha=TARGET)}
    y, alpha = rows.test_labels, targets(rows)
    summary, table = tree
    for method, model in models.items():
        sets = model.predict_set(rows.test_probabilities)
        nodes = model.predict_node(rows.test_probabilities, taxonomy)
        internal = table[(table["method"] == method) & (table["kind"] == "internal")]
        part = internal.set_index("node")
        leaf_part = table[(table["method"] == method) & (table["kind"] == "leaf")].set_index(
            "node")
        for node in taxonomy.internal_nodes:
            leaves = set(taxonomy.leaves(node).tolist())
            under = [i for i in range(y.size) if y[i] in leaves]
            covered = [i for i in under if any(sets[i, c] for c in leaves)]
            assert part.loc[node, "support"] == len(under)
            assert part.loc[node, "coverage"] == pytest.approx(len(covered) / len(under))
            if "background" not in node and node not in ("root", "empty"):
                counts = np.bincount(y, minlength=K)[list(leaves)]
                implied = np.sum(counts * (1 - alpha[list(leaves)])) / counts.sum()
                assert part.loc[node, "target_coverage"] == pytest.approx(implied)
            key = "coverage" if method == "HCP tree" else "two_level_coverage"
            assert summary["nodes"][node][key] == pytest.approx(len(covered) / len(under))
        for c in range(1, K):
            rows_c = y == c
            assert leaf_part.loc[CLASS_NAMES[c], "coverage"] == sets[rows_c, c].mean()
        answers = summary["methods"][method]["answers"]
        k = taxonomy.n_classes
        assert answers["empty_set"] == np.mean(nodes == -1)
        assert answers["root"] == np.mean(nodes == taxonomy.node_index("root"))
        assert answers["background_leaf"] == np.mean(nodes == 0)
        assert answers["occupied_leaf"] == np.mean((nodes > 0) & (nodes < k))
        person = summary["methods"][method]["rare_answers"]["person"]
        if (nodes[y == 6] == taxonomy.node_index("human")).any():
            assert person["by_node"]["human"] == np.mean(nodes[y == 6] ==
                                                        taxonomy.node_index("human"))
        empty_sets = ~sets.any(axis=1)
        assert answers["empty_set"] == empty_sets.mean()


def test_a_tree_the_estimator_refuses_is_reported(rows_and_offsets):
    rows, _ = rows_and_offsets
    # a root with three children: HCP's gate needs {empty | occupied} at the top
    flat = {"empty": [0], "vehicle": [1, 2, 3, 4, 5], "rest": list(range(6, K))}
    from hcp import LabelTree

    summary, table = tree_section(rows, targets(rows), RARE,
                                  tree=LabelTree.from_dict(flat, n_classes=K))
    json.dumps(summary, allow_nan=False)
    assert summary["status"] == "refused" and "root's children" in summary["message"]
    assert set(summary["methods"]) == {"HCP"} and summary["avgsize_change"] is None
    assert set(table["method"]) == {"HCP"}


def test_no_rare_class_in_calibration(tmp_path):
    rows, offsets, _ = synthetic_rows(seed=3)
    cal_y = rows.calibration_labels.copy()
    cal_y[np.isin(cal_y, RARE)] = 0
    changed = dataclasses.replace(rows, calibration_labels=cal_y)
    risk, table = risk_section(changed, targets(changed), RARE, TARGET,
                               calibration_offsets=offsets)
    assert table.empty and list(table.columns)[:4] == ["model", "class", "class_index", "method"]
    assert {risk["classes"][n][key]["status"] for n in ("person", "bicyclist")
            for key in METHODS} == {"absent_from_calibration"}
    assert plot_risk_per_scan(table, tmp_path / "none.png").stat().st_size > 0
    summary, nodes = tree_section(changed, targets(changed), RARE)
    json.dumps(summary, allow_nan=False)
    assert summary["status"] == "refused" and "no rare class" in summary["message"]
    assert summary["methods"] == {} and nodes.empty
