"""Writing the demo's report: ``report.md``, CSV tables and the summary numbers.

:class:`ReportWriter` gets one call per stage of the pipeline; each call writes that stage's
CSV tables and rewrites ``report.md`` with every section finished so far, so an interrupted
or still running demo leaves a readable report of what it has done. The prose lives in
``report_templates.md`` (named blocks with ``{field}`` slots); this module computes the fields.
"""

from __future__ import annotations

import math
import platform
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from hcp.demo.config import RARE_CLASSES, VARIANTS, DemoConfig
from hcp.demo.figures import PAPER_CLAIM
from hcp.demo.per_scan import METHODS
from hcp.demo.summary_section import reference_profile, summary_section
from hcp.demo.tables import (
    SMALL_HEADROOM,
    beyond_noise,
    concat,
    json_ready,
    markdown_table,
    mean_std_table,
    paired_change,
    percent,
    risk_figure_name,
    risk_spread_frame,
    signed,
    template,
    unattainable_text,
)
from hcp.demo.tables import mean_std_cell as _ms
from hcp.occ.synthetic import (
    CLASS_NAMES,
    SEMANTIC_KITTI_OCCUPIED_SHARE,
    group_share,
    occupied_share,
)

_ANSWERS = {"background_leaf": "empty leaf", "occupied_leaf": "occupied leaf",
            "internal": "coarse node", "root": "root", "empty_set": "empty set"}


__all__ = ["concat", "markdown_table", "mean_std_table", "ReportWriter", "summary_text",
           "risk_figure_name", "template"]

_METRICS = ("IoU", "Precision", "Recall", "mIoU")


def _names(classes) -> str:
    return ", ".join(CLASS_NAMES[c] for c in classes) if len(classes) else "none"


class ReportWriter:
    """Builds ``report.md`` section by section and writes the CSVs of each stage."""

    _ORDER = ("summary", "world", "sigma", "table1", "table2", "range", "tradeoff", "sweep",
              "scene", "risk", "tree", "training", "run")

    def __init__(self, out: Path, config: DemoConfig, weights: dict) -> None:
        self.out = Path(out)
        self.config = config
        self.weights = weights
        self.first = next(iter(weights))
        self.train = weights[self.first].config
        self.sections: dict[str, str] = {}
        self.summary: dict = {"families": {f: {} for f in weights},
                              "split_seeds": list(config.split_seeds),
                              "n_table1": config.n_table1}
        self.files: list[str] = []

    # -- plumbing ---------------------------------------------------------------------------
    def _csv(self, frame: pd.DataFrame, name: str) -> None:
        frame.to_csv(self.out / name, index=False)
        self.files.append(name)

    def _set(self, key: str, text: str) -> None:
        self.sections[key] = text
        self._write()

    def _write(self) -> None:
        from hcp.demo.training import world_fingerprint

        parts = [template("head", weights=self._provenance())]
        stale = [f for f, w in self.weights.items() if w.meta.get("world") != world_fingerprint()]
        if stale:
            parts.append(template("stale", families=", ".join(stale)))
        parts += [self.sections[key] for key in self._ORDER if key in self.sections]
        (self.out / "report.md").write_text("\n\n".join(parts) + "\n", encoding="utf-8")

    def _provenance(self) -> str:
        items = []
        for family, shipped in self.weights.items():
            meta = shipped.meta
            dirty = ", with uncommitted changes" if meta.get("dirty") else ""
            items.append(f"{family}: `{self._label(shipped)}`, trained by "
                         f"`{meta.get('command', '?')}` at commit "
                         f"`{str(meta.get('commit', 'unknown'))[:12]}`{dirty}")
        return "; ".join(items)

    @staticmethod
    def _label(shipped) -> str:
        from hcp.demo.training import default_weights_dir

        folder = Path(shipped.folder).resolve()
        shipped_root = default_weights_dir()
        if folder == shipped_root or folder.parent == shipped_root:
            return "hcp/demo/weights" + ("" if folder == shipped_root else f"/{folder.name}")
        return str(folder)

    def _family(self, family: str) -> dict:
        return self.summary["families"][family]

    # -- stages -----------------------------------------------------------------------------
    def world(self, scenes, calibration_scenes, test_scenes, occluded_fraction: float) -> None:
        """The world, the labelling protocol and the scene split."""
        train, shape = self.train, self.train.grid_shape
        scored = scenes.labels != 255
        occupied = scored & (scenes.labels != 0)
        self.summary.update(occluded_fraction=occluded_fraction,
                            scored_fraction=float(scored.mean()),
                            occupied_fraction=float(occupied.sum() / scored.sum()))
        share = occupied_share(scenes.labels)
        self.summary["world"] = {"occupied_share": share,
                                 "semantic_kitti_occupied_share": SEMANTIC_KITTI_OCCUPIED_SHARE}
        ours, theirs = group_share(share), group_share(SEMANTIC_KITTI_OCCUPIED_SHARE)
        self.n_cal, self.n_test = len(calibration_scenes), len(test_scenes)
        self.cached = scenes.cached
        self._set("world", template(
            "world", voxel_size=f"{train.voxel_size:g}", grid=" × ".join(map(str, shape)),
            downscale=f"{train.downscale:g}",
            camera=f"{round(1241 / train.downscale)} × {round(376 / train.downscale)}",
            occluded=percent(occluded_fraction), scored=percent(float(scored.mean())),
            occupied=percent(self.summary["occupied_fraction"]),
            groups="; ".join(f"{g} {percent(ours[g])} ({percent(theirs[g])})" for g in ours),
            n_val=len(scenes), n_train=train.n_train, cached=scenes.cached,
            n_table1=self.config.n_table1, n_cal=self.n_cal, n_test=self.n_test,
            split_seeds=list(self.config.split_seeds)))

    def sigma(self, stats: dict) -> None:
        """Section 1: each family's σ̂ head."""
        frame = pd.DataFrame([{"family": f, **s} for f, s in stats.items()])
        self._csv(frame, "sigma_head.csv")
        self.summary["sigma"] = {k: float(v) for k, v in stats[self.first].items()}
        for family, values in stats.items():
            self._family(family)["sigma"] = {k: float(v) for k, v in values.items()}
        self._set("sigma", template("sigma", table=markdown_table(frame, 3)))

    def table1(self, rows: dict) -> None:
        """Section 2: SSC accuracy of every family's variants, mean ± std over training seeds."""
        flat = pd.DataFrame([{"family": f, **{k: v for k, v in r.items() if k != "by_range"}}
                             for f, family_rows in rows.items() for r in family_rows])
        self._csv(flat, "table1_ssc_per_seed.csv")
        headline = mean_std_table(flat, ["family", "model"], [*_METRICS, "occluded_iou"], 2)
        flags = {name: (pgc, pss) for name, pgc, pss in VARIANTS}
        headline.insert(2, "PGC", [flags[m][0] for m in headline["model"]])
        headline.insert(3, "PSS", [flags[m][1] for m in headline["model"]])
        headline = headline.rename(columns={"occluded_iou": "IoU (occluded voxels)"})
        self._csv(headline, "table1_ssc.csv")
        by_range = pd.DataFrame([{"family": f, "seed": r["seed"], "model": r["model"],
                                  "range_m": d, **v} for f, family_rows in rows.items()
                                 for r in family_rows for d, v in r["by_range"].items()])
        self._csv(by_range, "table1_by_range.csv")
        ranges = mean_std_table(by_range, ["family", "model", "range_m"],
                                ["iou", "precision", "recall", "miou"], 2).rename(columns={
            "range_m": "range (m)", "iou": "IoU", "precision": "Precision", "recall": "Recall",
            "miou": "mIoU"})
        per_class = flat.groupby(["family", "model"], sort=False)[list(CLASS_NAMES[1:])].mean()
        per_class = per_class.T.reset_index().rename(columns={"index": "class"})
        per_class.columns = ["class"] + [f"{f}/{m}" for f, m in per_class.columns[1:]]
        verdicts = []
        for family, part in flat.groupby("family", sort=False):
            summary = {}
            for model, group in part.groupby("model", sort=False):
                summary[model] = {k: float(group[k].mean()) for k in _METRICS}
                summary[model].update({f"{k}_std": float(group[k].std(ddof=1))
                                       if len(group) > 1 else float("nan") for k in _METRICS})
                summary[model]["per_seed"] = {str(int(s)): {k: float(r[k]) for k in _METRICS}
                                              for s, (_, r) in zip(group["seed"],
                                                                   group.iterrows(),
                                                                   strict=True)}
            self._family(family)["table1"] = summary
            self._family(family)["reference_profile"] = reference_profile(family, summary)
            self._family(family)["seeds"] = sorted(set(int(s) for s in part["seed"]))
            verdicts.append(self._depth_up_verdict(family, part))
        self.summary["table1"] = self._family(self.first)["table1"]
        self.summary["seeds"] = [int(s) for s in dict.fromkeys(
            flat[flat["family"] == self.first]["seed"])]
        n_seeds = len(self.summary["seeds"])
        spread = (f"mean ± std over the {n_seeds} training seeds (sample std)" if n_seeds > 1
                  else "one training seed; run without `--quick` for the spread over seeds")
        self._set("table1", template(
            "table1", n_table1=self.config.n_table1, spread=spread,
            table=markdown_table(headline), verdicts="\n".join(verdicts),
            ranges=markdown_table(ranges), per_class=markdown_table(per_class, 1)))

    def _depth_up_verdict(self, family: str, flat: pd.DataFrame) -> str:
        base = flat[flat["model"] == "base"].set_index("seed")
        full = flat[flat["model"] == "depth-up"].set_index("seed")
        parts, moves = [], []
        for metric in ("IoU", "mIoU"):
            difference = (full[metric] - base[metric]).to_numpy()
            std = float(difference.std(ddof=1)) if len(difference) > 1 else math.nan
            parts.append(f"{metric} {signed(float(difference.mean()), std)} points")
            moves.append(np.sign(difference.mean()) if len(difference) > 1 and beyond_noise(
                float(difference.mean()), std, len(difference)) else 0)
        if len(base) < 2:
            verdict = "With one seed there is no spread to judge the difference by."
        elif all(m > 0 for m in moves):
            verdict = "Both gains exceed twice their standard error: Depth-UP helps here."
        elif any(m < 0 for m in moves):
            verdict = "Depth-UP is worse beyond the seed spread on at least one of the two."
        elif any(m > 0 for m in moves):
            verdict = "One gain exceeds twice its standard error; the other is within noise."
        else:
            verdict = "Neither difference exceeds twice its standard error over seeds."
        return template("depth_up_verdict", family=family, differences=", ".join(parts),
                        verdict=verdict)

    def table2(self, conformal: dict) -> None:
        """Section 3: headroom, then SCP / CCCP / HCP per family, scene and voxel split."""
        config = self.config
        cp_rows, split_rows, coverage, voxel_coverage, alpha_rows, blocks = [], [], [], [], [], []
        for family, result in conformal.items():
            first = result["first"]
            for key, entry in result["table2"].items():
                model, method = key.split("/", 1)
                cp_rows.append({"family": family, "model": model, "method": method,
                                **{k: entry[k] for k in ("CovGap", "CovGap_std",
                                                         "CovGap_non_vacuous", "AvgSize",
                                                         "AvgSize_std")}})
            for record in result["per_seed"]:
                for split, block in (("scene", "table2"), ("voxel", "voxel_split")):
                    for key, numbers in record[block].items():
                        split_rows.append({"family": family, "split": split,
                                           "split_seed": record["seed"], "key": key, **numbers,
                                           "floor_CovGap": record["floor"][split]["CovGap"]})
            coverage.append(_class_coverage_frame(first["results"], family))
            voxel_coverage.append(_class_coverage_frame([first["voxel_hcp"]], family))
            alpha_rows.append(pd.DataFrame({"family": family, "class_id": np.arange(
                len(CLASS_NAMES)), "class": CLASS_NAMES, "alpha_base": first["alpha"]["base"],
                "alpha_depth_up": first["alpha"]["depth-up"]}))
            blocks.append(self._table2_family(family, result))
        self._csv(pd.DataFrame(cp_rows), "table2_cp.csv")
        self._csv(pd.DataFrame(split_rows), "table2_splits.csv")
        self._csv(concat(coverage), "table2_class_coverage.csv")
        self._csv(concat(voxel_coverage), "table2_voxel_split_coverage.csv")
        self._csv(concat(alpha_rows), "table2_alpha.csv")
        self.summary["table2"] = self._family(self.first)["table2"]
        first = conformal[self.first]["first"]
        notes = first["notes"]
        self.summary["scp_alpha"] = {k: float(v["scp_alpha"]) for k, v in notes.items()
                                     if k != "depth-up*"}
        self.summary["non_vacuous_classes"] = {k: [CLASS_NAMES[c] for c in v]
                                               for k, v in first["non_vacuous"].items()}
        rule = config.occupied_alpha_rule
        rule_text = ("the **even split** 1 − α_o = sqrt(1 − α_y)" if rule == "even" else
                     f"**α_o = {rule:g}** for each rare class (the gate keeps "
                     f"{1 - float(rule):.0%} of each rare class's voxels)")
        self._set("table2", template(
            "table2", scale=config.scale, scp_alpha=f"{notes['base']['scp_alpha']:.4f}",
            rare=_names(notes["base"]["rare_classes"]), epsilon=f"{config.epsilon:g}",
            rule_text=rule_text, floor_draws=config.floor_draws, families="\n\n".join(blocks)))

    def _table2_family(self, family: str, result: dict) -> str:
        head, first = result["headroom"], result["first"]
        record = self._family(family)
        record.update(table2=result["table2"], voxel_split=result["voxel_split"],
                      table2_floor=result["table2_floor"], headroom=head,
                      figure4=result["figure4"])
        self.summary.setdefault("figure4", {})[family] = result["figure4"]

        def view(block: dict) -> pd.DataFrame:
            return pd.DataFrame([{"model/method": key, "CovGap": _ms(e, "CovGap"),
                                  "CovGap (non-vacuous)": _ms(e, "CovGap_non_vacuous"),
                                  "AvgSize": _ms(e, "AvgSize")} for key, e in block.items()])

        hcp = next(r for r in first["results"] if r.model == "base" and r.name == "HCP")
        cccp = next(r for r in first["results"] if r.model == "base" and r.name == "CCCP")
        same = float(np.all(hcp.sets[:, 1:] == cccp.sets[:, 1:], axis=1).mean())
        record["hcp_equals_cccp"], record["hcp_flagged"] = same, float(hcp.occupied.mean())
        if family == self.first:
            self.summary.update(hcp_equals_cccp=same, hcp_flagged=record["hcp_flagged"])
        change, std, _ = paired_change(result["table2"], "base/HCP", "base/CCCP")
        table2 = result["table2"]
        auc = "; ".join(f"{c} {v['geometric']:.3f} / {v['probability']:.3f}"
                        for c, v in head["rare_vs_empty_auc"].items())
        text = template(
            "table2_family", family=family, level=f"{head['occupied_alpha']:g}",
            flagged=percent(head["flagged_share"]), kept=percent(head["occupied_share"]),
            headroom_pct=f"{100 * head['cccp_mass_outside_gate']:.2f} %",
            headroom=head["cccp_mass_outside_gate"], auc=auc,
            prediction=template("headroom_small" if head["cccp_mass_outside_gate"]
                                < SMALL_HEADROOM else "headroom_large"),
            unattainable=unattainable_text(head),
            n_splits=len(result["per_seed"]),
            floor_scene=_ms(result["table2_floor"]["scene"], "CovGap"),
            floor_voxel=_ms(result["table2_floor"]["voxel"], "CovGap"),
            scene_table=markdown_table(view(table2)),
            voxel_table=markdown_table(view(result["voxel_split"])),
            outcome=template("outcome", hcp_size=_ms(table2["base/HCP"], "AvgSize"),
                             cccp_size=_ms(table2["base/CCCP"], "AvgSize"),
                             change=signed(change, std),
                             paper_size=_ms(table2["base/HCP paper"], "AvgSize"),
                             flagged_test=percent(record["hcp_flagged"]), same=percent(same)))
        warnings = sorted(set(first["notes"]["base"]["warnings"]))
        if warnings:
            text += "\n\n" + template("unattainable", items="\n".join(f"* {w}" for w in warnings))
        return text

    def by_range(self, frames: dict[str, pd.DataFrame], visibility: pd.DataFrame) -> None:
        """Section 4: coverage and set size by range and by visibility."""
        by_range = concat(list(frames.values()))
        self._csv(by_range, "table3_coverage_by_range.csv")
        self._csv(visibility, "table3_coverage_by_visibility.csv")
        self.summary["coverage_by_range"] = by_range.to_dict(orient="records")
        self._set("range", template("range", family=self.first,
                                    ranges=markdown_table(by_range, 3),
                                    visibility=markdown_table(visibility, 3)))

    def tradeoff(self, alpha_sweep: pd.DataFrame, tradeoff: pd.DataFrame, no_cp: dict,
                 base_results, claims: dict) -> None:
        """Section 5: HCP's α_o trade-off, the geometric scores (Figure 4), the paper's claim."""
        self._csv(alpha_sweep, "fig4_occupied_alpha.csv")
        self._csv(tradeoff, "fig4_tradeoff.csv")
        hcp = {r.name: r for r in base_results}
        rare = [CLASS_NAMES[c] for c in RARE_CLASSES if f"recall_{CLASS_NAMES[c]}" in alpha_sweep]
        best = _best_points(tradeoff)
        claim_lines = [template(
            "claim", family=f, recall_argmax=_ms(c, "person_recall_argmax", 1),
            recall_gate=_ms(c, "person_recall_gate", 1),
            gain=_ms(c, "person_recall_gain_pct", 1), iou_argmax=_ms(c, "iou_argmax", 1),
            iou_gate=_ms(c, "iou_gate", 1), iou_change=_ms(c, "iou_change_pct", 1))
            for f, c in claims.items()]
        self.claim_lines = claim_lines
        self._set("tradeoff", template(
            "tradeoff", family=self.first,
            targets=", ".join(percent(t) for t in self.config.recall_targets),
            argmax=", ".join(f"{n} {percent(no_cp['base'][n])}" for n in rare),
            sweep=markdown_table(alpha_sweep, 3), rule=self.config.occupied_alpha_rule,
            even_size=f"{hcp['HCP even'].avgsize:.3f}",
            even_gap=f"{hcp['HCP even'].covgap:.3f}",
            paper_claim=PAPER_CLAIM, claims="\n".join(claim_lines),
            iou_base=percent(no_cp["base"]["iou"]),
            iou_depth_up=percent(no_cp["depth-up"]["iou"]),
            best="; ".join(f"{r.rare_class} ({r.model}): target {percent(r.target_recall)} → "
                           f"IoU {100 * r.iou:.2f} % at recall {percent(r.achieved_recall)}"
                           for r in best.itertuples()) if len(best) else "none",
            tradeoff=markdown_table(tradeoff.drop(columns=["threshold"]) if len(tradeoff)
                                    else tradeoff, 3)))

    def sweep(self, sweep: pd.DataFrame) -> None:
        """Section 6: Figure 5."""
        self._csv(sweep, "fig5_scale_sweep.csv")
        self._set("sweep", template("sweep", family=self.first, table=markdown_table(sweep, 3)))

    def scene(self, frame: int) -> None:
        """Section 7: the scene figure."""
        self._set("scene", template("scene", frame=frame, family=self.first))

    def risk(self, risk: dict, table: pd.DataFrame) -> None:
        """Section 8: per-scan gate miss rates, voxel-level gate against risk control."""
        self._csv(table, "risk_per_scan.csv")
        self.summary["risk"] = risk
        records = []
        for family, part in risk.items():
            for name, entry in part["classes"].items():
                for key, label in METHODS.items():
                    method = entry.get(key, {})
                    every, holding = method.get("all_scans") or {}, \
                        method.get("scans_with_class") or {}
                    records.append({
                        "family": family, "class": name, "method": label,
                        "status": method.get("status"),
                        "pooled miss rate": method.get("pooled_miss_rate"),
                        "mean (all scans)": every.get("mean"),
                        "above α_o (all)": every.get("share_above_target"),
                        "scans with class": holding.get("n_scans"),
                        "mean (with class)": holding.get("mean"),
                        "above α_o (with class)": holding.get("share_above_target")})
        frame = pd.DataFrame(records).astype(object).where(lambda f: f.notna(), float("nan"))
        spread = risk_spread_frame(risk)
        notes = sorted({f"{f}: {n}" for f, part in risk.items() for n in part.get("notes", [])})
        figures = "\n\n".join(f"![per-scan miss rates, {f}]({risk_figure_name(f, self.first)})"
                               for f in risk)
        self._set("risk", template(
            "risk", target=next(iter(risk.values()))["target"], table=markdown_table(frame, 3),
            n_splits=next(iter(risk.values())).get("over_splits", {}).get("n_splits", 1),
            spread_table=markdown_table(spread, 3) if len(spread) else "",
            figures=figures, notes="\n".join(f"* {n}" for n in notes)))

    def tree(self, tree: dict, table: pd.DataFrame) -> None:
        """Section 9: SemanticKITTI's label tree against two-level HCP."""
        self._csv(table, "tree_node_coverage.csv")
        self.summary["tree"] = tree
        records, nodes = [], []
        for family, part in tree.items():
            for method, entry in part.get("methods", {}).items():
                answers = entry.get("answers", {})
                records.append({"family": family, "method": method,
                                "status": part.get("status"), "AvgSize": entry.get("AvgSize"),
                                "CovGap": entry.get("CovGap"),
                                **{label: answers.get(key) for key, label in _ANSWERS.items()}})
            for node, entry in part.get("nodes", {}).items():
                nodes.append({"family": family, "node": node, "support": entry.get("support"),
                              "coverage": entry.get("coverage"),
                              "target": entry.get("target_coverage"),
                              "precision": entry.get("precision"),
                              "two-level coverage": entry.get("two_level_coverage")})
        notes = sorted({f"{f}: {n}" for f, part in tree.items() for n in part.get("notes", [])}
                       | {f"{f}: {part['message']}" for f, part in tree.items()
                          if part.get("message")})
        self._set("tree", template(
            "tree", table=markdown_table(pd.DataFrame(records).fillna(float("nan")), 3),
            nodes=markdown_table(pd.DataFrame(nodes).fillna(float("nan")), 3),
            notes="\n".join(f"* {n}" for n in notes)))

    def finish(self, stages, occluded_fraction: float, cached: int) -> dict:
        """Training curves, run details and the summary section; returns the summary dict."""
        meta = self.weights[self.first].meta
        wall = stages.total()
        cpu = round(sum(stages.cpu.values()), 2)
        self.sections["training"] = template(
            "training", family=self.first, command=meta.get("command", "hcp demo train"),
            train_time=f"{meta.get('train_time_s', float('nan')):.0f}",
            jobs=meta.get("jobs", "?"))
        settings = pd.DataFrame(
            [{"setting": f"demo.{k}", "value": str(v)} for k, v in self.config.as_dict().items()]
            + [{"setting": f"train[{f}].{k}", "value": str(v)} for f, w in self.weights.items()
               for k, v in w.config.as_dict().items()])
        stage_table = pd.DataFrame({"stage": list(stages.stages),
                                    "wall (s)": list(stages.stages.values()),
                                    "CPU (s)": [stages.cpu[k] for k in stages.stages]})
        self.sections["run"] = template(
            "run", preset="quick" if self.config.quick else "default",
            families=", ".join(self.weights), seeds=self.summary["seeds"],
            threads=self.config.threads, torch=torch.__version__,
            python=platform.python_version(), wall=f"{wall:.1f}", cpu=f"{cpu:.1f}",
            cached=cached, n_val=self.config.n_val,
            files=", ".join(f"`{f}`" for f in dict.fromkeys(self.files)) + ", `summary.json`",
            stages=markdown_table(stage_table), settings=markdown_table(settings))
        records = {f: {"folder": self._label(w), "commit": w.meta.get("commit"),
                       "dirty": w.meta.get("dirty"), "command": w.meta.get("command"),
                       "train": w.config.as_dict()} for f, w in self.weights.items()}
        self.summary.update(
            config=self.config.as_dict(),
            weights={**records[self.first], "families": records},
            timings=dict(stages.stages), cpu_timings=dict(stages.cpu), wall_time_s=wall,
            cpu_time_s=cpu, scenes_cached=cached, out_dir=str(self.out))
        self.summary = json_ready(self.summary)
        self.sections["summary"] = summary_section(
            self.summary, self.config, self.n_cal, self.n_test,
            getattr(self, "claim_lines", []), has_risk="risk" in self.sections)
        self._write()
        return self.summary


def _best_points(tradeoff: pd.DataFrame) -> pd.DataFrame:
    """Per (model, rare class), the KL curve's point of highest IoU."""
    if not len(tradeoff):
        return tradeoff
    kl = tradeoff[tradeoff["score"] == "kl"]
    index = kl.groupby(["model", "rare_class"], sort=False)["iou"].idxmax()
    return kl.loc[index.to_numpy()]


def _class_coverage_frame(results, family: str) -> pd.DataFrame:
    parts = []
    for result in results:
        table = result.table.copy()
        table.insert(0, "class_id", np.arange(len(table)))
        table.insert(0, "method", result.name)
        table.insert(0, "model", result.model)
        table.insert(0, "family", family)
        parts.append(table)
    return pd.concat(parts, ignore_index=True)


def summary_text(summary: dict) -> str:
    """A few lines for the terminal."""
    lines = [f"α-OCC demo finished in {summary['wall_time_s']:.1f} s (CPU "
             f"{summary['cpu_time_s']:.1f} s) → {summary['out_dir']}/report.md"]
    for family, record in summary["families"].items():
        row = record["table1"]["base"]
        lines.append(f"  {family}: base IoU {row['IoU']:.2f}, mIoU {row['mIoU']:.2f}; headroom "
                     f"{record['headroom']['cccp_mass_outside_gate']:.4f}")
        for key in ("base/SCP", "base/CCCP", "base/HCP", "base/HCP paper"):
            entry = record["table2"][key]
            lines.append(f"    {key:15s} CovGap {_ms(entry, 'CovGap')}  AvgSize "
                         f"{_ms(entry, 'AvgSize')}")
    return "\n".join(lines)
