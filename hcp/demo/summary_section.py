"""The report's ``## Summary``: what each method achieved on each family, and the conclusion.

Every sentence is a block of ``report_templates.md`` chosen and filled from the numbers of
``summary.json`` (nothing here is hard-coded to one run's outcome).
"""

from __future__ import annotations

import math

import numpy as np

from hcp.demo.config import REFERENCE_PROFILES
from hcp.demo.figures import PAPER_CLAIM
from hcp.demo.tables import SMALL_HEADROOM, beyond_noise, paired_change, signed, template
from hcp.demo.tables import mean_std_cell as _ms

__all__ = ["summary_section"]


def summary_section(summary: dict, config, n_cal: int, n_test: int, claim_lines: list[str],
                    has_risk: bool) -> str:
    """The report's ``## Summary`` (at most 20 lines), generated from ``summary.json``'s numbers."""
    families, conclusions = [], []
    for family, record in summary["families"].items():
        t1, t2, voxel = record["table1"]["base"], record["table2"], record["voxel_split"]
        floor = record["table2_floor"]
        cell = {k.split("/")[1].replace(" ", "_"):
                f"{_ms(t2[k], 'CovGap')} / {_ms(t2[k], 'AvgSize')}"
                for k in ("base/SCP", "base/CCCP", "base/HCP", "base/HCP paper")}
        families.append(template(
            "summary_family", family=family, iou=_ms(t1, "IoU", 1), miou=_ms(t1, "mIoU", 1),
            precision=_ms(t1, "Precision", 1), recall=_ms(t1, "Recall", 1),
            reference=_reference_text(record.get("reference_profile")),
            headroom=record["headroom"]["cccp_mass_outside_gate"], **cell,
            floor_scene=_ms(floor["scene"], "CovGap"),
            floor_voxel=_ms(floor["voxel"], "CovGap"),
            **{f"voxel_{m}": _ms(voxel[f"base/{m}"], "CovGap") for m in ("SCP", "CCCP",
                                                                         "HCP")}))
        conclusions.append(_conclusion(family, record))
    return template(
        "summary", n_val=config.n_val, n_splits=len(config.split_seeds),
        n_cal=n_cal, n_test=n_test, scale=config.scale,
        n_table1=config.n_table1, family_lines="\n".join(families),
        conclusion_lines="\n".join(conclusions),
        section_lines="\n".join(line for line in (_risk_line(summary), _tree_line(summary))
                                if line),
        risk_pointer=("section \"Per-scan guarantees\"" if has_risk else
                      "`hcp.risk`; this run has no per-scan section"),
        paper_claim=PAPER_CLAIM,
        claim_lines="; ".join(line.lstrip("* ").rstrip(".")
                              for line in claim_lines) or "–")

def reference_profile(family: str, table1: dict) -> dict | None:
    """How the base network's Table 1 numbers sit against the family's reference profile.

    ``{metric: {"value", "target", "tolerance", "inside"}}`` for the metrics of
    :data:`~hcp.demo.config.REFERENCE_PROFILES` (``None`` for a family without one).

    Examples
    --------
    >>> row = {"IoU": 45.0, "mIoU": 9.0, "Precision": 70.0, "Recall": 75.0}
    >>> profile = reference_profile("voxformer-like", {"base": row})
    >>> [(name, entry["inside"]) for name, entry in profile.items()]
    [('IoU', True), ('mIoU', True), ('Precision', True), ('Recall', False)]
    >>> reference_profile("default", {"base": row}) is None
    True
    """
    targets = REFERENCE_PROFILES.get(family)
    if targets is None or "base" not in table1:
        return None
    out = {}
    for metric, (target, tolerance) in targets.items():
        value = float(table1["base"][metric])
        out[metric] = {"value": value, "target": target, "tolerance": tolerance,
                       "inside": bool(abs(value - target) <= tolerance)}
    return out


def _reference_text(profile: dict | None) -> str:
    if not profile:
        return ""
    inside = [m for m, e in profile.items() if e["inside"]]
    targets = " / ".join(f"{e['target']:g} ± {e['tolerance']:g}" for e in profile.values())
    verdict = ("all inside its band" if len(inside) == len(profile) else
               f"inside its band: {', '.join(inside) or 'none'}")
    return (f"; VoxFormer on SemanticKITTI, the target: {' / '.join(profile)} {targets} "
            f"({verdict})")


def _conclusion(family: str, record: dict) -> str:
    t2, head = record["table2"], record["headroom"]["cccp_mass_outside_gate"]
    change, std, n = paired_change(t2, "base/HCP", "base/CCCP")
    paper, paper_std, _ = paired_change(t2, "base/HCP paper", "base/CCCP")
    equal = not beyond_noise(change, std, n, least=1.0)
    name = (("conclusion_equal" if head < SMALL_HEADROOM else "conclusion_equal_headroom")
            if equal else "conclusion_smaller" if change < 0 else "conclusion_larger")
    text = template(name, family=family, change=signed(change if equal else abs(change), std),
                    headroom=head, headroom_pct=100 * head,
                    hcp_gap=_ms(t2["base/HCP"], "CovGap"),
                    cccp_gap=_ms(t2["base/CCCP"], "CovGap"),
                    paper_change=signed(paper, paper_std),
                    paper_gap=_ms(t2["base/HCP paper"], "CovGap"))
    scp = np.asarray(t2["base/SCP"]["per_seed"]["CovGap"], dtype=np.float64)
    cccp = np.asarray(t2["base/CCCP"]["per_seed"]["CovGap"], dtype=np.float64)
    difference = scp - cccp
    spread = float(difference.std(ddof=1)) if difference.size > 1 else math.nan
    verdict = (("SCP's is larger beyond the split spread" if difference.mean() > 0 else
                "SCP's is smaller beyond the split spread")
               if beyond_noise(float(difference.mean()), spread, difference.size)
               else "the two do not differ beyond the split spread")
    return text + "\n" + template("conclusion_scp", family=family,
                                  scp_gap=_ms(t2["base/SCP"], "CovGap"),
                                  cccp_gap=_ms(t2["base/CCCP"], "CovGap"),
                                  scp_verdict=verdict)


def _share(value) -> str:
    return "–" if value is None else f"{100 * value:.1f} %"


def _number(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _risk_line(summary: dict) -> str:
    """One line: person's per-scan miss rates under both gates, per family (mean ± std over
    the split seeds when the run has them, else the first split's)."""
    risk = summary.get("risk")
    if not risk:
        return ""
    items, n_splits = [], 1
    for family, part in risk.items():
        over = part.get("over_splits", {})
        person_over = over.get("classes", {}).get("person")
        person = part.get("classes", {}).get("person")
        if not person:
            continue
        if person_over:
            n_splits = over["n_splits"]
            numbers = []
            for key in ("voxel_gate", "risk_control"):
                entry = person_over.get(key, {})
                numbers.append((_spread(entry.get("mean_miss_rate", {}), _number),
                                _spread(entry.get("share_above_target", {}), _share),
                                entry.get("n_ok", 0)))
            items.append(template(
                "risk_item", family=family, gate_mean=numbers[0][0], gate_share=numbers[0][1],
                risk_mean=numbers[1][0] if numbers[1][2] else "not fitted",
                risk_share=numbers[1][1]))
            continue
        gate, control = person.get("voxel_gate", {}), person.get("risk_control", {})
        every = [(m.get("all_scans") or {}) for m in (gate, control)]
        items.append(template(
            "risk_item", family=family, gate_mean=_number(every[0].get("mean")),
            gate_share=_share(every[0].get("share_above_target")),
            risk_mean=_number(every[1].get("mean")) if control.get("status") == "ok"
            else f"not fitted ({control.get('status')})",
            risk_share=_share(every[1].get("share_above_target"))))
    if not items:
        return ""
    return template("risk_summary", target=next(iter(risk.values())).get("target"),
                    n_splits=n_splits, items="; ".join(items))


def _spread(entry: dict, show) -> str:
    """``{"mean", "std"}`` shown by ``show`` as "m ± s"."""
    mean, std = entry.get("mean"), entry.get("std")
    if mean is None:
        return "–"
    return show(mean) if std is None else f"{show(mean)} ± {show(std)}"


def _tree_line(summary: dict) -> str:
    """One line: where predict_node answers, and the human node's coverage, per family."""
    tree = summary.get("tree")
    if not tree:
        return ""
    items = []
    for family, part in tree.items():
        method = part.get("methods", {}).get("HCP tree") or part.get("methods", {}).get("HCP")
        if not method:
            continue
        human = part.get("nodes", {}).get("human", {})
        rare = method.get("rare_answers", {}).get("person", {})
        change = part.get("avgsize_change")
        items.append(template(
            "tree_item", family=family, internal=_share(method["answers"].get("internal")),
            rare_internal=_share(rare.get("internal")),
            human_coverage=_number(human.get("coverage")),
            human_target=_number(human.get("target_coverage")),
            change="–" if change is None else f"{change:+.4f}"))
    return template("tree_summary", items="; ".join(items)) if items else ""
