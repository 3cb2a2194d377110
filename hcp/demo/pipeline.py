"""The end-to-end α-OCC demo: depth uncertainty → voxels → occupancy networks → SCP/CCCP/HCP.

:func:`run_demo` loads the trained σ̂ head and occupancy networks (the ones shipped in
``hcp/demo/weights`` unless told otherwise), generates the validation scenes of the world
they were trained for, evaluates the networks (Table 1), calibrates SCP, CCCP and HCP on their
outputs (Table 2, the range and α_o analyses, Figures 4 and 5) and writes ``report.md``, CSV
tables and PNG figures into one folder — each table and figure as soon as its stage ends.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from hcp.demo import data as demo_data
from hcp.demo.config import RARE_CLASSES, VARIANTS, DemoConfig, default_config, quick_config
from hcp.demo.evaluation import (
    N_CLASSES,
    SceneRows,
    coverage_by_range,
    coverage_by_visibility,
    no_cp_geometry,
    occupied_alpha_sweep,
    range_mask,
    scale_sweep,
    split_scenes,
    ssc_row,
    tradeoff_table,
)
from hcp.demo.label_tree import tree_section
from hcp.demo.per_scan import (
    aggregate_risk,
    plot_risk_per_scan,
    risk_section,
)
from hcp.demo.scenes import family_frames, load_scenes
from hcp.demo.splits import CALIBRATED, SplitRunner
from hcp.demo.training import build_network, default_weights_dir, family_dir, load_weights
from hcp.occ import SSCMetrics, grid_to_rows

__all__ = ["run_demo"]

_CALIBRATED = CALIBRATED


def run_demo(out_dir, *, config: DemoConfig | None = None, weights=None, quick: bool = False,
             progress: bool = True) -> dict:
    """Run the whole demo and write its report; return the summary numbers.

    Parameters
    ----------
    out_dir : path
        Folder for ``report.md``, the CSV tables, the PNG figures and ``summary.json``
        (created if missing; files of an earlier run are overwritten).
    config : DemoConfig, optional
        The evaluation settings; default ``default_config()`` (or ``quick_config()``
        with ``quick``).
    weights : path, optional
        A folder written by ``hcp demo train`` (default: the weights shipped in the package).
    quick : bool
        The small preset when ``config`` is not given.
    progress : bool
        Print a header per stage, show tqdm bars and print a summary at the end.

    Returns
    -------
    dict
        The content of ``summary.json``: ``families`` (per network family: ``table1`` per
        variant, ``table2`` per "model/method" on the scene split, ``voxel_split`` the same
        methods on the voxel split, ``table2_floor`` the iid floor of CovGap on both splits,
        ``headroom``, ``figure4``; every conformal number as the mean and ``_std`` over the
        ``split_seeds``), the first family's ``table1`` and ``table2`` again at the top level,
        ``split_seeds``, ``n_table1``, ``seeds``, ``world``, ``occluded_fraction``,
        ``scp_alpha``, ``sigma``, ``config``, ``weights``, ``timings`` (s) and
        ``wall_time_s``. Identical for identical settings, weights and thread count, timings
        (and the cache's hit count) aside.
    """
    if config is None:
        config = quick_config() if quick else default_config()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        torch.set_num_threads(config.threads)
        _deterministic_algorithms(True)
        return _run(config, weights, out, progress)
    finally:
        torch.set_num_threads(threads)
        _deterministic_algorithms(deterministic)


def _deterministic_algorithms(mode: bool) -> None:
    """``torch.use_deterministic_algorithms(mode)`` without its import of ``torch._inductor``
    (2.4 s on this CPU, a third of ``--quick``'s budget, only to set a flag of the compiler
    that the demo never runs): torch's own switch, and the compiler's flag too if the compiler
    is loaded. Falls back to the public function where torch lacks the switch."""
    import sys

    switch = getattr(torch._C, "_set_deterministic_algorithms", None)
    if switch is None:
        torch.use_deterministic_algorithms(mode)
        return
    switch(mode, warn_only=False)
    compiler = sys.modules.get("torch._inductor.config")
    if compiler is not None:
        compiler.deterministic = mode


class _Stages:
    """A header per stage on the terminal, wall and CPU time per stage."""

    def __init__(self, names: list[str], progress: bool) -> None:
        self.names = names
        self.progress = progress
        self.start = time.perf_counter()
        self.last = self.start
        self.last_cpu = _cpu_seconds()
        self.current: str | None = None
        self.stages: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def begin(self, name: str) -> None:
        self.current = name
        self.last = time.perf_counter()
        self.last_cpu = _cpu_seconds()
        if self.progress:
            index = self.names.index(name) + 1
            print(f"\n== [{index}/{len(self.names)}] {name} ==", flush=True)

    def end(self, written: list[str] = ()) -> None:
        seconds = round(time.perf_counter() - self.last, 2)
        self.stages[self.current] = seconds
        self.cpu[self.current] = round(_cpu_seconds() - self.last_cpu, 2)
        if self.progress:
            files = f" → {', '.join(written)}" if written else ""
            print(f"   done in {seconds:.1f} s{files}", flush=True)

    def total(self) -> float:
        return round(time.perf_counter() - self.start, 2)


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (the scene pool)."""
    import os

    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


_STAGES = ["validation scenes", "depth uncertainty (σ̂ head)", "occupancy networks (Table 1)",
           "conformal prediction (Table 2, first split)", "coverage by range",
           "α_o trade-off (Figure 4)", "λ sweep (Figure 5)", "one test scene",
           "per-scan guarantees", "label tree", "conformal prediction (Table 2, every split seed)"]

def _family_weights(weights_dir, family: str, first_seed_only: bool):
    root = default_weights_dir() if weights_dir is None else Path(weights_dir)
    folder = family_dir(root, family)
    if not (folder / "weights.json").is_file():
        raise FileNotFoundError(
            f"families: no weights of family {family!r} in {folder} (train them with "
            f"`hcp demo train --out {root} --families {family}`, or leave the family out with "
            "--families)")
    shipped = load_weights(folder, first_seed_only=first_seed_only)
    if shipped.config.family != family:
        raise ValueError(f"weights: {folder} holds family {shipped.config.family!r}, expected "
                         f"{family!r}")
    missing = [v for v in _CALIBRATED if v not in shipped.config.variants]
    if missing:
        raise ValueError(f"weights: family {family!r} in {folder} lacks the variants {missing} "
                         "the conformal tables calibrate")
    return shipped


def _run(config: DemoConfig, weights_dir, out: Path, progress: bool) -> dict:
    from hcp.demo import figures, report

    stages = _Stages(_STAGES, progress)
    weights = {f: _family_weights(weights_dir, f, not config.all_seeds) for f in config.families}
    first = config.families[0]
    train = weights[first].config
    for family, shipped in weights.items():
        other = shipped.config
        if (other.voxel_size, other.downscale, other.data_seed) != \
                (train.voxel_size, train.downscale, train.data_seed):
            raise ValueError(f"weights: family {family!r} was trained on another grid, camera "
                             f"or data seed than {first!r}; the families must share the world")
    writer = report.ReportWriter(out, config, weights)
    bar = lambda it, **kw: demo_data.progress_bar(it, progress, **kw)  # noqa: E731

    # 1. The validation scenes, rendered once for every family (or read from the cache).
    stages.begin("validation scenes")
    _, val_seeds = demo_data.frame_seeds(train.data_seed, 0, config.n_val)
    scenes = load_scenes(val_seeds, train.voxel_size, train.downscale, workers=config.threads,
                         cache=config.cache, cache_dir=config.cache_dir, progress=progress)
    frames = {f: family_frames(scenes, w.config.depth_error_scale) for f, w in weights.items()}
    splits = [split_scenes(config.n_val, config.calibration_fraction, s)
              for s in config.split_seeds]
    calibration_scenes, test_scenes = splits[0]
    scored = scenes.labels != 255
    occluded_fraction = float((scored & ~scenes.visible).sum() / scored.sum())
    writer.world(scenes, calibration_scenes, test_scenes, occluded_fraction)
    stages.end(["report.md"])

    # 2. Direct modeling: each family's σ̂ head beside its frozen depth model; the voxel grids.
    stages.begin("depth uncertainty (σ̂ head)")
    projection = demo_data.voxel_projection(train)
    inputs, sigma_stats = {}, {}
    for family, shipped in weights.items():
        std_model = demo_data.GivenDepthModel.create()
        std_model.head.load_state_dict(shipped.sigma_head)
        sigma_val = demo_data.predict_sigma(std_model, frames[family])
        sigma_stats[family] = demo_data.sigma_quality(frames[family], sigma_val)
        binary, pgc = demo_data.voxel_grids(frames[family], sigma_val, projection,
                                            train.voxel_size)
        inputs[family] = (sigma_val, binary, pgc)
    writer.sigma(sigma_stats)
    stages.end(["sigma_head.csv"])

    # 3. Table 1 on the first n_table1 scenes; the calibrated models' rows on every scene.
    stages.begin("occupancy networks (Table 1)")
    rare_counts = np.stack([np.isin(scenes.labels[i], RARE_CLASSES).sum() for i in test_scenes])
    scene_frame = int(test_scenes[int(np.argmax(rare_counts))])
    table1, rows, scene_volumes = {}, {}, {}
    range_masks = {r: range_mask(train.grid_shape, r, train.voxel_size) for r in config.ranges}
    for family, shipped in weights.items():
        sigma_val, binary, pgc_grid = inputs.pop(family)
        val = frames[family]
        seeds = sorted({seed for seed, _ in shipped.networks},
                       key=list(shipped.config.seeds).index)
        table1[family], rows[family] = [], {}
        for seed in seeds:
            for name, pgc, pss in VARIANTS:
                if name not in shipped.config.variants:
                    continue
                net = build_network(shipped.config, name, projection)
                net.load_state_dict(shipped.networks[(seed, name)])
                net.eval()
                keep = seed == seeds[0] and name in _CALIBRATED
                order = range(config.n_val if keep else config.n_table1)
                metrics, occluded = SSCMetrics(N_CLASSES), SSCMetrics(N_CLASSES)
                by_range = {r: SSCMetrics(N_CLASSES) for r in config.ranges}
                parts: dict[str, list] = {k: [] for k in ("p", "y", "i", "v")}
                for frame, probabilities in _predictions(
                        net, val, pgc_grid if pgc else binary, sigma_val,
                        bar(order, desc=f"{family} seed {seed} {name}", unit="scene",
                            leave=False)):
                    labels = scenes.labels[frame]
                    if frame < config.n_table1:
                        prediction = probabilities.argmax(0).astype(np.uint8)
                        metrics.update(prediction, labels)
                        for distance, part in by_range.items():
                            part.update(prediction, labels, valid=range_masks[distance])
                        occluded.update(prediction, labels, valid=~scenes.visible[frame])
                    if keep:
                        p, y, index = grid_to_rows(probabilities, labels)
                        parts["p"].append(p)
                        parts["y"].append(y.astype(np.int64))
                        parts["i"].append(index)
                        parts["v"].append(scenes.visible[frame].reshape(-1)[index])
                        if frame == scene_frame and family == first:
                            scene_volumes[name] = probabilities
                table1[family].append({
                    "seed": seed, **ssc_row(name, metrics.compute(), pgc, pss),
                    "occluded_iou": 100 * float(occluded.compute()["iou"]),
                    "by_range": {float(r): {k: 100 * float(v[k]) for k in
                                            ("iou", "precision", "recall", "miou")}
                                 for r, v in ((r, m.compute()) for r, m in by_range.items())}})
                if keep:
                    rows[family][name] = SceneRows.from_parts(parts)
                    del parts
        del sigma_val, binary, pgc_grid
    writer.table1(table1)
    figures.plot_training(weights[first].losses, out / "fig_training.png")
    stages.end(["table1_ssc.csv", "table1_ssc_per_seed.csv", "table1_by_range.csv",
                "fig_training.png"])

    # 4. Table 2: the first split of every family in full here while worker processes
    # compute the other split seeds; the detailed sections use the first split meanwhile.
    stages.begin("conformal prediction (Table 2, first split)")
    with SplitRunner(rows, splits, config) as runner:
        for family in weights:
            runner.first_split(family)
        detail = runner.first[first]
        base, depth_up = detail["rows"]["base"], detail["rows"]["depth-up"]
        alpha_base, alpha_depth_up = detail["alpha"]["base"], detail["alpha"]["depth-up"]
        base_results = [r for r in detail["results"] if r.model == "base"]
        non_vacuous = detail["non_vacuous"]
        stages.end()

        # 5. Coverage and set size by range and by visibility (SCP / CCCP / HCP, both models).
        stages.begin("coverage by range")
        range_frames, visibility = {}, []
        for model, model_rows, model_alpha in (("base", base, alpha_base),
                                               ("depth-up", depth_up, alpha_depth_up)):
            chosen = [r for r in detail["results"]
                      if r.model == model and r.name in ("SCP", "CCCP", "HCP")]
            range_frames[model] = coverage_by_range(chosen, model_rows, model_alpha,
                                                    config.ranges, train.grid_shape,
                                                    train.voxel_size)
            visibility.append(coverage_by_visibility(chosen, model_rows, model_alpha))
        writer.by_range(range_frames, report.concat(visibility))
        stages.end(["table3_coverage_by_range.csv", "table3_coverage_by_visibility.csv"])

        # 6. The α_o trade-off of HCP and Figure 4 (geometric scores), on the base model.
        stages.begin("α_o trade-off (Figure 4)")
        alpha_sweep = occupied_alpha_sweep(base, alpha_base, RARE_CLASSES,
                                           config.recall_targets, config.epsilon,
                                           non_vacuous["base"])
        tradeoff_frame = report.concat([
            tradeoff_table(detail["rows"][name], RARE_CLASSES, config.recall_targets,
                           config.epsilon, model=name) for name in _CALIBRATED])
        no_cp = {name: no_cp_geometry(detail["rows"][name], RARE_CLASSES)
                 for name in _CALIBRATED}
        figures.plot_occupied_alpha(alpha_sweep, base_results, config.occupied_alpha_rule,
                                    out / "fig4_occupied_alpha.png")
        stages.end(["fig4_occupied_alpha.png"])

        # 7. Figure 5: CovGap and AvgSize against λ, base model.
        stages.begin("λ sweep (Figure 5)")
        sweep = scale_sweep(base, config.scales, non_vacuous=non_vacuous["base"],
                            progress_wrap=lambda s: bar(s, desc="λ sweep", leave=False),
                            rare_classes=RARE_CLASSES, rule=config.occupied_alpha_rule,
                            epsilon=config.epsilon)
        figures.plot_scale_sweep(sweep, out / "fig5_scale_sweep.png", model=f"base, {first}")
        writer.sweep(sweep)
        stages.end(["fig5_scale_sweep.png", "fig5_scale_sweep.csv"])

        # 8. One test scene: image, σ̂, bird's-eye views, HCP's rare-class flags.
        stages.begin("one test scene")
        _scene_figure(next(r for r in base_results if r.name == "HCP").estimator,
                      scene_volumes, scenes, frames[first], weights[first], scene_frame,
                      first, out / "fig_scene.png")
        writer.scene(scene_frame)
        stages.end(["fig_scene.png"])

        # 9-10. Per-scan guarantees (risk control) and the label tree, per family, on the
        # base model's first split.
        stages.begin("per-scan guarantees")
        risk, risk_tables = {}, []
        for family in weights:
            section = risk_section(*_section_inputs(runner, family, config),
                                   epsilon=config.epsilon, model=f"base ({family})")
            risk[family] = section.summary
            table = section.table
            plot_risk_per_scan(table, out / report.risk_figure_name(family, first),
                               title=f"Per-scan gate miss rate of the rare classes, base "
                                     f"model, {family} family")
            table.insert(0, "family", family)
            risk_tables.append(table)
        stages.end([report.risk_figure_name(f, first) for f in weights])

        stages.begin("label tree")
        tree, tree_tables = {}, []
        for family in weights:
            rows_in, alpha_in, rare_in, level = _section_inputs(runner, family, config)
            section = tree_section(rows_in, alpha_in, rare_in, occupied_alpha=level,
                                   epsilon=config.epsilon, model=f"base ({family})")
            tree[family] = section.summary
            section.table.insert(0, "family", family)
            tree_tables.append(section.table)
        writer.tree(tree, report.concat(tree_tables))
        stages.end(["tree_node_coverage.csv"])

        # 11. Every split seed (scene and voxel split), the floor, the headroom; Table 2.
        stages.begin("conformal prediction (Table 2, every split seed)")
        conformal = runner.collect()
    del rows, detail, base, depth_up
    writer.table2(conformal)
    for family in weights:  # the per-scan numbers over every split seed, the first's in front
        risk[family]["over_splits"] = aggregate_risk(
            [risk[family]] + [r["risk"] for r in conformal[family]["per_seed"] if "risk" in r])
    writer.risk(risk, report.concat(risk_tables))
    claim = {f: conformal[f]["figure4"] for f in weights}
    figures.plot_tradeoff(tradeoff_frame, no_cp, config.recall_targets,
                          out / "fig4_tradeoff.png", claim=claim[first], family=first)
    writer.tradeoff(alpha_sweep, tradeoff_frame, no_cp, base_results, claim)
    stages.end(["table2_cp.csv", "table2_splits.csv", "table2_class_coverage.csv",
                "risk_per_scan.csv", "table2_alpha.csv", "table2_voxel_split_coverage.csv",
                "fig4_tradeoff.png", "fig4_tradeoff.csv", "fig4_occupied_alpha.csv"])

    summary = writer.finish(stages, occluded_fraction, scenes.cached)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True,
                                                 allow_nan=False))
    if progress:
        print(report.summary_text(summary))
    return summary


def _section_inputs(runner, family: str, config: DemoConfig):
    """The per-scan and tree sections' inputs: the base model's first-split rows, its targets,
    the rare classes and Table 2's α_o (the even split's level as the headroom uses it)."""
    first = runner.first[family]
    level = runner.records[family][0]["headroom"]["occupied_alpha"]
    return first["rows"]["base"], first["alpha"]["base"], list(RARE_CLASSES), float(level)


def _scene_figure(hcp_base, scene_volumes: dict, scenes, val, shipped, scene_frame: int,
                  family: str, path: Path) -> None:
    from hcp.demo import figures

    scene_base = scene_volumes["base"]
    shape = scene_base.shape[1:]
    scene_sets = hcp_base.predict_set(scene_base.reshape(N_CLASSES, -1).T)
    rare_flags = scene_sets[:, list(RARE_CLASSES)].any(axis=1).reshape(shape)
    scene_labels = scenes.labels[scene_frame]
    std_model = demo_data.GivenDepthModel.create()
    std_model.head.load_state_dict(shipped.sigma_head)
    scene_sigma = demo_data.predict_sigma(std_model, val.subset([scene_frame]))[0]
    figures.plot_scene(
        val.images[scene_frame].numpy(), val.depth[scene_frame].numpy(), scene_sigma.numpy(),
        val.sigma_true[scene_frame].numpy(), scene_labels, scenes.visible[scene_frame],
        scene_base.argmax(0), scene_volumes["depth-up"].argmax(0),
        (rare_flags & (scene_labels != 255)).any(axis=2),
        np.isin(scene_labels, RARE_CLASSES).any(axis=2), path,
        title=f"validation scene {scene_frame} (scene seed {int(scenes.seeds[scene_frame])}), "
              f"the test scene with the most rare-class voxels; {family} family")


def _predictions(net, frames, grids, sigma_hat, order, batch: int = 4):
    """Yield ``(frame, probabilities (K, X, Y, Z) float32)`` in ``order``, ``batch`` frames per
    forward pass (several frames per call let torch use its faster 3D convolutions)."""
    pending: list[int] = []

    def flush():
        index = torch.tensor(pending)
        with torch.no_grad():
            logits = net(frames.images[index], grids[index], frames.depth_hat[index],
                         sigma_hat[index])
            probabilities = torch.softmax(logits, 1).numpy()
        done = list(zip(pending, probabilities, strict=True))
        pending.clear()
        return done

    for frame in order:
        pending.append(int(frame))
        if len(pending) == batch:
            yield from flush()
    if pending:
        yield from flush()


