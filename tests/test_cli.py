"""The ``hcp`` command line, end to end on small synthetic scans, against in-memory references."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import hcp
from hcp import metrics
from hcp.alpha import marginal_alpha, scaled_error_alpha
from hcp.cli import main, sidecar_path
from hcp.occ import SSCMetrics, grid_to_rows, unpack_sets
from hcp.occ.datasets import nuscenes, semantickitti
from hcp.occ.datasets.model_outputs import read_probabilities

K = 6
GRID = (8, 8, 4)
RARE = [4, 5]
CLASS_P = np.array([0.55, 0.2, 0.1, 0.07, 0.04, 0.04])
N_SCANS = 5


def _synthetic_scan(rng: np.random.Generator, n_classes: int, grid: tuple[int, ...],
                    class_p: np.ndarray, dtype=np.float32):
    """A probability volume that leans towards the true label, and the labels (some 255)."""
    labels = rng.choice(n_classes, size=grid, p=class_p).astype(np.uint8)
    concentration = np.ones(n_classes)
    probs = rng.dirichlet(concentration, size=grid) * 0.6
    one_hot = np.eye(n_classes)[labels]
    probs = probs + 0.4 * one_hot
    probs = probs / probs.sum(axis=-1, keepdims=True)
    labels[rng.random(grid) < 0.05] = 255
    return np.moveaxis(probs, -1, 0).astype(dtype), labels


@pytest.fixture(scope="module")
def npy_data(tmp_path_factory):
    """Five (6, 8, 8, 4) float32 scans as .npy probabilities and .npy labels."""
    root = tmp_path_factory.mktemp("npy")
    rng = np.random.default_rng(7)
    (root / "probs").mkdir()
    (root / "labels").mkdir()
    scans = []
    for index in range(N_SCANS):
        probs, labels = _synthetic_scan(rng, K, GRID, CLASS_P)
        scan_id = f"{index:06d}"
        np.save(root / "probs" / f"{scan_id}.npy", probs)
        np.save(root / "labels" / f"{scan_id}.npy", labels)
        scans.append((scan_id, probs, labels))
    return root, scans


def _all_rows(scans):
    parts = [grid_to_rows(probs, labels) for _, probs, labels in scans]
    return (np.concatenate([part.rows for part in parts]),
            np.concatenate([part.labels for part in parts]).astype(np.int64))


def _method_options(method: str) -> list[str]:
    return ["--rare-classes", "4,5"] if method == "hcp" else []


def _reference_model(method: str, alpha):
    if method == "scp":
        return hcp.SplitConformalClassifier(alpha=alpha)
    if method == "cccp":
        return hcp.ClassConditionalConformalClassifier(alpha=alpha)
    return hcp.HierarchicalConformalClassifier(alpha=alpha, rare_classes=RARE,
                                               occupied_alpha=0.1, empty_class=0)


def _run(argv, capsys):
    status = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize("method", ["scp", "cccp", "hcp"])
@pytest.mark.parametrize("level", [("--alpha", "0.1"), ("--lambda", "0.9")])
def test_calibrate_predict_evaluate_match_in_memory(npy_data, tmp_path, capsys, method, level):
    root, scans = npy_data
    calib = tmp_path / "calib.json"
    status, _, err = _run(
        ["calibrate", "--probs", root / "probs", "--labels", root / "labels", "--format", "npy",
         "--method", method, *level, *_method_options(method), "--out", calib, "--quiet"],
        capsys,
    )
    assert status == 0, err
    P, y = _all_rows(scans)

    # α as the paper's λ protocol computes it on all rows at once.
    if level[0] == "--alpha":
        targets = np.full(K, 0.1)
        fit_alpha = 0.1
    else:
        targets = scaled_error_alpha(P, y, scale=0.9)
        fit_alpha = marginal_alpha(targets, y, K) if method == "scp" else targets
    reference = _reference_model(method, fit_alpha).fit(P, y)
    assert json.loads(calib.read_text()) == json.loads(reference.to_json())

    config = json.loads(sidecar_path(calib).read_text())
    assert config["method"] == method and config["n_scans"] == N_SCANS
    assert config["n_calibration_rows"] == y.shape[0]
    expected_targets = targets.copy()
    if method == "hcp":
        expected_targets[0] = np.nan
    recorded = np.array([np.nan if v is None else v for v in config["target_alpha"]])
    np.testing.assert_array_equal(recorded, expected_targets)
    if level[0] == "--lambda":
        assert config["alpha_protocol"]["kind"] == "lambda"
        assert config["alpha_protocol"]["class_support"] == np.bincount(y, minlength=K).tolist()
        if method == "scp":
            assert config["alpha_protocol"]["scp_alpha"] == fit_alpha
    if method == "hcp":
        recorded_occ = [np.nan if v is None else v for v in config["hcp"]["occupied_alpha"]]
        np.testing.assert_array_equal(recorded_occ, reference.occupied_alpha_)

    # predict: packed grids unpack to predict_set on every voxel.
    sets_dir = tmp_path / "sets"
    status, _, err = _run(["predict", "--calibration", calib, "--probs", root / "probs",
                           "--out", sets_dir, "--quiet"], capsys)
    assert status == 0, err
    for scan_id, probs, _ in scans:
        voxel_rows = probs.reshape(K, -1).T
        packed = np.load(sets_dir / f"{scan_id}_sets.npy")
        assert packed.dtype == np.uint32 and packed.shape == GRID
        expected = reference.predict_set(voxel_rows).reshape(*GRID, K)
        np.testing.assert_array_equal(unpack_sets(packed, K), expected)
        occupied_path = sets_dir / f"{scan_id}_occupied.npy"
        if method == "hcp":
            np.testing.assert_array_equal(np.load(occupied_path),
                                          reference.predict_occupied(voxel_rows).reshape(GRID))
        else:
            assert not occupied_path.exists()

    # evaluate: the streamed numbers equal hcp.metrics on all rows concatenated.
    out_json, out_csv = tmp_path / "eval.json", tmp_path / "eval.csv"
    status, out, err = _run(["evaluate", "--calibration", calib, "--probs", root / "probs",
                             "--labels", root / "labels", "--json", out_json, "--csv", out_csv,
                             "--quiet"], capsys)
    assert status == 0, err
    assert out == "" and err == ""  # --quiet: nothing on success
    report = json.loads(out_json.read_text())
    summary = report["summary"]
    sets = reference.predict_set(P)
    assert summary["coverage_gap"] == metrics.coverage_gap(sets, y, expected_targets, 0)
    assert summary["average_set_size"] == metrics.average_set_size(sets, 0)
    assert summary["coverage"] == metrics.coverage(sets, y)
    assert summary["n_voxels"] == y.shape[0]
    classes = report["classes"]
    np.testing.assert_array_equal(
        [np.nan if v is None else v for v in classes["coverage"]],
        metrics.class_coverage(sets, y))
    ssc = SSCMetrics(K, empty_class=0)
    ssc.update(np.argmax(P, axis=1), y)
    ssc_expected = ssc.compute()
    for key in ("iou", "precision", "recall", "miou"):
        assert summary["ssc"][key] == float(ssc_expected[key])
    if method == "hcp":
        occupied = reference.predict_occupied(P)
        # The empty class has no occupied recall: its "called occupied" share is the
        # geometric decision's false-positive rate, reported as that.
        expected_recall = metrics.occupied_recall(occupied, y, K)
        expected_recall[0] = np.nan
        np.testing.assert_array_equal(
            [np.nan if v is None else v for v in classes["occupied_recall"]], expected_recall)
        truly = y != 0
        tp = int(np.sum(occupied & truly))
        fp = int(np.sum(occupied & ~truly))
        fn = int(np.sum(~occupied & truly))
        assert summary["hcp_geometry"]["iou"] == tp / (tp + fp + fn)
        assert summary["hcp_geometry"]["recall"] == tp / (tp + fn)
        assert summary["hcp_geometry"]["false_positive_rate"] == fp / np.sum(~truly)
        assert summary["hcp_geometry"]["false_positive_rate"] == (
            metrics.occupied_recall(occupied, y, K)[0])
    else:
        assert "occupied_recall" not in classes and "hcp_geometry" not in summary
    table = pd.read_csv(out_csv)
    assert len(table) == K and table["support"].tolist() == np.bincount(y, minlength=K).tolist()


def test_logits_npz_are_softmaxed(tmp_path, capsys):
    rng = np.random.default_rng(3)
    (tmp_path / "probs").mkdir()
    (tmp_path / "labels").mkdir()
    rows, labels_all = [], []
    for index in range(3):
        logits = rng.normal(size=(K, *GRID)).astype(np.float32)
        labels = rng.choice(K, size=GRID, p=CLASS_P).astype(np.uint8)
        np.savez(tmp_path / "probs" / f"{index}.npz", logits=logits)
        np.save(tmp_path / "labels" / f"{index}.npy", labels)
        part = grid_to_rows(read_probabilities(tmp_path / "probs" / f"{index}.npz"), labels)
        rows.append(part.rows)
        labels_all.append(part.labels)
    calib = tmp_path / "c.json"
    status, _, err = _run(["calibrate", "--probs", tmp_path / "probs", "--labels",
                           tmp_path / "labels", "--format", "npy", "--method", "cccp",
                           "--alpha", "0.2", "--out", calib, "--quiet"], capsys)
    assert status == 0, err
    reference = hcp.ClassConditionalConformalClassifier(alpha=0.2).fit(
        np.concatenate(rows), np.concatenate(labels_all))
    assert json.loads(calib.read_text()) == json.loads(reference.to_json())


def test_semantickitti_files_end_to_end(tmp_path, capsys):
    """Two full 256 x 256 x 32 scans, float16, labels written as SemanticKITTI .label files.

    An ``.invalid`` file beside each label leaves a 32 x 32 x 8 block observed, so
    calibration reads the whole files but keeps few rows.
    """
    rng = np.random.default_rng(11)
    n_classes = semantickitti.N_CLASSES
    class_p = np.full(n_classes, 0.2 / (n_classes - 1))
    class_p[0] = 0.8
    (tmp_path / "probs").mkdir()
    (tmp_path / "voxels").mkdir()
    block = (slice(0, 32), slice(0, 32), slice(0, 8))
    kept_rows, kept_labels = [], []
    for scan_id in ("000000", "000005"):
        small_probs, small_labels = _synthetic_scan(rng, n_classes, (32, 32, 8), class_p,
                                                    dtype=np.float16)
        probs = np.zeros((n_classes, *semantickitti.GRID_SHAPE), dtype=np.float16)
        probs[0] = 1.0
        probs[(slice(None), *block)] = small_probs
        labels = np.zeros(semantickitti.GRID_SHAPE, dtype=np.uint8)
        labels[block] = small_labels
        invalid = np.ones(semantickitti.GRID_SHAPE, dtype=bool)
        invalid[block] = False
        np.save(tmp_path / "probs" / f"{scan_id}.npy", probs)
        semantickitti.write_labels(tmp_path / "voxels" / f"{scan_id}.label",
                                   semantickitti.raw_ids_from_labels(labels))
        semantickitti.write_mask(tmp_path / "voxels" / f"{scan_id}.invalid", invalid)
        part = grid_to_rows(small_probs, small_labels)
        kept_rows.append(part.rows)
        kept_labels.append(part.labels)
    P, y = np.concatenate(kept_rows), np.concatenate(kept_labels).astype(np.int64)
    calib = tmp_path / "hcp.json"
    status, _, err = _run(["calibrate", "--probs", tmp_path / "probs", "--labels",
                           tmp_path / "voxels", "--format", "semantickitti", "--method", "hcp",
                           "--lambda", "0.86", "--rare-classes", "person,bicyclist",
                           "--out", calib, "--quiet"], capsys)
    assert status == 0, err
    targets = scaled_error_alpha(P, y, scale=0.86)
    reference = hcp.HierarchicalConformalClassifier(
        alpha=targets, rare_classes=[6, 7], occupied_alpha=0.1).fit(P, y)
    assert json.loads(calib.read_text()) == json.loads(reference.to_json())
    out_json = tmp_path / "eval.json"
    status, out, err = _run(["evaluate", "--calibration", calib, "--probs", tmp_path / "probs",
                             "--labels", tmp_path / "voxels", "--json", out_json], capsys)
    assert status == 0, err
    assert "person" in out and "CovGap" in out and "mIoU" in out
    assert "false-positive rate" in out and "(empty voxels called occupied)" in out
    rows = [line.split() for line in out.splitlines()]
    header = next(row for row in rows if row[:2] == ["class", "name"])
    empty_row = next(row for row in rows if row[:2] == ["0", "empty"])
    assert empty_row[header.index("occupied_recall")] == "-"
    summary = json.loads(out_json.read_text())["summary"]
    sets = reference.predict_set(P)
    targets[0] = np.nan
    assert summary["coverage_gap"] == metrics.coverage_gap(sets, y, targets, 0)
    assert summary["average_set_size"] == metrics.average_set_size(sets, 0)


def test_warnings_become_one_line(npy_data, tmp_path, capsys):
    """An unattainable HCP target (α_o ≥ α) is reported as a one-line warning."""
    root, _ = npy_data
    status, _, err = _run(["calibrate", "--probs", root / "probs", "--labels", root / "labels",
                           "--format", "npy", "--method", "hcp", "--alpha", "0.05",
                           "--rare-classes", "4", "--occupied-alpha", "0.5",
                           "--out", tmp_path / "c.json", "--quiet"], capsys)
    assert status == 0
    lines = err.strip().splitlines()
    assert lines and all(line.startswith("hcp calibrate: warning: class") for line in lines)


class _FakeConfig:
    """Stands in for DemoConfig / TrainConfig: records the settings it was given."""

    def __init__(self, **settings):
        self.settings = settings

    def replace(self, **changes):
        return _FakeConfig(**{**self.settings, **changes})


def test_demo_is_wired_to_run_demo(monkeypatch, tmp_path, capsys):
    calls = []
    fake = types.ModuleType("hcp.demo")
    fake.quick_config = lambda: _FakeConfig(preset="quick")
    fake.default_config = lambda: _FakeConfig(preset="default")
    fake.run_demo = lambda out_dir, **kwargs: calls.append(
        (out_dir, kwargs["config"].settings, kwargs["weights"], kwargs["progress"]))
    monkeypatch.setitem(sys.modules, "hcp.demo", fake)
    # the command checks that the pipeline imports; without this the test would depend on an
    # earlier test having imported the real one
    monkeypatch.setitem(sys.modules, "hcp.demo.pipeline", types.ModuleType("hcp.demo.pipeline"))
    status, _, _ = _run(["demo", "--out", tmp_path, "--quick", "--threads", "3", "--weights",
                         "w", "--occupied-alpha", "even", "--quiet"], capsys)
    assert status == 0
    assert calls == [(str(tmp_path), {"preset": "quick", "threads": 3,
                                      "occupied_alpha_rule": "even"}, "w", False)]


def test_demo_train_is_wired_to_train_families(monkeypatch, tmp_path, capsys):
    calls = []
    fake = types.ModuleType("hcp.demo")
    fake.train_families = lambda out_dir, families, **kwargs: calls.append(
        (out_dir, families, kwargs))
    monkeypatch.setitem(sys.modules, "hcp.demo", fake)
    # the command checks that the pipeline imports; without this the test would depend on an
    # earlier test having imported the real one
    monkeypatch.setitem(sys.modules, "hcp.demo.pipeline", types.ModuleType("hcp.demo.pipeline"))
    status, _, _ = _run(["demo", "train", "--out", tmp_path, "--seeds", "4", "5", "--jobs", "1",
                         "--steps", "7", "--quiet"], capsys)
    assert status == 0
    command = f"hcp demo train --out {tmp_path} --seeds 4 5 --jobs 1 --steps 7"
    assert calls == [(str(tmp_path), None,
                      {"jobs": 1, "progress": False, "command": command, "seeds": (4, 5),
                       "steps": 7})]
    calls.clear()
    status, _, _ = _run(["demo", "train", "--out", tmp_path, "--families", "voxformer-like",
                         "--quiet"], capsys)
    assert status == 0
    assert calls[0][1] == ["voxformer-like"]
    assert calls[0][2]["command"].endswith("--families voxformer-like")


def test_demo_missing_is_a_clear_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "hcp.demo", None)  # makes the import fail
    status, _, err = _run(["demo", "--out", tmp_path], capsys)
    assert status == 2
    assert err.count("\n") == 1 and "demo is not available" in err


def test_module_help_runs_as_a_subprocess():
    result = subprocess.run([sys.executable, "-m", "hcp", "--help"], capture_output=True,
                            text=True, timeout=60, check=False)
    assert result.returncode == 0
    for command in ("calibrate", "predict", "evaluate", "demo"):
        assert command in result.stdout


def test_help_does_not_import_torch():
    """``hcp --help`` (and every command's help) stays light: the demo's torch is not loaded."""
    code = ("import sys\n"
            "from hcp.cli import main\n"
            "for argv in ([], ['calibrate'], ['predict'], ['evaluate'], ['demo']):\n"
            "    assert main([*argv, '--help']) == 0\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60, check=False)
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("command", ["calibrate", "predict", "evaluate", "demo"])
def test_each_command_has_help_with_examples(command, capsys):
    status, out, _ = _run([command, "--help"], capsys)
    assert status == 0 and "examples:" in out and f"hcp {command}" in out


# -- bad input: exit status 2, one line on stderr, no traceback -------------------------------
def _calibrate_argv(root: Path, **changes) -> list:
    options = {"--probs": root / "probs", "--labels": root / "labels", "--format": "npy",
               "--method": "cccp", "--alpha": "0.1", "--out": root / "unused" / "c.json"}
    options.update(changes)
    argv: list = ["calibrate", "--quiet"]
    for key, value in options.items():
        if value is not None:
            argv += [key, value]
    return argv


def _assert_one_line_error(status: int, err: str, *fragments: str) -> None:
    assert status == 2
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err, err


def test_missing_probability_folder(npy_data, tmp_path, capsys):
    root, _ = npy_data
    status, _, err = _run(_calibrate_argv(root, **{"--probs": tmp_path / "nowhere"}), capsys)
    _assert_one_line_error(status, err, "--probs", "does not exist")


def test_missing_label_folder(npy_data, tmp_path, capsys):
    root, _ = npy_data
    status, _, err = _run(_calibrate_argv(root, **{"--labels": tmp_path / "nowhere"}), capsys)
    _assert_one_line_error(status, err, "--labels", "does not exist")


def test_mismatched_scan_ids_are_named(npy_data, tmp_path, capsys):
    root, scans = npy_data
    (tmp_path / "labels").mkdir()
    for scan_id, _, labels in scans[1:]:
        np.save(tmp_path / "labels" / f"{scan_id}.npy", labels)
    np.save(tmp_path / "labels" / "999999.npy", scans[0][2])
    status, _, err = _run(_calibrate_argv(root, **{"--labels": tmp_path / "labels"}), capsys)
    _assert_one_line_error(status, err, "without a label file ['000000']",
                           "without a probability file ['999999']")


@pytest.mark.parametrize("alpha", ["1.5", "0", "abc"])
def test_bad_alpha(npy_data, capsys, alpha):
    root, _ = npy_data
    status, _, err = _run(_calibrate_argv(root, **{"--alpha": alpha}), capsys)
    _assert_one_line_error(status, err, "--alpha")


def test_bad_lambda(npy_data, capsys):
    root, _ = npy_data
    argv = _calibrate_argv(root, **{"--alpha": None, "--lambda": "1.2"})
    status, _, err = _run(argv, capsys)
    _assert_one_line_error(status, err, "--lambda", "1.2")


def test_bad_occupied_alpha(npy_data, capsys):
    root, _ = npy_data
    argv = _calibrate_argv(root, **{"--method": "hcp", "--rare-classes": "4",
                                    "--occupied-alpha": "half"})
    status, _, err = _run(argv, capsys)
    _assert_one_line_error(status, err, "--occupied-alpha")


def test_hcp_needs_rare_classes(npy_data, capsys):
    root, _ = npy_data
    status, _, err = _run(_calibrate_argv(root, **{"--method": "hcp"}), capsys)
    _assert_one_line_error(status, err, "--rare-classes", "required")


def test_hcp_options_rejected_for_other_methods(npy_data, capsys):
    root, _ = npy_data
    status, _, err = _run(_calibrate_argv(root, **{"--rare-classes": "4"}), capsys)
    _assert_one_line_error(status, err, "--rare-classes", "only applies to --method hcp")


def test_unknown_rare_class_name(npy_data, capsys):
    root, _ = npy_data
    argv = _calibrate_argv(root, **{"--method": "hcp", "--rare-classes": "person"})
    status, _, err = _run(argv, capsys)
    _assert_one_line_error(status, err, "'person' is not a class")


def test_unknown_format(npy_data, capsys):
    root, _ = npy_data
    status, _, err = _run(_calibrate_argv(root, **{"--format": "waymo"}), capsys)
    _assert_one_line_error(status, err, "--format", "waymo")


def test_wrong_label_shape(npy_data, tmp_path, capsys):
    root, scans = npy_data
    (tmp_path / "labels").mkdir()
    for scan_id, _, labels in scans:
        np.save(tmp_path / "labels" / f"{scan_id}.npy", labels)
    np.save(tmp_path / "labels" / "000003.npy", scans[3][2][:, :, :3])
    status, _, err = _run(_calibrate_argv(root, **{"--labels": tmp_path / "labels"}), capsys)
    _assert_one_line_error(status, err, "scan 000003", "(8, 8, 4)", "(8, 8, 3)")


@pytest.mark.parametrize("engine", [[], ["--dask-local", "1"]], ids=["stream", "dask"])
def test_label_out_of_range(npy_data, tmp_path, capsys, engine):
    if engine:
        pytest.importorskip("distributed")
    root, scans = npy_data
    (tmp_path / "labels").mkdir()
    for scan_id, _, labels in scans:
        np.save(tmp_path / "labels" / f"{scan_id}.npy", labels)
    bad = scans[2][2].copy()
    bad[1, 2, 3] = 9
    np.save(tmp_path / "labels" / "000002.npy", bad)
    status, _, err = _run([*_calibrate_argv(root, **{"--labels": tmp_path / "labels"}),
                           *engine], capsys)
    # From a Dask worker too, the error is one line naming the scan and the voxel (streamed,
    # by its scan id).
    _assert_one_line_error(status, err, "scan 2" if engine else "scan 000002",
                           "value 9 at position (1, 2, 3)")


def test_predict_with_wrong_class_count(npy_data, tmp_path, capsys):
    root, _ = npy_data
    calib = tmp_path / "c.json"
    P = np.full((4, 3), 1 / 3)
    calib.write_text(hcp.SplitConformalClassifier(alpha=0.5).fit(P, [0, 1, 2, 0]).to_json())
    status, _, err = _run(["predict", "--calibration", calib, "--probs", root / "probs",
                           "--format", "npy", "--out", tmp_path / "sets", "--quiet"], capsys)
    _assert_one_line_error(status, err, "scan 000000", "has 6 classes")


def test_calibration_without_sidecar_needs_format(npy_data, tmp_path, capsys):
    root, _ = npy_data
    calib = tmp_path / "c.json"
    calib.write_text(hcp.SplitConformalClassifier(alpha=0.5).fit(np.eye(6), range(6)).to_json())
    status, _, err = _run(["predict", "--calibration", calib, "--probs", root / "probs",
                           "--out", tmp_path / "sets", "--quiet"], capsys)
    _assert_one_line_error(status, err, "--format: required")


def test_evaluate_without_sidecar_uses_the_model_alpha(npy_data, tmp_path, capsys):
    """A calibration made in Python (no sidecar): targets are the model's own α."""
    root, scans = npy_data
    P, y = _all_rows(scans)
    model = hcp.ClassConditionalConformalClassifier(alpha=np.linspace(0.05, 0.3, K)).fit(P, y)
    calib = tmp_path / "python.json"
    calib.write_text(model.to_json())
    out_json = tmp_path / "eval.json"
    status, _, err = _run(["evaluate", "--calibration", calib, "--probs", root / "probs",
                           "--labels", root / "labels", "--format", "npy", "--json", out_json,
                           "--quiet"], capsys)
    assert status == 0, err
    summary = json.loads(out_json.read_text())["summary"]
    assert summary["coverage_gap"] == metrics.coverage_gap(model.predict_set(P), y,
                                                           model.alpha_, 0)


def test_missing_calibration_file(npy_data, tmp_path, capsys):
    root, _ = npy_data
    status, _, err = _run(["predict", "--calibration", tmp_path / "none.json", "--probs",
                           root / "probs", "--format", "npy", "--out", tmp_path], capsys)
    _assert_one_line_error(status, err, "--calibration", "does not exist")


def test_verbose_shows_the_traceback(npy_data, tmp_path):
    root, _ = npy_data
    argv = _calibrate_argv(root, **{"--probs": tmp_path / "nowhere"}) + ["--verbose"]
    with pytest.raises(Exception, match="does not exist"):
        main([str(a) for a in argv])


def test_nuscenes_layout_pairs_scene_token_ids(tmp_path, capsys):
    """Occ3D: labels at <scene>/<token>/labels.npz, probabilities at <scene>/<token>.npy;
    the empty class defaults to 17 and the camera mask turns unseen voxels into ignore."""
    rng = np.random.default_rng(5)
    n_classes = nuscenes.N_CLASSES
    class_p = np.full(n_classes, 0.3 / (n_classes - 1))
    class_p[nuscenes.EMPTY_CLASS] = 0.7
    rows, labels_kept = [], []
    for scene, token in (("scene-0001", "a1"), ("scene-0002", "b2")):
        block = (slice(0, 40), slice(0, 40), slice(0, 4))
        small_probs, small_semantics = _synthetic_scan(rng, n_classes, (40, 40, 4), class_p,
                                                       dtype=np.float16)
        probs = np.zeros((n_classes, *nuscenes.GRID_SHAPE), dtype=np.float16)
        probs[nuscenes.EMPTY_CLASS] = 1.0
        probs[(slice(None), *block)] = small_probs
        semantics = np.full(nuscenes.GRID_SHAPE, nuscenes.EMPTY_CLASS, dtype=np.uint8)
        semantics[block] = np.where(small_semantics == 255, nuscenes.EMPTY_CLASS,
                                    small_semantics)
        camera = np.zeros(nuscenes.GRID_SHAPE, dtype=bool)
        camera[block] = True
        (tmp_path / "probs" / scene).mkdir(parents=True)
        (tmp_path / "gts" / scene / token).mkdir(parents=True)
        np.save(tmp_path / "probs" / scene / f"{token}.npy", probs)
        nuscenes.write_labels(tmp_path / "gts" / scene / token / "labels.npz", semantics,
                              np.ones_like(camera), camera)
        part = grid_to_rows(probs, np.where(camera, semantics, 255))
        rows.append(part.rows)
        labels_kept.append(part.labels)
    calib = tmp_path / "occ3d.json"
    status, _, err = _run(["calibrate", "--probs", tmp_path / "probs", "--labels",
                           tmp_path / "gts", "--format", "nuscenes", "--method", "hcp",
                           "--alpha", "0.2", "--rare-classes", "pedestrian",
                           "--out", calib, "--quiet"], capsys)
    assert status == 0, err
    reference = hcp.HierarchicalConformalClassifier(
        alpha=0.2, rare_classes=[7], occupied_alpha=0.1, empty_class=17,
    ).fit(np.concatenate(rows), np.concatenate(labels_kept))
    assert json.loads(calib.read_text()) == json.loads(reference.to_json())
    status, _, err = _run(["predict", "--calibration", calib, "--probs", tmp_path / "probs",
                           "--out", tmp_path / "sets", "--quiet"], capsys)
    assert status == 0, err
    assert (tmp_path / "sets" / "scene-0002" / "b2_occupied.npy").is_file()


GUIDE = Path(__file__).resolve().parents[1] / "docs" / "occupancy_guide.md"


@pytest.mark.filterwarnings("ignore:class .* is unattainable:UserWarning")
def test_occupancy_guide_runs(tmp_path, monkeypatch, capsys):
    """The guide's python and bash blocks, in order: commands through main(), code exec'd."""
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```(python|bash)\n(.*?)```", GUIDE.read_text(), flags=re.S)
    assert [kind for kind, _ in blocks].count("bash") >= 3
    namespace: dict = {}
    for kind, text in blocks:
        if kind == "python":
            exec(compile(text, str(GUIDE), "exec"), namespace)
            continue
        for command in text.replace("\\\n", " ").splitlines():
            words = shlex.split(command)
            assert words[0] == "hcp", command
            assert main(words[1:]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "rare-class occupied alpha" in out
    # The numbers the guide quotes.
    for line in ("scp  CovGap 0.044  AvgSize 0.394", "cccp CovGap 0.052  AvgSize 0.464",
                 "hcp  CovGap 0.036  AvgSize 0.404"):
        assert line in out
        assert " ".join(line.split()) in " ".join(GUIDE.read_text().split())


# -- calibration on Dask ----------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:.*:DeprecationWarning")
def test_dask_engines_give_the_streamed_calibration(npy_data, tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    root, _ = npy_data
    argv = ["calibrate", "--probs", root / "probs", "--labels", root / "labels", "--format",
            "npy", "--method", "hcp", "--lambda", "0.9", "--rare-classes", "4,5", "--quiet"]
    status, _, err = _run([*argv, "--out", tmp_path / "stream.json"], capsys)
    assert status == 0, err
    status, _, err = _run([*argv, "--out", tmp_path / "local.json", "--dask-local", "2"], capsys)
    assert status == 0, err
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        status, _, err = _run([*argv, "--out", tmp_path / "remote.json", "--dask-scheduler",
                               cluster.scheduler_address], capsys)
    assert status == 0, err
    streamed = (tmp_path / "stream.json").read_text()
    assert (tmp_path / "local.json").read_text() == streamed
    assert (tmp_path / "remote.json").read_text() == streamed
    configs = {name: json.loads(sidecar_path(tmp_path / f"{name}.json").read_text())
               for name in ("stream", "local", "remote")}
    assert configs["local"]["engine"] == "dask, 2 local worker process(es)"
    assert configs["remote"]["engine"].startswith("dask, scheduler tcp://")
    for name in ("local", "remote"):
        assert configs[name]["alpha_protocol"] == configs["stream"]["alpha_protocol"]


def test_dask_local_needs_a_worker(npy_data, capsys):
    root, _ = npy_data
    status, _, err = _run([*_calibrate_argv(root), "--dask-local", "0"], capsys)
    _assert_one_line_error(status, err, "--dask-local", "at least 1 worker")


def test_evaluate_headroom_prints_gate_headroom_of_all_rows(npy_data, tmp_path, capsys):
    from hcp.tradeoff import gate_headroom

    root, scans = npy_data
    P, y = _all_rows(scans)
    calib = tmp_path / "calib.json"
    status, _, err = _run(
        ["calibrate", "--probs", root / "probs", "--labels", root / "labels", "--format", "npy",
         "--method", "hcp", "--alpha", "0.1", *_method_options("hcp"), "--out", calib,
         "--quiet"], capsys)
    assert status == 0, err
    out_json = tmp_path / "eval.json"
    status, out, err = _run(["evaluate", "--calibration", calib, "--probs", root / "probs",
                             "--labels", root / "labels", "--headroom", "--json", out_json],
                            capsys)
    assert status == 0, err
    model = hcp.load_json(calib.read_text())
    expected = gate_headroom(P, y, rare_classes=model.rare_classes_, alpha=model.alpha_,
                             geometric_score=model.geometric_score, epsilon=model.epsilon)
    assert "gate headroom (CCCP AvgSize" in out and "rare-vs-empty AUC: class" in out
    saved = json.loads(out_json.read_text())["summary"]["gate_headroom"]
    np.testing.assert_array_equal(saved["table"]["cccp_mass_outside_gate"],
                                  expected["cccp_mass_outside_gate"])
    assert saved["unattainable_classes"] == {
        str(c): v for c, v in expected.attrs["unattainable_classes"].items()}
    assert saved["cccp_mass_unattainable"] == pytest.approx(
        expected.attrs["cccp_mass_unattainable"])
    # a CCCP calibration has no gate
    calib_cccp = tmp_path / "cccp.json"
    _run(["calibrate", "--probs", root / "probs", "--labels", root / "labels", "--format", "npy",
          "--method", "cccp", "--alpha", "0.1", "--out", calib_cccp, "--quiet"], capsys)
    status, _, err = _run(["evaluate", "--calibration", calib_cccp, "--probs", root / "probs",
                           "--labels", root / "labels", "--headroom"], capsys)
    _assert_one_line_error(status, err, "--headroom: needs an HCP calibration")
