"""End-to-end demo: the --quick run's report, HCP's coverage in it, determinism, helpers."""

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from hcp.demo import quick_config, run_demo
from hcp.demo.__main__ import main
from hcp.demo.data import frame_seeds, grid_shape_of, voxel_projection
from hcp.demo.evaluation import split_scenes
from hcp.demo.figures import bird_eye
from hcp.demo.network import class_weights
from hcp.demo.report import markdown_table
from hcp.occ.synthetic import CLASS_COLORS

TABLES = ["table1_ssc.csv", "table2_cp.csv", "table2_class_coverage.csv", "table2_alpha.csv",
          "table2_voxel_split_coverage.csv",
          "fig4_tradeoff.csv", "fig5_scale_sweep.csv", "sigma_head.csv"]
FIGURES = ["fig4_tradeoff.png", "fig4_tradeoff_depth_up.png", "fig5_scale_sweep.png",
           "fig_scene.png", "fig_training.png"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """The --quick demo through the command line (one thread: stable on a shared machine)."""
    out = tmp_path_factory.mktemp("demo_quick")
    assert main(["--out", str(out), "--quick", "--seed", "0", "--threads", "1",
                 "--no-progress"]) == 0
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
    for heading in ["Table 1 analogue", "Table 2 analogue", "Figure 4 analogue",
                    "Figure 5 analogue", "One test scene", "seed **0**"]:
        assert heading in report, heading


def test_quick_run_tables_hold_all_models_and_methods(quick_run):
    ssc = pd.read_csv(quick_run / "table1_ssc.csv")
    assert ssc["model"].tolist() == ["base", "pgc", "pss", "depth-up"]
    assert ssc[["PGC", "PSS"]].values.tolist() == [[False, False], [True, False],
                                                    [False, True], [True, True]]
    assert ((ssc[["IoU", "Precision", "Recall", "mIoU"]] >= 0) &
            (ssc[["IoU", "Precision", "Recall", "mIoU"]] <= 100)).all().all()
    cp = pd.read_csv(quick_run / "table2_cp.csv")
    assert list(zip(cp["model"], cp["method"], strict=True)) == [
        ("base", "SCP"), ("base", "CCCP"), ("base", "HCP"), ("depth-up", "HCP*"),
        ("depth-up", "SCP"), ("depth-up", "CCCP"), ("depth-up", "HCP")]
    sweep = pd.read_csv(quick_run / "fig5_scale_sweep.csv")
    assert sorted(set(sweep["scale"])) == [0.86, 0.89, 0.92, 0.95, 0.98]
    assert set(sweep["method"]) == {"SCP", "CCCP", "HCP"}
    tradeoff = pd.read_csv(quick_run / "fig4_tradeoff.csv")
    assert set(tradeoff["score"]) == {"kl", "lac", "occupied"}
    assert set(tradeoff["rare_class"]) <= {"person", "bicyclist"}
    assert len(set(tradeoff["rare_class"])) >= 1


def test_quick_run_hcp_meets_class_targets(quick_run):
    """On exchangeable (voxel-split) calibration and test rows, HCP's coverage of every class
    with enough voxels and an attainable target is at least its target minus three standard
    errors (binomial on the test voxels plus the spread of the calibration quantile).

    The report's scene split is not checked this way: voxels of one scene are correlated, and
    with a handful of scenes its coverage legitimately scatters beyond a binomial tolerance.
    """
    coverage = pd.read_csv(quick_run / "table2_voxel_split_coverage.csv")
    hcp = coverage[(coverage["method"] == "HCP") & (coverage["class_id"] > 0)]
    checked = hcp[(hcp["support"] >= 30) & (hcp["calibration_support"] >= 30)
                  & (hcp["semantic_alpha"] > 0)]
    assert len(checked) >= 5
    target = checked["target_coverage"].to_numpy()
    n_test = checked["support"].to_numpy()
    n_cal = checked["calibration_support"].to_numpy()
    tolerance = 3 * np.sqrt(target * (1 - target) * (1 / n_test + 1 / n_cal))
    short = checked[checked["coverage"].to_numpy() < target - tolerance - 1e-12]
    assert short.empty, short[["model", "method", "class", "support", "target_coverage",
                               "coverage"]].to_string()


def test_quick_run_summary_matches_tables(quick_run):
    summary = json.loads((quick_run / "summary.json").read_text())
    ssc = pd.read_csv(quick_run / "table1_ssc.csv").set_index("model")
    for model, row in summary["table1"].items():
        assert math.isclose(row["mIoU"], ssc.loc[model, "mIoU"], rel_tol=1e-9)
    assert summary["config"]["quick"] is True
    assert summary["config"]["seed"] == 0


def _without_timings(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in ("timings", "wall_time_s", "out_dir")}


def test_same_seed_gives_identical_numbers(tmp_path):
    """A miniature run (every stage, few frames and steps) twice: the same numbers; torch's
    thread count and determinism flag are restored afterwards."""
    before = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    config = quick_config(seed=5).replace(n_train=4, n_val=12, steps=6, std_head_epochs=2,
                                          threads=1, scales=(0.86, 0.98),
                                          recall_targets=(0.3, 0.6))
    first = run_demo(tmp_path / "a", config=config, progress=False)
    second = run_demo(tmp_path / "b", config=config, progress=False)
    assert _without_timings(first) == _without_timings(second)
    for name in ["table1_ssc.csv", "table2_cp.csv", "table2_class_coverage.csv"]:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == before


@pytest.mark.parametrize("change, message", [
    ({"n_val": 1}, "n_val"), ({"n_train": 0}, "n_train"), ({"calibration_fraction": 1.0},
    "calibration_fraction"), ({"crop_size": 30}, "crop_size"), ({"threads": 0}, "threads"),
    ({"scale": 1.2}, "scale"), ({"recall_targets": (0.0, 0.5)}, "recall_targets"),
    ({"steps": 0}, "steps"),
])
def test_config_rejects_bad_settings(change, message):
    with pytest.raises(ValueError, match=message):
        quick_config().replace(**change)


# --------------------------------------------------------------------------- helpers


def test_frame_seeds_are_distinct_and_reproducible():
    train, val = frame_seeds(3, 20, 10)
    assert len(set(train.tolist()) | set(val.tolist())) == 30
    again = frame_seeds(3, 20, 10)
    assert train.tolist() == again[0].tolist() and val.tolist() == again[1].tolist()


def test_split_scenes_is_a_partition():
    cal, test = split_scenes(20, 0.3, seed=4)
    assert len(cal) == 6 and len(test) == 14
    assert sorted(np.concatenate([cal, test]).tolist()) == list(range(20))


def test_split_scenes_rejects_an_empty_side():
    with pytest.raises(ValueError, match="calibration_fraction"):
        split_scenes(2, 0.1, seed=0)


def test_voxel_projection_matches_a_per_voxel_pinhole_reference():
    config = quick_config().replace(downscale=16)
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
    weights = class_weights(labels, 3).numpy()
    assert weights == pytest.approx([1 / math.log(50 + math.e), 1 / math.log(5 + math.e), 1.0])


def test_markdown_table_formats_cells():
    table = pd.DataFrame({"name": ["a"], "x": [float("nan")], "flag": [False]})
    assert markdown_table(table) == "| name | x | flag |\n|---|---|---|\n| a | – |  |"


def test_cli_rejects_zero_threads(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--threads", "0"])
    assert "--threads" in capsys.readouterr().err


def test_cli_requires_out(capsys):
    with pytest.raises(SystemExit):
        main([])
    assert "--out" in capsys.readouterr().err
