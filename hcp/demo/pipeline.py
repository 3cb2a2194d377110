"""The end-to-end α-OCC demo: depth uncertainty → voxels → occupancy networks → SCP/CCCP/HCP.

:func:`run_demo` generates the synthetic data, trains the σ̂ head and four occupancy networks
(base, PGC only, PSS only, Depth-UP), calibrates the conformal methods on their outputs and
writes ``report.md``, CSV tables and PNG figures into one folder.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from hcp.alpha import scaled_error_alpha
from hcp.demo import data as demo_data
from hcp.demo.config import RARE_CLASSES, VARIANTS, DemoConfig, default_config, quick_config
from hcp.demo.evaluation import (
    N_CLASSES,
    VoxelRows,
    conformal_methods,
    no_cp_geometry,
    scale_sweep,
    split_scenes,
    ssc_row,
    tradeoff_table,
    voxel_split_rows,
)
from hcp.demo.network import (
    OccupancyNetwork,
    class_weights,
    predict_probabilities,
    train_occupancy,
)
from hcp.occ import SSCMetrics, grid_to_rows

__all__ = ["run_demo"]

# The two models whose probabilities are calibrated (Table 2, Figures 4-5).
_CALIBRATED = ("base", "depth-up")


def run_demo(out_dir, *, quick: bool = False, seed: int = 0, progress: bool = True,
             config: DemoConfig | None = None) -> dict:
    """Run the whole demo and write its report; return the summary numbers.

    Parameters
    ----------
    out_dir : path
        Folder for ``report.md``, the CSV tables, the PNG figures and ``summary.json``
        (created if missing; files of an earlier run are overwritten).
    quick : bool
        The small preset (0.8 m voxels, fewer frames and steps; under a minute) instead of
        the full one (0.4 m voxels; a few minutes).
    seed : int
        Seeds everything: scenes, network initialisation, training order, the scene split.
    progress : bool
        Show tqdm bars and print a summary at the end.
    config : DemoConfig, optional
        Explicit settings; overrides ``quick`` and ``seed``.

    Returns
    -------
    dict
        ``table1`` (per model: IoU, precision, recall, mIoU in %), ``table2`` (per
        "model/method": CovGap, AvgSize), ``sigma`` (σ̂ quality), ``config``, ``timings`` (s)
        and ``wall_time_s``. Identical for identical settings and thread count, timings aside.
    """
    if config is None:
        config = quick_config(seed) if quick else default_config(seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        torch.set_num_threads(config.threads)
        torch.use_deterministic_algorithms(True)
        return _run(config, out, progress)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


class _Clock:
    """Wall time per stage."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.last = self.start
        self.stages: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages[name] = round(now - self.last, 2)
        self.last = now

    def total(self) -> float:
        return round(time.perf_counter() - self.start, 2)


def _rows_of(probabilities: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, kept, _ = grid_to_rows(probabilities, labels)
    return rows, kept.astype(np.int64)


def _run(config: DemoConfig, out: Path, progress: bool) -> dict:
    from hcp.demo import figures, report

    clock = _Clock()
    train_seeds, val_seeds = demo_data.frame_seeds(config.seed, config.n_train, config.n_val)
    train = demo_data.load_frames(train_seeds, config, progress, desc="training frames")
    val = demo_data.load_frames(val_seeds, config, progress, desc="validation frames")
    clock.lap("frames")

    # 1. Direct modeling: the σ̂ head beside the frozen depth model, KL loss.
    std_model, std_history = demo_data.train_std_head(train, config, progress)
    sigma_train = demo_data.predict_sigma(std_model, train)
    sigma_val = demo_data.predict_sigma(std_model, val)
    sigma_stats = demo_data.sigma_quality(val, sigma_val)
    clock.lap("sigma head")

    # 2. Voxelized depth: binary grid of d̂ (base) and probabilistic grid of (d̂, σ̂) (PGC).
    projection = demo_data.voxel_projection(config)
    binary_train, pgc_train = demo_data.voxel_grids(train, sigma_train, projection,
                                                    config.voxel_size)
    binary_val, pgc_val = demo_data.voxel_grids(val, sigma_val, projection, config.voxel_size)
    clock.lap("voxel grids")

    calibration_scenes, test_scenes = split_scenes(len(val), config.calibration_fraction,
                                                   config.seed)
    rare_counts = np.stack([np.isin(val.labels[i], RARE_CLASSES).sum() for i in test_scenes])
    scene_frame = int(test_scenes[int(np.argmax(rare_counts))])

    # 3. The four occupancy networks, same seed, frames, crops and step budget.
    weights = class_weights(train.labels, N_CLASSES)
    table1, losses, rows, scene_volumes = [], {}, {}, {}
    for name, pgc, pss in VARIANTS:
        torch.manual_seed(config.seed)
        net = OccupancyNetwork(projection, N_CLASSES, config.image_channels,
                               config.depth_channels, config.hidden_channels, pgc=pgc, pss=pss)
        losses[name] = train_occupancy(
            net, train, pgc_train if pgc else binary_train, sigma_train, weights,
            steps=config.steps, crop_size=config.crop_size, lr=config.lr,
            weight_decay=config.weight_decay, seed=config.seed, progress=progress,
            desc=f"train {name}")
        metrics = SSCMetrics(N_CLASSES)
        parts: dict[str, list] = {"cal_p": [], "cal_y": [], "test_p": [], "test_y": []}
        grids = pgc_val if pgc else binary_val
        for frame in demo_data.progress_bar(range(len(val)), progress, desc=f"evaluate {name}",
                                            unit="frame", leave=False):
            probabilities = predict_probabilities(net, val, grids, sigma_val, frame)
            metrics.update(probabilities.argmax(0).astype(np.uint8), val.labels[frame])
            if name in _CALIBRATED:
                p, y = _rows_of(probabilities, val.labels[frame])
                part = "cal" if frame in calibration_scenes else "test"
                parts[f"{part}_p"].append(p)
                parts[f"{part}_y"].append(y)
                if frame == scene_frame:
                    scene_volumes[name] = probabilities
        table1.append(ssc_row(name, metrics.compute(), pgc, pss))
        if name in _CALIBRATED:
            offsets = np.concatenate([[0], np.cumsum([len(y) for y in parts["test_y"]])])
            rows[name] = VoxelRows(np.concatenate(parts["cal_p"]), np.concatenate(parts["cal_y"]),
                                   np.concatenate(parts["test_p"]),
                                   np.concatenate(parts["test_y"]), test_scenes, offsets)
        clock.lap(f"network {name}")

    # 4. Table 2: per-class targets from the base model's calibration errors (λ = scale).
    base, depth_up = rows["base"], rows["depth-up"]
    alpha_base = scaled_error_alpha(base.calibration_probabilities, base.calibration_labels,
                                    scale=config.scale)
    alpha_depth_up = scaled_error_alpha(depth_up.calibration_probabilities,
                                        depth_up.calibration_labels, scale=config.scale)
    common = dict(rare_classes=RARE_CLASSES, rule=config.occupied_alpha_rule,
                  epsilon=config.epsilon)
    base_results, base_notes = conformal_methods(base, alpha_base, model="base", **common)
    star_results, star_notes = conformal_methods(depth_up, alpha_base, model="depth-up",
                                                 methods=("HCP",), hcp_name="HCP*", **common)
    own_results, own_notes = conformal_methods(depth_up, alpha_depth_up, model="depth-up",
                                               **common)
    table2 = base_results + star_results + own_results
    voxel_split = voxel_split_rows(base, config.calibration_fraction, config.seed)
    voxel_results, _ = conformal_methods(voxel_split, alpha_base, model="base (voxel split)",
                                         methods=("HCP",), **common)
    del voxel_split
    clock.lap("table 2")

    # 5. Figure 5 (λ sweep) and Figure 4 (geometric trade-off), both on the base model.
    sweep = scale_sweep(base, config.scales, progress_wrap=lambda s: demo_data.progress_bar(
        s, progress, desc="λ sweep", leave=False), **common)
    clock.lap("figure 5")
    tradeoff = [tradeoff_table(rows[name], RARE_CLASSES, config.recall_targets,
                               config.epsilon, model=name) for name in _CALIBRATED]
    no_cp = {name: no_cp_geometry(rows[name], RARE_CLASSES) for name in _CALIBRATED}
    clock.lap("figure 4")

    # 6. Figures and the report.
    hcp_base = base_results[2].estimator
    scene_base = scene_volumes["base"]
    shape = scene_base.shape[1:]
    scene_sets = hcp_base.predict_set(scene_base.reshape(N_CLASSES, -1).T)
    rare_flags = scene_sets[:, list(RARE_CLASSES)].any(axis=1).reshape(shape)
    scene_labels = val.labels[scene_frame]
    figure_paths = {
        "training": "fig_training.png", "tradeoff": "fig4_tradeoff.png",
        "tradeoff_depth_up": "fig4_tradeoff_depth_up.png", "sweep": "fig5_scale_sweep.png",
        "scene": "fig_scene.png",
    }
    figures.plot_training(std_history, losses, out / figure_paths["training"])
    tradeoff_frame = report.concat(tradeoff)
    figures.plot_tradeoff(tradeoff_frame, no_cp["base"], out / figure_paths["tradeoff"], "base")
    figures.plot_tradeoff(tradeoff_frame, no_cp["depth-up"],
                          out / figure_paths["tradeoff_depth_up"], "depth-up")
    figures.plot_scale_sweep(sweep, out / figure_paths["sweep"])
    figures.plot_scene(
        val.images[scene_frame].numpy(), sigma_val[scene_frame].numpy(),
        val.sigma_true[scene_frame].numpy(), scene_labels, scene_base.argmax(0),
        scene_volumes["depth-up"].argmax(0), (rare_flags & (scene_labels != 255)).any(axis=2),
        np.isin(scene_labels, RARE_CLASSES).any(axis=2), out / figure_paths["scene"],
        title=f"validation scene {scene_frame} (seed {int(val.seeds[scene_frame])}), "
              "a test scene with the most rare-class voxels")
    clock.lap("figures")

    summary = report.write_report(
        out, config=config, table1=table1, table2=table2, notes={
            "base": base_notes, "depth-up*": star_notes, "depth-up": own_notes},
        alphas={"base": alpha_base, "depth-up": alpha_depth_up}, sweep=sweep,
        tradeoff=tradeoff_frame, no_cp=no_cp, voxel_split=voxel_results[0], sigma=sigma_stats,
        figures=figure_paths,
        split={"calibration": calibration_scenes.tolist(), "test": test_scenes.tolist(),
               "calibration_rows": int(base.calibration_labels.size),
               "test_rows": int(base.test_labels.size)},
        clock=clock)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    if progress:
        print(report.summary_text(summary))
    return summary
