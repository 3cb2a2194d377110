"""End-to-end demo: the --quick run from the shipped weights, HCP's coverage in it, the
shipped weights themselves, training from scratch, determinism, helpers."""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from hcp.cli import main
from hcp.demo import DemoConfig, TrainConfig, load_weights, quick_config, run_demo
from hcp.demo.data import frame_seeds, grid_shape_of, voxel_projection
from hcp.demo.evaluation import (
    coverage_gap_over,
    non_vacuous_classes,
    range_mask,
    scp_alpha,
    split_scenes,
)
from hcp.demo.figures import bird_eye
from hcp.demo.network import class_weights
from hcp.demo.report import markdown_table, mean_std_table
from hcp.demo.training import default_weights_dir, network_file, total_size_mib, train_weights
from hcp.occ.synthetic import CLASS_COLORS

TABLES = ["table1_ssc.csv", "table1_ssc_per_seed.csv", "table1_by_range.csv", "table2_cp.csv",
          "table2_splits.csv", "table2_class_coverage.csv", "table2_alpha.csv",
          "table2_voxel_split_coverage.csv",
          "table3_coverage_by_range.csv", "table3_coverage_by_visibility.csv",
          "fig4_tradeoff.csv", "fig4_occupied_alpha.csv", "fig5_scale_sweep.csv",
          "sigma_head.csv", "risk_per_scan.csv", "tree_node_coverage.csv"]
FIGURES = ["fig4_tradeoff.png", "fig4_occupied_alpha.png", "fig5_scale_sweep.png",
           "fig_scene.png", "fig_training.png", "fig_risk_per_scan.png",
           "fig_risk_per_scan_voxformer-like.png"]


# The quick preset made smaller still for the tests: 24 scenes, Table 1 on 6.
SMALL = ["--quick", "--n-val", "24", "--n-table1", "6"]


@pytest.fixture(scope="module")
def scene_cache(tmp_path_factory):
    """A scene cache of this module's own (the user's cache is never touched)."""
    folder = tmp_path_factory.mktemp("scene_cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HCP_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, scene_cache):
    """The small --quick demo from the shipped weights through the command line (one thread,
    every scene rendered: the cache starts empty)."""
    out = tmp_path_factory.mktemp("demo_quick")
    assert main(["demo", "--out", str(out), *SMALL, "--threads", "1", "--quiet"]) == 0
    return out


def test_quick_run_writes_every_table_and_figure(quick_run):
    report = (quick_run / "report.md").read_text()
    for name in FIGURES:
        path = quick_run / name
        assert path.stat().st_size > 5000, name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in report, name
    for name in TABLES:
        table = pd.read_csv(quick_run / name)
        assert len(table) > 0, name
        assert name in report, name
    assert report.startswith("# α-OCC end-to-end demo")
    assert report.split("\n## ")[1].startswith("Summary")
    summary_lines = report.split("\n## Summary\n", 1)[1].split("\n## ", 1)[0].strip()
    assert len(summary_lines.splitlines()) <= 18  # + heading and blank line: at most 20
    for heading in ["The world and the protocol", "Table 1 analogue", "Table 2 analogue",
                    "Coverage and set size by range", "α_o trade-off", "Figure 4 analogue",
                    "Figure 5 analogue", "One test scene", "Per-scan guarantees",
                    "The label tree", "Training curves"]:
        assert heading in report, heading
    assert "the lead" not in report
    # the report warns exactly when the world's code changed since the weights were trained
    from hcp.demo.training import world_fingerprint

    stale = load_weights().meta["world"] != world_fingerprint()
    assert ("differs from the one these weights were trained on" in report) == stale


def test_quick_run_tables_hold_all_models_and_methods(quick_run):
    ssc = pd.read_csv(quick_run / "table1_ssc_per_seed.csv")
    assert ssc[ssc["family"] == "default"]["model"].tolist() == ["base", "pgc", "pss",
                                                                 "depth-up"]
    assert ssc[ssc["family"] == "voxformer-like"]["model"].tolist() == ["base", "depth-up"]
    values = ssc[["IoU", "Precision", "Recall", "mIoU"]]
    assert ((values >= 0) & (values <= 100)).all().all()
    cp = pd.read_csv(quick_run / "table2_cp.csv")
    for family in ("default", "voxformer-like"):
        part = cp[cp["family"] == family]
        assert list(zip(part["model"], part["method"], strict=True)) == [
            ("base", "SCP"), ("base", "CCCP"), ("base", "HCP"), ("base", "HCP paper"),
            ("base", "HCP even"), ("depth-up", "HCP*"), ("depth-up", "SCP"),
            ("depth-up", "CCCP"), ("depth-up", "HCP"), ("depth-up", "HCP paper"),
            ("depth-up", "HCP even")]
    by_range = pd.read_csv(quick_run / "table3_coverage_by_range.csv")
    assert sorted(set(by_range["range_m"])) == [12.8, 25.6, 51.2]
    near = by_range[by_range["range_m"] == 12.8]["voxels"].to_numpy()
    far = by_range[by_range["range_m"] == 51.2]["voxels"].to_numpy()
    assert (near < far).all()
    sweep = pd.read_csv(quick_run / "fig4_occupied_alpha.csv")
    assert sweep["target_recall"].tolist() == list(quick_config().recall_targets)
    # a looser gate flags more voxels
    assert (np.diff(sweep["flagged"].to_numpy()) >= 0).all()


def test_quick_run_hcp_meets_class_targets(quick_run):
    """On exchangeable (voxel-split) calibration and test rows, HCP's coverage of every class
    with enough voxels and an attainable target is at least its target minus four standard
    errors (binomial on the test voxels plus the spread of the calibration quantile), and the
    mean shortfall over those classes is within three standard errors of that mean.

    Four, not three: the voxels of one object are near duplicates, so even a voxel split's
    coverage scatters more than independent voxels would (one car is many voxels); a method
    calibrated at the wrong level misses by far more on these counts. The scene split is not
    checked this way: whole scenes move between calibration and test.
    """
    coverage = pd.read_csv(quick_run / "table2_voxel_split_coverage.csv")
    hcp = coverage[(coverage["method"] == "HCP") & (coverage["class_id"] > 0)]
    checked = hcp[(hcp["support"] >= 30) & (hcp["calibration_support"] >= 30)
                  & (hcp["semantic_alpha"] > 0)]
    assert len(checked) >= 10
    target = checked["target_coverage"].to_numpy()
    n_test = checked["support"].to_numpy()
    n_cal = checked["calibration_support"].to_numpy()
    error = np.sqrt(target * (1 - target) * (1 / n_test + 1 / n_cal))
    short = checked[checked["coverage"].to_numpy() < target - 4 * error - 1e-12]
    assert short.empty, short[["family", "method", "class", "support", "target_coverage",
                               "coverage"]].to_string()
    mean_gap = float(np.mean(checked["coverage"].to_numpy() - target))
    assert mean_gap >= -3 * float(np.sqrt(np.sum(error ** 2))) / len(checked)


def test_quick_run_summary_matches_tables(quick_run):
    summary = json.loads((quick_run / "summary.json").read_text())
    ssc = pd.read_csv(quick_run / "table1_ssc_per_seed.csv")
    ssc = ssc[ssc["family"] == "default"].set_index("model")
    for model, row in summary["table1"].items():
        assert math.isclose(row["mIoU"], ssc.loc[model, "mIoU"], rel_tol=1e-9)
    cp = pd.read_csv(quick_run / "table2_cp.csv")
    for record in cp.itertuples():
        entry = summary["families"][record.family]["table2"][f"{record.model}/{record.method}"]
        assert math.isclose(entry["AvgSize"], record.AvgSize, rel_tol=1e-9)
        if record.family == "default":
            assert summary["table2"][f"{record.model}/{record.method}"] == entry
    assert summary["config"]["quick"] is True
    assert summary["seeds"] == [load_weights().config.seeds[0]]
    assert 0 < summary["occluded_fraction"] < 1
    assert summary["weights"]["commit"] == load_weights().meta["commit"]


def test_same_weights_and_settings_give_identical_numbers(tmp_path, quick_run):
    """The quick run again (in Python, other folder, every scene now read from the cache):
    the same numbers and tables; torch's thread count and determinism flag are restored."""
    before = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    config = quick_config().replace(threads=1, n_val=24, n_table1=6)
    summary = run_demo(tmp_path, config=config, progress=False)
    first = json.loads((quick_run / "summary.json").read_text())
    assert (first["scenes_cached"], summary["scenes_cached"]) == (0, 24)
    drop = ("timings", "cpu_timings", "wall_time_s", "cpu_time_s", "out_dir", "scenes_cached")
    assert {k: v for k, v in summary.items() if k not in drop} == \
        {k: v for k, v in first.items() if k not in drop}
    for name in ["table1_ssc_per_seed.csv", "table2_cp.csv", "table2_class_coverage.csv"]:
        assert (tmp_path / name).read_bytes() == (quick_run / name).read_bytes()
    assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == before


# -- the summary's schema ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_summary(quick_run):
    return json.loads((quick_run / "summary.json").read_text()), quick_run


def _finite(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def test_summary_schema_has_both_families_with_their_tables(small_summary):
    summary, _ = small_summary
    assert summary["config"]["n_val"] == 24 and summary["n_table1"] == 6
    assert summary["split_seeds"] == [0, 1] and len(summary["split_seeds"]) >= 2
    assert list(summary["families"]) == ["default", "voxformer-like"]
    for family, record in summary["families"].items():
        assert set(record["table1"]) == ({"base", "pgc", "pss", "depth-up"}
                                         if family == "default" else {"base", "depth-up"})
        for metric in ("IoU", "mIoU", "Precision", "Recall"):
            assert _finite(record["table1"]["base"][metric])
        for key in ("base/SCP", "base/CCCP", "base/HCP", "base/HCP paper", "depth-up/HCP",
                    "depth-up/HCP*"):
            for field in ("CovGap", "CovGap_std", "AvgSize", "AvgSize_std"):
                assert _finite(record["table2"][key][field]), (family, key, field)
        for key in ("base/SCP", "base/CCCP", "base/HCP", "base/HCP paper"):
            for field in ("CovGap", "CovGap_std", "AvgSize", "AvgSize_std"):
                assert _finite(record["voxel_split"][key][field]), (family, key, field)
        for split in ("scene", "voxel"):
            assert 0 < record["table2_floor"][split]["CovGap"] < 1
        assert 0 <= record["headroom"]["cccp_mass_outside_gate"] <= 1
        assert 0 <= record["headroom"]["cccp_mass_unattainable"] <= 1
        assert isinstance(record["headroom"]["unattainable_classes"], dict)
        profile = record["reference_profile"]
        if family == "voxformer-like":
            assert set(profile) == {"IoU", "mIoU", "Precision", "Recall"}
            assert all(isinstance(entry["inside"], bool) for entry in profile.values())
        else:
            assert profile is None
        claim = summary["figure4"][family]
        assert claim == record["figure4"]
        for field in ("person_recall_gain_pct", "iou_change_pct", "iou_argmax", "iou_gate"):
            assert _finite(claim[field]), field
    assert summary["table2"] == summary["families"]["default"]["table2"]
    assert summary["table1"] == summary["families"]["default"]["table1"]
    for key in ("risk", "tree"):
        assert list(summary[key]) == ["default", "voxformer-like"], key
    for family in summary["families"]:
        person = summary["risk"][family]["classes"]["person"]
        assert person["voxel_gate"]["status"] == "ok"
        assert 0 <= person["voxel_gate"]["all_scans"]["mean"] <= 1
        # 7 calibration scenes cannot certify α_o = 0.1 < 1/(7 + 1): risk control says so
        assert person["risk_control"]["status"] == "refused"
        assert person["risk_control"]["min_alpha"] == pytest.approx(1 / 8)
        over = summary["risk"][family]["over_splits"]  # every split seed, the first included
        assert over["n_splits"] == len(summary["split_seeds"])
        gate = over["classes"]["person"]["voxel_gate"]
        assert gate["n_ok"] == over["n_splits"]
        assert 0 <= gate["mean_miss_rate"]["mean"] <= 1 and _finite(gate["mean_miss_rate"]["std"])
        assert summary["tree"][family]["status"] == "ok"
        assert 0 <= summary["tree"][family]["methods"]["HCP tree"]["answers"]["internal"] <= 1


def test_summary_section_states_the_numbers_of_the_tables(small_summary):
    summary, out = small_summary
    report = (out / "report.md").read_text()
    head = report.split("\n## Summary\n", 1)[1].split("\n## ", 1)[0]
    for family, record in summary["families"].items():
        cccp = record["table2"]["base/CCCP"]
        assert f"{cccp['CovGap']:.3f} ± {cccp['CovGap_std']:.3f}" in head
        assert f"headroom {record['headroom']['cccp_mass_outside_gate']:.3f}" in head
        assert f"**{family}" in head
    assert "+45 % person occupied recall" in head
    assert "**Per-scan" in head and "**Label tree**" in head


# -- the shipped weights ----------------------------------------------------------------------
def test_shipped_weights_are_small_plain_state_dicts_with_their_provenance():
    folder = default_weights_dir()
    meta = json.loads((folder / "weights.json").read_text())
    assert total_size_mib(folder) <= 20
    config = TrainConfig.from_dict(meta["config"])
    assert len(config.seeds) >= 3
    assert len(meta["commit"]) == 40 and meta["command"].startswith("hcp demo train")
    for name in meta["files"]:
        state = torch.load(folder / name, weights_only=True)
        assert all(isinstance(v, torch.Tensor) for v in state.values()), name
    for seed in config.seeds:
        for variant in ("base", "pgc", "pss", "depth-up"):
            assert network_file(seed, variant) in meta["files"]
    losses = json.loads((folder / "losses.json").read_text())
    assert len(losses[f"seed{config.seeds[0]}/base"]) == config.steps


def test_shipped_weights_are_package_data():
    text = (Path(__file__).parents[2] / "pyproject.toml").read_text()
    section = text.split("[tool.setuptools.package-data]", 1)[1].split("\n[", 1)[0]
    line = next(row for row in section.splitlines() if row.startswith('"hcp.demo"'))
    for pattern in ("weights/*.pt", "weights/*.json", "report_templates.md"):
        assert f'"{pattern}"' in line, pattern


def test_a_changed_weight_file_is_refused(tmp_path):
    folder = default_weights_dir()
    for path in folder.iterdir():
        if path.is_file():  # the other families' subfolders are not this family's files
            (tmp_path / path.name).write_bytes(path.read_bytes())
    meta = json.loads((folder / "weights.json").read_text())
    name = next(n for n in meta["files"] if n != "sigma_head.pt")
    state = torch.load(tmp_path / name, weights_only=True)
    key = next(k for k, v in state.items() if v.is_floating_point())
    state[key] = state[key] + 1
    torch.save(state, tmp_path / name)
    with pytest.raises(ValueError, match="SHA-256"):
        load_weights(tmp_path)


# -- training from scratch --------------------------------------------------------------------
def _tiny_training() -> TrainConfig:
    return TrainConfig(seeds=(3,), n_train=4, steps=3, batch=2, std_head_epochs=1,
                       std_head_batch=4, image_channels=4, depth_channels=2, hidden_channels=4)


def test_training_writes_loadable_weights_independent_of_jobs(tmp_path, monkeypatch):
    """`hcp demo train` with 1 and with 2 processes: the same weights, readable back."""
    from hcp.demo import training

    # The commit and its dirtiness are read before any file is written, so training into a
    # folder of the checkout does not mark the record dirty.
    monkeypatch.setattr(training, "git_commit", lambda: {
        "commit": "abc", "dirty": (tmp_path / "one").exists()
        and any((tmp_path / "one").iterdir())})
    config = _tiny_training()
    one = train_weights(tmp_path / "one", config, jobs=1, progress=False, command="test")
    two = train_weights(tmp_path / "two", config, jobs=2, progress=False, command="test")
    assert one["files"] == two["files"]
    assert one["config"] == config.as_dict() and one["command"] == "test"
    assert (one["commit"], one["dirty"]) == ("abc", False)
    assert one["world"] == training.world_fingerprint()
    weights = load_weights(tmp_path / "one")
    assert sorted(weights.networks) == [(3, v) for v in sorted(["base", "pgc", "pss",
                                                                "depth-up"])]
    assert len(weights.losses["seed3/pss"]) == 3
    log = (tmp_path / "one" / "train.log").read_text()
    assert "seed 3 depth-up" in log and "done in" in log


# -- settings and helpers ---------------------------------------------------------------------
@pytest.mark.parametrize("change, message", [
    ({"n_val": 1}, "n_val"), ({"calibration_fraction": 1.0}, "calibration_fraction"),
    ({"threads": 0}, "threads"), ({"scale": 1.2}, "scale"),
    ({"recall_targets": (0.0, 0.5)}, "recall_targets"), ({"ranges": (-1.0,)}, "ranges"),
    ({"occupied_alpha_rule": "half"}, "occupied_alpha_rule"),
    ({"n_table1": 30, "n_val": 20}, "n_table1"), ({"split_seeds": ()}, "split_seeds"),
    ({"split_seeds": (0, 0)}, "split_seeds"), ({"split_seeds": (-1,)}, "split_seeds"),
    ({"families": ("default", "other")}, "families"), ({"families": ()}, "families"),
    ({"floor_draws": 0}, "floor_draws"),
])
def test_demo_config_rejects_bad_settings(change, message):
    with pytest.raises(ValueError, match=message):
        DemoConfig(**change)


@pytest.mark.parametrize("change, message", [
    ({"n_train": 0}, "n_train"), ({"crop_size": 30}, "crop_size"), ({"seeds": ()}, "seeds"),
    ({"seeds": (1, 1)}, "seeds"), ({"seeds": (-1,)}, "seeds"), ({"batch": 0}, "batch"),
    ({"voxel_size": 0.0}, "voxel_size"),
])
def test_train_config_rejects_bad_settings(change, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**change)


def test_train_config_round_trips_through_a_dict():
    config = TrainConfig(seeds=(4, 2), steps=7)
    assert TrainConfig.from_dict(json.loads(json.dumps(config.as_dict()))) == config
    with pytest.raises(ValueError, match="unknown"):
        TrainConfig.from_dict({**config.as_dict(), "colour": 1})


def test_frame_seeds_are_distinct_and_prefix_stable():
    train, val = frame_seeds(3, 20, 10)
    assert len(set(train.tolist()) | set(val.tolist())) == 30
    longer_train, longer_val = frame_seeds(3, 25, 40)
    assert longer_train[:20].tolist() == train.tolist()
    assert longer_val[:10].tolist() == val.tolist()
    assert not set(frame_seeds(4, 5, 5)[0].tolist()) & set(train.tolist())


def test_split_scenes_is_a_partition():
    cal, test = split_scenes(20, 0.3, seed=4)
    assert len(cal) == 6 and len(test) == 14
    assert sorted(np.concatenate([cal, test]).tolist()) == list(range(20))


def test_split_scenes_rejects_an_empty_side():
    with pytest.raises(ValueError, match="calibration_fraction"):
        split_scenes(2, 0.1, seed=0)


def test_range_mask_is_voxformers_crop():
    mask = range_mask((64, 64, 8), 12.8, 0.8)
    expected = np.zeros((64, 64, 8), dtype=bool)
    for i in range(64):
        for j in range(64):
            if i < 16 and 24 <= j < 40:
                expected[i, j] = True
    assert np.array_equal(mask, expected)
    assert range_mask((64, 64, 8), 51.2, 0.8).all()


def test_scp_alpha_averages_over_every_class_of_the_calibration_rows():
    alpha = np.array([0.01, 0.3, 0.5])
    labels = np.array([0] * 8 + [1, 2])
    assert scp_alpha(np.pad(alpha, (0, 17), constant_values=0.5), labels) == \
        pytest.approx((8 * 0.01 + 0.3 + 0.5) / 10)


def test_non_vacuous_classes_are_those_the_argmax_gets_right_sometimes():
    probabilities = np.full((4, 20), 0.01)
    probabilities[:, 0] = 0.81
    probabilities[1, [0, 3]] = [0.11, 0.71]  # class 3 predicted on its row
    labels = np.array([0, 3, 5, 0])            # class 5 never predicted
    assert non_vacuous_classes(probabilities, labels) == [3]


def test_coverage_gap_over_uses_only_the_named_classes_present():
    table = pd.DataFrame({"support": [5, 10, 0, 4], "coverage": [1.0, 0.5, np.nan, 0.9],
                          "target_coverage": [0.9, 0.9, 0.9, 0.8]})
    assert coverage_gap_over(table, [1, 2, 3]) == pytest.approx((0.4 + 0.1) / 2)


def test_mean_std_table_uses_the_sample_std():
    frame = pd.DataFrame({"m": ["a", "a", "a"], "x": [1.0, 2.0, 3.0]})
    assert mean_std_table(frame, "m", ["x"], 2)["x"].tolist() == ["2.00 ± 1.00"]


def test_voxel_projection_matches_a_per_voxel_pinhole_reference():
    config = TrainConfig(downscale=16)
    projection = voxel_projection(config)
    camera = projection.camera
    shape = grid_shape_of(config.voxel_size)
    rng = np.random.default_rng(0)
    picks = rng.integers(0, np.prod(shape), size=300)
    grid = projection.sample_grid[0, 0].numpy()
    for flat in picks:
        i, j, k = np.unravel_index(flat, shape)
        # grid frame (x forward, y left, z up) -> camera (x right, y down, z forward)
        x = 0.0 + (i + 0.5) * config.voxel_size
        y = -25.6 + (j + 0.5) * config.voxel_size
        z = -2.0 + (k + 0.5) * config.voxel_size
        cam = (-y, -z, x)
        u = camera.fx * cam[0] / cam[2] + camera.cx
        v = camera.fy * cam[1] / cam[2] + camera.cy
        inside = 0 <= u <= camera.width - 1 and 0 <= v <= camera.height - 1
        assert bool(projection.in_view[flat]) == inside
        if inside:
            assert grid[flat, 0] == pytest.approx(2 * u / (camera.width - 1) - 1, abs=1e-5)
            assert grid[flat, 1] == pytest.approx(2 * v / (camera.height - 1) - 1, abs=1e-5)
        assert projection.position[0].reshape(-1)[flat] == pytest.approx(x / 20.0, abs=1e-6)


def test_bird_eye_matches_a_column_loop():
    rng = np.random.default_rng(1)
    labels = rng.choice([0, 0, 0, 9, 13, 255], size=(5, 4, 6)).astype(np.uint8)
    labels[0, 0] = 255
    picture = bird_eye(labels)
    expected = np.zeros((5, 4, 3), dtype=np.float32)
    for i in range(5):
        for j in range(4):
            column = labels[i, j]
            if (column == 255).all():
                expected[i, j] = 0.5
                continue
            top = 0
            for value in column:  # the last occupied value going up
                if 0 < value < 255:
                    top = value
            expected[i, j] = CLASS_COLORS[top]
    assert np.array_equal(picture, expected[::-1, ::-1])


def test_class_weights_follow_inverse_log_counts():
    labels = np.array([0] * 50 + [1] * 5 + [255] * 7)
    weights = class_weights(labels, 3, "inverse-log").numpy()
    assert weights == pytest.approx([1 / math.log(50 + math.e), 1 / math.log(5 + math.e), 1.0])


def test_class_weights_inverse_sqrt_relative_to_the_largest_class_capped():
    labels = np.array([1] * 900 + [0] * 100 + [2] * 1 + [255] * 3)
    weights = class_weights(labels, 4).numpy()  # class 3 has no voxel: the cap
    expected = [math.sqrt(900 / 100), 1.0, min(math.sqrt(900), 50.0), 50.0]
    assert weights == pytest.approx(expected)
    assert weights.dtype == np.float32


def test_class_weights_rejects_an_unknown_rule():
    with pytest.raises(ValueError, match="rule: expected one of"):
        class_weights(np.array([0, 1]), 2, "inverse")
    with pytest.raises(ValueError, match="class_weighting"):
        TrainConfig(class_weighting="inverse")


def test_markdown_table_formats_cells():
    table = pd.DataFrame({"name": ["a"], "x": [float("nan")], "flag": [False]})
    assert markdown_table(table) == "| name | x | flag |\n|---|---|---|\n| a | – |  |"


def _status(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exit_:  # argparse's own exit
        return exit_.code


def test_cli_rejects_zero_threads(tmp_path, capsys):
    assert _status(["demo", "--out", str(tmp_path), "--threads", "0"]) == 2
    assert "--threads" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--n-val", "1"], "--n-val"), (["--split-seeds", "2", "2"], "--split-seeds"),
    (["--families", "nope"], "--families"), (["--n-val", "10", "--n-table1", "11"],
                                             "--n-table1"),
    (["--split-seeds", "x"], "--split-seeds"),
])
def test_cli_rejects_bad_demo_settings(tmp_path, capsys, argv, message):
    assert _status(["demo", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "report.md").exists()


def test_cli_help_lists_the_new_options(capsys):
    assert _status(["demo", "--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: hcp demo --out DIR [--quick]")
    for option in ("--no-cache", "--families", "--n-val", "--n-table1", "--split-seeds"):
        assert option in text, option


def test_cli_requires_out(capsys):
    assert _status(["demo"]) == 2
    assert "--out" in capsys.readouterr().err
    assert _status(["demo", "train"]) == 2
    assert "--out" in capsys.readouterr().err
