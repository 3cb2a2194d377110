"""Formatting the demo's report: its prose templates, pipe tables, "mean ± std" cells,
strict JSON values."""

from __future__ import annotations

import functools
import math
import re
from importlib import resources

import numpy as np
import pandas as pd

from hcp.demo.per_scan import METHODS

__all__ = ["template", "concat", "markdown_table", "mean_std_table", "mean_std_cell", "percent",
           "signed", "beyond_noise", "paired_change", "json_ready", "risk_spread_frame",
           "risk_figure_name", "unattainable_text"]


#: Headroom below this share of CCCP's set entries outside the gate counts as "near zero".
SMALL_HEADROOM = 0.02


@functools.cache
def _templates() -> dict[str, str]:
    text = resources.files("hcp.demo").joinpath("report_templates.md").read_text("utf-8")
    parts = re.split(r"^<!-- ([a-z0-9_]+) -->\n", text, flags=re.MULTILINE)
    return {name: body.strip("\n") for name, body in zip(parts[1::2], parts[2::2], strict=True)}


def template(name: str, **fields) -> str:
    """The report snippet ``name`` of ``report_templates.md`` filled with ``fields``.

    Examples
    --------
    >>> template("headroom_small").startswith("near zero")
    True
    """
    return _templates()[name].format(**fields)


def concat(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """``pd.concat`` that accepts an empty list or empty frames."""
    frames = [f for f in frames if len(f)]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _cell(value, digits: int) -> str:
    if isinstance(value, bool | np.bool_):
        return "✓" if value else ""
    if isinstance(value, float | np.floating):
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


def _mean_std(values, digits: int) -> str:
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return "–"
    if values.size == 1:
        return f"{values[0]:.{digits}f}"
    return f"{values.mean():.{digits}f} ± {values.std(ddof=1):.{digits}f}"


def mean_std_table(frame: pd.DataFrame, by, columns, digits: int = 2) -> pd.DataFrame:
    """Per group of ``by`` (in order of appearance): "mean ± std" of each column over rows.

    The std is the sample standard deviation (ddof 1); a single row gives its value alone.

    Examples
    --------
    >>> frame = pd.DataFrame({"m": ["a", "a", "b"], "x": [1.0, 3.0, 2.0]})
    >>> mean_std_table(frame, "m", ["x"], 1).values.tolist()
    [['a', '2.0 ± 1.4'], ['b', '2.0']]
    """
    keys = [by] if isinstance(by, str) else list(by)
    records = []
    for key, part in frame.groupby(keys, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        records.append({**dict(zip(keys, key, strict=True)),
                        **{c: _mean_std(part[c].to_numpy(), digits) for c in columns}})
    return pd.DataFrame(records)


def mean_std_cell(entry: dict, field: str, digits: int = 3) -> str:
    """"mean ± std" of a summary entry's ``field`` (``field_std`` beside it)."""
    mean, std = entry.get(field), entry.get(f"{field}_std")
    if mean is None or not np.isfinite(mean):
        return "–"
    if std is None or not np.isfinite(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def percent(x: float) -> str:
    return f"{100 * x:.1f} %"


def paired_change(table2: dict, key: str, reference: str) -> tuple[float, float, int]:
    """Mean and std over split seeds of 100 (AvgSize[key] − AvgSize[reference]) / reference."""
    new = np.asarray(table2[key]["per_seed"]["AvgSize"], dtype=np.float64)
    old = np.asarray(table2[reference]["per_seed"]["AvgSize"], dtype=np.float64)
    change = 100 * (new - old) / old
    return float(change.mean()), float(change.std(ddof=1)) if change.size > 1 else math.nan, \
        change.size


def signed(mean: float, std: float) -> str:
    return f"{mean:+.2f}" + (f" ± {std:.2f}" if math.isfinite(std) else "")


def beyond_noise(mean: float, std: float, n: int, least: float = 0.0) -> bool:
    spread = 2 * std / math.sqrt(n) if math.isfinite(std) else 0.0
    return abs(mean) > max(spread, least)


def json_ready(value):
    """NaN / inf as None, numpy scalars as Python numbers, tuples as lists (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _plus_minus(spread: dict) -> str:
    """``{"mean", "std"}`` as "m ± s" (3 decimals; "–" where undefined)."""
    mean, std = spread.get("mean"), spread.get("std")
    if mean is None:
        return "–"
    return f"{mean:.3f}" if std is None else f"{mean:.3f} ± {std:.3f}"


def risk_spread_frame(risk: dict) -> pd.DataFrame:
    """The per-scan numbers over every split seed (``risk[family]["over_splits"]``, from
    :func:`hcp.demo.per_scan.aggregate_risk`) as one row per family, class and method.

    Examples
    --------
    >>> entry = {"n_ok": 2, "mean_miss_rate": {"mean": 0.1, "std": 0.02},
    ...          "share_above_target": {"mean": 0.2, "std": None},
    ...          "share_above_target_with_class": {"mean": None, "std": None},
    ...          "pooled_miss_rate": {"mean": 0.05, "std": 0.01}}
    >>> risk = {"f": {"over_splits": {"n_splits": 2, "classes": {"person": {
    ...     "voxel_gate": entry}}}}}
    >>> risk_spread_frame(risk).iloc[0].tolist()
    ['f', 'person', 'voxel-level gate', '2 of 2', '0.100 ± 0.020', '0.200', '–', '0.050 ± 0.010']
    """
    records = []
    for family, part in risk.items():
        over = part.get("over_splits", {})
        for name, entry in over.get("classes", {}).items():
            for key, label in METHODS.items():
                if key not in entry:
                    continue
                method = entry[key]
                records.append({
                    "family": family, "class": name, "method": label,
                    "splits fitted": f"{method['n_ok']} of {over['n_splits']}",
                    "mean miss rate (all scans)": _plus_minus(method["mean_miss_rate"]),
                    "above α_o (all)": _plus_minus(method["share_above_target"]),
                    "above α_o (with class)": _plus_minus(
                        method["share_above_target_with_class"]),
                    "pooled miss rate": _plus_minus(method["pooled_miss_rate"])})
    return pd.DataFrame(records)


def unattainable_text(headroom: dict) -> str:
    """The headroom paragraph's sentence on the targets no calibration set can certify
    (``headroom["unattainable_classes"]``, from :func:`hcp.tradeoff.gate_headroom`)."""
    classes = headroom.get("unattainable_classes") or {}
    if not classes:
        return template("headroom_attainable")
    return template("headroom_unattainable", share=percent(headroom["cccp_mass_unattainable"]),
                    names=", ".join(f"{name} ({v['rows']} calibration voxels, needs "
                                    f"{v['rows_needed']})" for name, v in classes.items()))


def risk_figure_name(family: str, first: str) -> str:
    """The per-scan figure of ``family`` (the first family's has the plain name)."""
    return "fig_risk_per_scan.png" if family == first else f"fig_risk_per_scan_{family}.png"
