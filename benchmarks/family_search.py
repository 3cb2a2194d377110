"""The settings search behind docs/demo.md's "Network families" table (not a timing benchmark).

Trains the base occupancy network once per setting (first training seed, one torch thread
per setting, ``--jobs`` settings at a time) on the demo world's 96 training scenes and scores
it on the first ``--scenes`` validation scenes: geometry IoU / precision / recall and mIoU (in
%), the gate headroom (:func:`hcp.tradeoff.gate_headroom`, CCCP's set mass outside HCP's gate
at α_o = 0.1 and 0.5) and AvgSize of CCCP, HCP (direct rule) and HCP (Algorithm 1), the
validation scenes split in halves by scene, targets by the paper's λ = 0.86, and the share
of the calibration voxels in the largest group of identical probability rows (a network that
answers every voxel it has no evidence for with one output makes the conformal scores tie,
and a quantile inside a tie over-covers). One JSON line per setting. A setting is ``[name,
overrides of the voxformer-like TrainConfig]``; the default grid is the one docs/demo.md
reports (its first part overrides every architecture setting to the earlier, dense-query
family). Usage::

    python -m benchmarks.family_search --jobs 2
    python -m benchmarks.family_search --grid '[["x", {"steps": 700, "empty_weight": 10}]]'
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
import warnings

import numpy as np
import torch

from hcp import ClassConditionalConformalClassifier, HierarchicalConformalClassifier
from hcp.alpha import scaled_error_alpha
from hcp.demo import data as demo_data
from hcp.demo.config import RARE_CLASSES, family_config
from hcp.demo.evaluation import N_CLASSES
from hcp.demo.network import class_weights, predict_probabilities, train_occupancy
from hcp.demo.training import build_network
from hcp.metrics import average_set_size
from hcp.occ import SSCMetrics, grid_to_rows
from hcp.tradeoff import gate_headroom

#: The earlier voxformer-like family (dense queries, position channels, the two-level head at
#: half width, inverse-frequency weights with the empty class x 8), base of the first table.
DENSE_HALF_WIDTH = {"queries": "dense", "proposal_radius": 1, "position_channels": True,
                    "head_levels": 2, "image_channels": 6, "hidden_channels": 8,
                    "class_weighting": "inverse-frequency", "empty_weight": 8.0}
_ISQRT = {"class_weighting": "inverse-sqrt", "empty_weight": 1.0}
_DEPTH = {"queries": "depth"}
_R0 = {"queries": "depth", "proposal_radius": 0}
_FULL = {"image_channels": 12, "hidden_channels": 16}


def _dense(overrides: dict) -> dict:
    return {**DENSE_HALF_WIDTH, **overrides}


#: The settings of docs/demo.md's two tables (overrides of the voxformer-like TrainConfig).
DEFAULT_GRID = [
    # Dense queries (every voxel in view samples the image), half width.
    ["300 steps, inverse-sqrt", _dense({"steps": 300, **_ISQRT})],
    ["1000 steps, inverse-sqrt", _dense(_ISQRT)],
    ["1000 steps, inverse-sqrt, empty x 2", _dense({**_ISQRT, "empty_weight": 2.0})],
    ["1000 steps, inverse-frequency, empty x 1", _dense({"empty_weight": 1.0})],
    ["1000 steps, inverse-frequency, empty x 5", _dense({"empty_weight": 5.0})],
    ["1000 steps, inverse-frequency, empty x 8 (the previous family)", _dense({})],
    ["1000 steps, inverse-frequency, empty x 12", _dense({"empty_weight": 12.0})],
    ["500 steps, inverse-frequency, empty x 8", _dense({"steps": 500})],
    ["700 steps, inverse-frequency, empty x 10", _dense({"steps": 700, "empty_weight": 10.0})],
    ["1000 steps, inverse-frequency, empty x 3, depth errors x 30",
     _dense({"empty_weight": 3.0, "depth_error_scale": 30.0})],
    ["1000 steps, inverse-frequency, empty x 8, 24 training scenes", _dense({"n_train": 24})],
    ["1000 steps, default widths (12 / 16), inverse-sqrt", _dense({**_FULL, **_ISQRT})],
    ["1000 steps, no position channels", _dense({"position_channels": False})],
    # Depth queries (the image reaches only voxels near the voxelized depth).
    ["radius 1", _dense(_DEPTH)],
    ["radius 1, no position", _dense({**_DEPTH, "position_channels": False})],
    ["radius 1, no position, empty x 3",
     _dense({**_DEPTH, "position_channels": False, "empty_weight": 3.0})],
    ["radius 1, no position, inverse-sqrt",
     _dense({**_DEPTH, "position_channels": False, **_ISQRT})],
    ["radius 1, no position, depth errors x 6",
     _dense({**_DEPTH, "position_channels": False, "depth_error_scale": 6.0})],
    ["radius 0", _dense(_R0)],
    ["radius 0, no position", _dense({**_R0, "position_channels": False})],
    ["radius 0, no position, empty x 4",
     _dense({**_R0, "position_channels": False, "empty_weight": 4.0})],
    ["radius 0, no position, depth errors x 30",
     _dense({**_R0, "position_channels": False, "depth_error_scale": 30.0})],
    ["radius 0, full width, depth errors x 30",
     _dense({**_R0, **_FULL, "depth_error_scale": 30.0})],
    ["radius 0, full width, 2500 steps, inverse-sqrt", _dense({**_R0, **_FULL, **_ISQRT,
                                                               "steps": 2500})],
    ["radius 0, full width, 2500 steps, inverse-sqrt, depth errors x 30",
     _dense({**_R0, **_FULL, **_ISQRT, "steps": 2500, "depth_error_scale": 30.0})],
    ["radius 0, no position, full width, 2500 steps, inverse-sqrt, depth errors x 30",
     _dense({**_R0, **_FULL, **_ISQRT, "steps": 2500, "depth_error_scale": 30.0,
             "position_channels": False})],
    ["radius 0, no position, full width, inverse-sqrt, one-level head",
     {"head_levels": 1, "position_channels": False}],
    ["radius 0, no position, full width, inverse-sqrt, one-convolution head",
     {"position_channels": False}],
    ["radius 0, full width, inverse-sqrt, one-convolution head (chosen)", {}],
    ["radius 0, full width, inverse-sqrt, one-convolution head, depth errors x 20",
     {"depth_error_scale": 20.0}],
]

_FRAMES: dict = {}


def _frames(config, n_val: int):
    key = (config.depth_error_scale, config.n_train, n_val)
    if key not in _FRAMES:
        train_seeds, val_seeds = demo_data.frame_seeds(config.data_seed, config.n_train, n_val)
        _FRAMES[key] = (demo_data.load_frames(train_seeds, config),
                        demo_data.load_frames(val_seeds, config))
    return _FRAMES[key]


def evaluate_setting(task: tuple[str, dict, int]) -> dict:
    """Train and score one setting (see the module docstring)."""
    name, overrides, n_val = task
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    config = family_config("voxformer-like", **overrides)
    train, val = _frames(config, n_val)
    projection = demo_data.voxel_projection(config)
    flat = {part: torch.ones(frames.depth.shape) for part, frames in (("t", train), ("v", val))}
    train_grid, _ = demo_data.voxel_grids(train, flat["t"], projection, config.voxel_size)
    val_grid, _ = demo_data.voxel_grids(val, flat["v"], projection, config.voxel_size)
    weights = class_weights(train.labels, N_CLASSES, config.class_weighting,
                            config.empty_weight)
    torch.manual_seed(config.seeds[0])
    net = build_network(config, "base", projection)
    started = time.perf_counter()
    train_occupancy(net, train, train_grid, flat["t"], weights, steps=config.steps,
                    batch=config.batch, crop_size=config.crop_size, lr=config.lr,
                    weight_decay=config.weight_decay, seed=config.seeds[0])
    seconds = time.perf_counter() - started
    metrics = SSCMetrics(N_CLASSES)
    probabilities, labels = [], []
    for frame in range(len(val)):
        volume = predict_probabilities(net, val, val_grid, flat["v"], frame)
        metrics.update(volume.argmax(0).astype(np.uint8), val.labels[frame])
        rows, row_labels, _ = grid_to_rows(volume, val.labels[frame])
        probabilities.append(rows)
        labels.append(row_labels.astype(np.int64))
    scores = metrics.compute()
    half = len(probabilities) // 2
    cal_p, cal_y = np.concatenate(probabilities[:half]), np.concatenate(labels[:half])
    test_p = np.concatenate(probabilities[half:])
    alpha = scaled_error_alpha(cal_p, cal_y, scale=0.86)
    _, tie_counts = np.unique(cal_p, axis=0, return_counts=True)
    largest_tie = float(tie_counts.max() / len(cal_p))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        headroom = gate_headroom(cal_p, cal_y, rare_classes=list(RARE_CLASSES), alpha=alpha,
                                 occupied_alpha=[0.1, 0.5])
        models = {
            "CCCP": ClassConditionalConformalClassifier(alpha=alpha),
            "HCP": HierarchicalConformalClassifier(alpha=alpha, rare_classes=list(RARE_CLASSES),
                                                   occupied_alpha=0.1),
            "HCP paper": HierarchicalConformalClassifier(
                alpha=alpha, rare_classes=list(RARE_CLASSES), occupied_alpha=0.1,
                rule="paper", unattainable="keep")}
        sizes = {key: average_set_size(model.fit(cal_p, cal_y).predict_set(test_p))
                 for key, model in models.items()}
    return {"setting": name, "overrides": overrides,
            **{key: round(100 * float(scores[field]), 1) for key, field in
               (("IoU", "iou"), ("Precision", "precision"), ("Recall", "recall"),
                ("mIoU", "miou"))},
            "headroom": [round(float(v), 3) for v in headroom["cccp_mass_outside_gate"]],
            "AvgSize": {key: round(float(v), 3) for key, v in sizes.items()},
            "largest_tie": round(largest_tie, 3),
            "train_seconds": round(seconds, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", help="JSON list of [name, overrides] (default: the docs' grid)")
    parser.add_argument("--scenes", type=int, default=48, help="validation scenes (default 48)")
    parser.add_argument("--jobs", type=int, default=2, help="settings trained at once")
    args = parser.parse_args()
    grid = DEFAULT_GRID if args.grid is None else json.loads(args.grid)
    tasks = [(str(name), dict(overrides), args.scenes) for name, overrides in grid]
    with multiprocessing.get_context("fork").Pool(args.jobs) as pool:
        for result in pool.imap(evaluate_setting, tasks):
            print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
