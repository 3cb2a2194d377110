"""Writing the demo's report: ``report.md``, CSV tables and the summary numbers."""

from __future__ import annotations

import math
import platform
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from hcp.alpha import even_occupied_alpha
from hcp.demo.config import RARE_CLASSES, DemoConfig
from hcp.occ.synthetic import CLASS_NAMES

__all__ = ["concat", "markdown_table", "write_report", "summary_text"]


def concat(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """``pd.concat`` that accepts an empty list or empty frames."""
    frames = [f for f in frames if len(f)]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _cell(value, digits: int) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "✓" if value else ""
    if isinstance(value, (float, np.floating)):
        return "–" if not math.isfinite(value) else f"{value:.{digits}f}"
    return str(value)


def markdown_table(frame: pd.DataFrame, digits: int = 2) -> str:
    """A pipe table of ``frame`` (floats rounded to ``digits``, NaN as a dash, bools as ✓).

    Examples
    --------
    >>> print(markdown_table(pd.DataFrame({"a": [1.234], "b": [True]})))
    | a | b |
    |---|---|
    | 1.23 | ✓ |
    """
    header = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    body = ["| " + " | ".join(_cell(v, digits) for v in row) + " |"
            for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *body])


def _table1_frames(table1: list[dict]) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    full = pd.DataFrame(table1)
    headline = full[["model", "PGC", "PSS", "IoU", "Precision", "Recall", "mIoU"]]
    per_class = full.set_index("model")[list(CLASS_NAMES[1:])].T.reset_index()
    per_class = per_class.rename(columns={"index": "class"})
    return full, headline, per_class


def _depth_up_verdict(headline: pd.DataFrame, steps: int, n_train: int) -> str:
    by_model = headline.set_index("model")
    change = {k: float(by_model.loc["depth-up", k] - by_model.loc["base", k])
              for k in ("IoU", "Precision", "Recall", "mIoU")}
    d_iou, d_miou = change["IoU"], change["mIoU"]
    lines = [f"Depth-UP against the base model on this run: IoU {d_iou:+.2f}, mIoU "
             f"{d_miou:+.2f} points (precision {float(change['Precision']):+.2f}, recall "
             f"{float(change['Recall']):+.2f})."]
    if d_iou > 0 and d_miou > 0:
        lines.append("Both the geometry and the semantics improve, as in the paper's Table 1.")
    else:
        lines.append(
            "Depth-UP does not improve both numbers here, and we do not read the difference as "
            f"evidence either way: each network gets only {steps} steps on {n_train} scenes, "
            "several classes are never predicted by any variant (their IoU is 0 in every "
            "column below), so the comparison is dominated by how far each short training "
            "got; the demo does not measure the seed-to-seed spread. The synthetic depth error "
            "is also unbiased Gaussian noise, easier for a network to absorb from the binary "
            "grid than the biased, heavy-tailed errors of a real monocular network.")
    return " ".join(lines)


def _table2_frame(table2) -> pd.DataFrame:
    records = []
    for result in table2:
        records.append({"model": result.model, "method": result.name, "CovGap": result.covgap,
                        "AvgSize": result.avgsize})
    return pd.DataFrame(records)


def _class_coverage_frame(table2) -> pd.DataFrame:
    parts = []
    for result in table2:
        table = result.table.copy()
        table.insert(0, "class_id", np.arange(len(table)))
        table.insert(0, "method", result.name)
        table.insert(0, "model", result.model)
        parts.append(table)
    return pd.concat(parts, ignore_index=True)


def _coverage_view(coverage: pd.DataFrame, model: str, method: str) -> pd.DataFrame:
    part = coverage[(coverage["model"] == model) & (coverage["method"] == method)]
    part = part[(part["class_id"] > 0) & (part["support"] > 0)]
    columns = ["class", "calibration_support", "support", "target_coverage", "coverage",
               "mean_set_size"]
    if "occupied_recall" in part:
        columns += ["occupied_recall", "semantic_alpha"]
    return part[columns]


def _stage_table(clock) -> pd.DataFrame:
    return pd.DataFrame({"stage": list(clock.stages), "seconds": list(clock.stages.values())})


def write_report(out: Path, *, config: DemoConfig, table1, table2, notes, alphas, sweep,
                 tradeoff, no_cp, voxel_split, sigma, figures, split, clock) -> dict:
    """Write every CSV and ``report.md`` into ``out``; return the summary dict."""
    full, headline, per_class = _table1_frames(table1)
    full.to_csv(out / "table1_ssc.csv", index=False)
    cp = _table2_frame(table2)
    cp.to_csv(out / "table2_cp.csv", index=False)
    coverage = _class_coverage_frame(table2)
    coverage.to_csv(out / "table2_class_coverage.csv", index=False)
    voxel_coverage = _class_coverage_frame([voxel_split])
    voxel_coverage.to_csv(out / "table2_voxel_split_coverage.csv", index=False)
    alpha_frame = pd.DataFrame({"class_id": np.arange(len(CLASS_NAMES)), "class": CLASS_NAMES,
                                "alpha_base": alphas["base"],
                                "alpha_depth_up": alphas["depth-up"]})
    alpha_frame.to_csv(out / "table2_alpha.csv", index=False)
    sweep.to_csv(out / "fig5_scale_sweep.csv", index=False)
    tradeoff.to_csv(out / "fig4_tradeoff.csv", index=False)
    sigma_frame = pd.DataFrame([sigma])
    sigma_frame.to_csv(out / "sigma_head.csv", index=False)
    wall = clock.total()

    rare_names = ", ".join(f"{CLASS_NAMES[c]} ({c})" for c in RARE_CLASSES)
    base_notes = notes["base"]
    rare_alpha = alphas["base"][list(base_notes["rare_classes"])]
    occupied_alpha = (even_occupied_alpha(rare_alpha) if config.occupied_alpha_rule == "even"
                      else np.full(rare_alpha.shape, float(config.occupied_alpha_rule)))
    rare_used = ", ".join(f"{CLASS_NAMES[c]}: α = {alphas['base'][c]:.3f}, α_o = {a:.3f}"
                          for c, a in zip(base_notes["rare_classes"], occupied_alpha,
                                                     strict=True))
    dropped = [CLASS_NAMES[c] for c in RARE_CLASSES if c not in base_notes["rare_classes"]]
    warnings_text = sorted(set(w for n in notes.values() for w in n["warnings"]))
    grid = tuple(int(round(e / config.voxel_size)) for e in (51.2, 51.2, 6.4))

    lines = [
        "# α-OCC end-to-end demo on synthetic data",
        "",
        "Depth uncertainty → probabilistic voxels → an occupancy network with and without "
        "Depth-UP → SCP / CCCP / HCP on its outputs, on scenes generated by "
        "`hcp.occ.synthetic` (nothing downloaded). Every number below was measured in this run; "
        "the synthetic world was not tuned for the method.",
        "",
        "## Run",
        "",
        f"* preset: {'quick' if config.quick else 'default'}, seed **{config.seed}**, "
        f"torch threads {config.threads} (CPU), torch {torch.__version__}, "
        f"Python {platform.python_version()}",
        f"* grid {config.voxel_size} m → {grid[0]} × {grid[1]} × {grid[2]} voxels; camera "
        f"downscale {config.downscale:g} → {int(round(1241 / config.downscale))} × "
        f"{int(round(376 / config.downscale))} pixels",
        f"* {config.n_train} training scenes, {config.n_val} validation scenes split by scene "
        f"into {len(split['calibration'])} calibration ({split['calibration_rows']} seen "
        f"voxels) and {len(split['test'])} test ({split['test_rows']} seen voxels) scenes",
        f"* wall time **{wall:.1f} s**",
        "",
        "<details><summary>full configuration and stage timings</summary>",
        "",
        markdown_table(pd.DataFrame({"setting": list(config.as_dict()),
                                     "value": [str(v) for v in config.as_dict().values()]})),
        "",
        markdown_table(_stage_table(clock)),
        "",
        "</details>",
        "",
        "## 1. Depth uncertainty (direct modeling)",
        "",
        "The frozen depth model is the synthetic `DepthErrorModel`: it hands over d̂. A σ̂ head "
        "(`DepthStdHead`, inputs RGB, d̂ and 1/d̂) is trained with the Gaussian KL loss "
        "(`fit_std_head`) on the training frames and evaluated on the validation pixels with a "
        "hit. For reference: the loss with the best constant σ, and with the true σ of the "
        "error model (the floor). `z_std` is the std of (d − d̂)/σ̂ (1 = calibrated).",
        "",
        markdown_table(sigma_frame, 3),
        "",
        "## 2. Table 1 analogue: SSC accuracy, base vs Depth-UP, and the ablation",
        "",
        "Geometry IoU / precision / recall (occupied vs empty) and mIoU over the 19 semantic "
        "classes, in %, accumulated over all validation scenes, unseen voxels (255) ignored. "
        "Every network has the same architecture, seed, data, crops and step budget "
        f"({config.steps} AdamW steps); PGC replaces the binary grid of d̂ by the probabilistic "
        "grid of (d̂, σ̂), PSS adds the depth-feature encoder on (d̂, σ̂).",
        "",
        markdown_table(headline),
        "",
        _depth_up_verdict(headline, config.steps, config.n_train),
        "",
        "Per-class IoU (%):",
        "",
        markdown_table(per_class, 1),
        "",
        "## 3. Table 2 analogue: SCP, CCCP and HCP",
        "",
        f"* Targets: α_y = λ × (argmax error rate of the model on class y over the calibration "
        f"voxels), λ = {config.scale}, floored at 1e-4 (`scaled_error_alpha`). \"HCP*\" is HCP "
        "on the Depth-UP model at the **base** model's α (the paper's \"Ours*\"); the Depth-UP "
        "block's SCP / CCCP / HCP use the Depth-UP model's own α.",
        f"* SCP's single α is the marginal error the targets imply, Σ_y π_y α_y over the "
        f"occupied classes' calibration frequencies (`marginal_alpha`): "
        f"{base_notes['scp_alpha']:.4f} (base), {notes['depth-up']['scp_alpha']:.4f} "
        "(Depth-UP).",
        f"* HCP: rare classes {rare_names}; KL geometric score, ε = {config.epsilon:g}; the "
        + ("rare classes' occupied α follows the **even** split, 1 − α_o = sqrt(1 − α_y)"
           if config.occupied_alpha_rule == "even" else
           f"rare classes' occupied α is **{config.occupied_alpha_rule:g}** (the estimator's "
           "default; the even split 1 − α_o = sqrt(1 − α_y) would give the rare classes, which "
           "the network mostly gets wrong, a large α_o and a narrow gate)")
        + ", and every other class gets the calibration miss rate "
        f"(Algorithm 1). Base model: {rare_used}."
        + (f" Not used (no calibration voxel): {', '.join(dropped)}." if dropped else ""),
        "* CovGap: mean over occupied classes present in the test voxels of |c_y − (1 − α_y)|; "
        "AvgSize: mean over all test voxels of the set size without the empty class.",
        "",
        markdown_table(cp, 3),
        "",
    ]
    if warnings_text:
        lines += ["HCP reported these targets as unattainable through its geometric gate (their "
                  "coverage is capped by the occupied recall of the gate):", ""]
        lines += [f"* {w}" for w in warnings_text]
        lines.append("")
    lines += [
        "Per-class coverage of HCP on the base model (test voxels):",
        "",
        markdown_table(_coverage_view(coverage, "base", "HCP"), 3),
        "",
        "and of CCCP:",
        "",
        markdown_table(_coverage_view(coverage, "base", "CCCP"), 3),
        "",
        "All methods and classes: `table2_class_coverage.csv`; the targets: "
        "`table2_alpha.csv`.",
        "",
        "Voxels of one scene are correlated (one truck is hundreds of voxels), so with "
        f"{len(split['calibration'])} calibration scenes a class's coverage scatters around its "
        "target far more than a binomial model of independent voxels allows, for CCCP and HCP "
        "alike. The guarantee is for exchangeable calibration and test rows; the same voxels "
        "split at random **by voxel** (30 % / 70 %) give HCP on the base model, at the same "
        f"targets (CovGap {voxel_split.covgap:.3f}, AvgSize {voxel_split.avgsize:.3f}; "
        "`table2_voxel_split_coverage.csv`):",
        "",
        markdown_table(_coverage_view(voxel_coverage, voxel_split.model, "HCP"), 3),
        "",
        "## 4. Figure 4 analogue: geometry IoU vs occupied recall of a rare class",
        "",
        "For each geometric score (KL, class = `lac`, occupied) the occupied-recall target of "
        "one rare class is swept over "
        f"{', '.join(f'{100 * t:.0f} %' for t in config.recall_targets)} (occupied α = 1 − "
        "target), HCP's geometric level is calibrated on that class alone, and the test voxels' "
        "occupied-vs-empty decision (`predict_occupied`) is scored by IoU (`hcp.tradeoff`). The "
        f"dashed line is the argmax's IoU: {100 * no_cp['base']['iou']:.2f} % (base), "
        f"{100 * no_cp['depth-up']['iou']:.2f} % (Depth-UP); the star is the argmax's own "
        "occupied recall of the class.",
        "",
        f"![Figure 4, base]({figures['tradeoff']})",
        "",
        f"![Figure 4, Depth-UP]({figures['tradeoff_depth_up']})",
        "",
        markdown_table(tradeoff.drop(columns=["threshold"]) if len(tradeoff) else tradeoff, 3),
        "",
        "## 5. Figure 5 analogue: CovGap and AvgSize against λ (base model)",
        "",
        f"![Figure 5]({figures['sweep']})",
        "",
        markdown_table(sweep, 3),
        "",
        "## 6. One test scene",
        "",
        "Camera image, σ̂ of the trained head next to the error model's true σ, and bird's-eye "
        "views (highest occupied class per column, seen voxels) of the ground truth, the base "
        "and Depth-UP argmax predictions, and the voxels where HCP's set (base model, Table 2 "
        "calibration) contains person or bicyclist.",
        "",
        f"![scene]({figures['scene']})",
        "",
        "## Training curves",
        "",
        f"![training]({figures['training']})",
        "",
        "Files: `table1_ssc.csv`, `table2_cp.csv`, `table2_class_coverage.csv`, "
        "`table2_voxel_split_coverage.csv`, "
        "`table2_alpha.csv`, `fig4_tradeoff.csv`, `fig5_scale_sweep.csv`, `sigma_head.csv`, "
        "`summary.json`.",
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))

    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in config.as_dict().items()},
        "table1": {row["model"]: {k: float(row[k]) for k in ("IoU", "Precision", "Recall",
                                                               "mIoU")} for row in table1},
        "table2": {f"{r.model}/{r.name}": {"CovGap": float(r.covgap),
                                           "AvgSize": float(r.avgsize)} for r in table2},
        "voxel_split_hcp": {"CovGap": float(voxel_split.covgap),
                            "AvgSize": float(voxel_split.avgsize)},
        "scp_alpha": {"base": float(base_notes["scp_alpha"]),
                      "depth-up": float(notes["depth-up"]["scp_alpha"])},
        "sigma": {k: float(v) for k, v in sigma.items()},
        "no_cp_iou": {k: float(v["iou"]) for k, v in no_cp.items()},
        "timings": dict(clock.stages),
        "wall_time_s": wall,
        "out_dir": str(out),
    }


def summary_text(summary: dict) -> str:
    """A few lines for the terminal."""
    lines = [f"α-OCC demo finished in {summary['wall_time_s']:.1f} s → {summary['out_dir']}"
             "/report.md"]
    for model, row in summary["table1"].items():
        lines.append(f"  {model:9s} IoU {row['IoU']:6.2f}  mIoU {row['mIoU']:6.2f}")
    for key, row in summary["table2"].items():
        lines.append(f"  {key:14s} CovGap {row['CovGap']:.3f}  AvgSize {row['AvgSize']:.3f}")
    return "\n".join(lines)
