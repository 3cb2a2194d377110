"""Table 2 over many random splits: per split seed, by scene and by voxel, in parallel.

Each split seed's numbers depend only on the pooled rows and the seed, so the split seeds
after the first run in worker processes (they read the rows from memory-mapped ``.npy``
files) while the main process computes the first split in full: its per-class tables,
sets and estimators feed the report's detailed sections. The numbers do not depend on the
number of workers.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from hcp.alpha import even_occupied_alpha, scaled_error_alpha
from hcp.demo.config import RARE_CLASSES, DemoConfig
from hcp.demo.evaluation import (
    N_CLASSES,
    SceneRows,
    conformal_methods,
    iid_covgap_floor,
    non_vacuous_classes,
    voxel_split_rows,
)
from hcp.demo.per_scan import risk_section
from hcp.occ.synthetic import CLASS_NAMES
from hcp.tradeoff import gate_headroom, geometry_scores

__all__ = ["split_record", "SplitRunner", "over_seeds", "CALIBRATED"]

#: The two models whose probabilities are calibrated (Table 2, Figures 4-5).
CALIBRATED = ("base", "depth-up")

# Table 2's methods per model: (model, alpha of, methods of every split, of the first only,
# renames).
_TABLE2 = (("base", "base", ("SCP", "CCCP", "HCP", "HCP paper"), ("HCP even",), {}),
           ("depth-up", "base", ("HCP",), (), {"HCP": "HCP*"}),
           ("depth-up", "depth-up", ("SCP", "CCCP", "HCP"), ("HCP paper", "HCP even"), {}))
_VOXEL_METHODS = ("SCP", "CCCP", "HCP", "HCP paper")


def split_record(scene_rows: dict, calibration: np.ndarray, test: np.ndarray, seed: int,
                 config: DemoConfig, full: bool) -> tuple[dict, dict | None]:
    """One split seed of one family: Table 2 on the scene split and the voxel split, the iid
    floor of both, HCP's gate against the argmax (Figure 4's claim) and, for ``full``, the
    headroom and the first split's complete results (returned second); for the other seeds,
    the per-scan miss rates of :func:`hcp.demo.per_scan.risk_section` (``record["risk"]``:
    the first split's are computed by the pipeline, with its figure)."""
    common = dict(rare_classes=RARE_CLASSES, rule=config.occupied_alpha_rule,
                  epsilon=config.epsilon)
    split = {m: scene_rows[m].split(calibration, test) for m in CALIBRATED}
    alpha = {m: scaled_error_alpha(split[m].calibration_probabilities,
                                   split[m].calibration_labels, scale=config.scale)
             for m in CALIBRATED}
    non_vacuous = {m: non_vacuous_classes(split[m].calibration_probabilities,
                                          split[m].calibration_labels) for m in CALIBRATED}
    results, notes = [], {}
    for model, alpha_of, methods, first_only, names in _TABLE2:
        found, note = conformal_methods(
            split[model], alpha[alpha_of], model=model, non_vacuous=non_vacuous[alpha_of],
            methods=methods + (first_only if full else ()), names=names, tables=full,
            **common)
        results += found
        notes.setdefault(model if alpha_of == model else f"{model}*", note)
    base = split["base"]
    hcp = next(r for r in results if r.model == "base" and r.name == "HCP")
    gate = hcp.estimator.predict_occupied(base.test_probabilities) if hcp.occupied is None \
        else hcp.occupied
    claim = _claim_numbers(gate, base)
    voxel = voxel_split_rows(base, config.calibration_fraction, seed)
    voxel_results, _ = conformal_methods(voxel, alpha["base"], model="base",
                                         non_vacuous=non_vacuous["base"],
                                         methods=_VOXEL_METHODS, tables=full, **common)
    level = config.occupied_alpha_rule
    rare = notes["base"]["rare_classes"]
    if level == "even":  # the even split's gate at the rare classes' mean α_y
        level = float(even_occupied_alpha(np.array([np.mean(alpha["base"][rare])]))[0])
    record = {"seed": int(seed),
              "table2": {f"{r.model}/{r.name}": _numbers(r) for r in results},
              "voxel_split": {f"base/{r.name}": _numbers(r) for r in voxel_results},
              "floor": {"scene": _floor(base, alpha["base"], config, seed),
                        "voxel": _floor(voxel, alpha["base"], config, seed)},
              "figure4": claim}
    del voxel
    if not full:  # the per-scan miss rates (the first split's come with its figure)
        record["risk"] = risk_section(base, alpha["base"], list(RARE_CLASSES),
                                      occupied_alpha=float(level), epsilon=config.epsilon,
                                      model="base").summary
        return record, None
    table = gate_headroom(base.calibration_probabilities, base.calibration_labels,
                          rare_classes=rare, alpha=alpha["base"],
                          occupied_alpha=[float(level)], epsilon=config.epsilon)
    record["headroom"] = {
        "occupied_alpha": float(level),
        "cccp_mass_outside_gate": float(table["cccp_mass_outside_gate"].iloc[0]),
        "flagged_share": float(table["flagged_share"].iloc[0]),
        "occupied_share": float(table["occupied_share"].iloc[0]),
        "cccp_average_set_size": float(table.attrs["cccp_average_set_size"]),
        "rare_vs_empty_auc": {CLASS_NAMES[c]: v
                              for c, v in table.attrs["rare_vs_empty_auc"].items()},
        "unattainable_classes": {CLASS_NAMES[c]: v
                                 for c, v in table.attrs["unattainable_classes"].items()},
        "cccp_mass_unattainable": float(table.attrs["cccp_mass_unattainable"])}
    first = {"rows": split, "alpha": alpha, "non_vacuous": non_vacuous, "results": results,
             "notes": notes, "voxel_hcp": voxel_results[2], "calibration_scenes": calibration,
             "test_scenes": test}
    return record, first


def _numbers(result) -> dict:
    return {"CovGap": float(result.covgap),
            "CovGap_non_vacuous": float(result.covgap_non_vacuous),
            "AvgSize": float(result.avgsize)}


def _floor(rows, alpha, config: DemoConfig, seed: int) -> dict:
    return {"CovGap": iid_covgap_floor(np.bincount(rows.calibration_labels,
                                                   minlength=N_CLASSES),
                                       np.bincount(rows.test_labels, minlength=N_CLASSES),
                                       alpha, draws=config.floor_draws, seed=seed)}


def _claim_numbers(gate: np.ndarray, rows) -> dict:
    """The paper's Figure 4 claim on our network: HCP's KL gate at Table 2's α_o against the
    argmax without CP on the test rows; person occupied recall and geometry IoU (in %, and
    their relative changes in %)."""
    truth = rows.test_labels != 0
    argmax = np.argmax(rows.test_probabilities, axis=1) != 0
    argmax_iou = geometry_scores(argmax, truth)["iou"]
    gate_iou = geometry_scores(gate, truth)["iou"]
    numbers = {"iou_argmax": 100 * argmax_iou, "iou_gate": 100 * gate_iou,
               "iou_change_pct": 100 * (gate_iou - argmax_iou) / argmax_iou}
    for c in RARE_CLASSES:
        mine = rows.test_labels == c
        if not mine.any():
            continue
        name = CLASS_NAMES[c]
        before, after = float(argmax[mine].mean()), float(gate[mine].mean())
        numbers[f"{name}_recall_argmax"] = 100 * before
        numbers[f"{name}_recall_gate"] = 100 * after
        numbers[f"{name}_recall_gain_pct"] = 100 * (after - before) / before if before > 0 \
            else float("nan")
    return numbers


def over_seeds(records: list[dict], fields=("CovGap", "CovGap_non_vacuous", "AvgSize")
               ) -> dict:
    """``{key: {field: mean, field_std: sample std, "per_seed": {field: [...]}}}`` over the
    records of the split seeds (a key only some seeds have averages over those).

    Examples
    --------
    >>> over_seeds([{"a": {"x": 1.0}}, {"a": {"x": 3.0}}], ("x",))["a"]["x_std"]
    1.4142135623730951
    """
    keys = list(dict.fromkeys(k for record in records for k in record))
    merged = {}
    for key in keys:
        entry: dict = {"per_seed": {}}
        for field in fields:
            values = np.array([r[key][field] for r in records
                               if key in r and field in r[key]], dtype=np.float64)
            finite = values[np.isfinite(values)]
            entry[field] = float(finite.mean()) if finite.size else float("nan")
            entry[f"{field}_std"] = float(finite.std(ddof=1)) if finite.size > 1 \
                else float("nan")
            entry["per_seed"][field] = values.tolist()
        merged[key] = entry
    return merged


def _worker(task: tuple) -> tuple[str, dict]:
    folder, family, seed, calibration, test, config = task
    rows = {m: SceneRows(*(np.load(Path(folder) / f"{family}-{m}-{part}.npy", mmap_mode="r")
                           for part in ("p", "y", "i", "v", "o"))) for m in CALIBRATED}
    record, _ = split_record(rows, calibration, test, seed, config, full=False)
    return family, record


class SplitRunner:
    """Table 2 of every family over every split seed, the later seeds in worker processes.

    ``rows[family][model]`` are :class:`~hcp.demo.evaluation.SceneRows`; ``splits`` the
    ``(calibration, test)`` scene indices of each seed of ``config.split_seeds``. Entering
    starts ``config.threads - 1`` workers (at least one) on the split seeds after the first
    (none with one thread: then :meth:`collect` computes them itself); :meth:`first_split`
    computes a family's first split in full meanwhile, and :meth:`collect` waits for the
    workers and returns per family: ``per_seed`` records, ``first`` (the first split's full
    results), ``table2``, ``voxel_split``, ``table2_floor`` and ``figure4`` (mean and std over
    split seeds) and ``headroom`` (first split).
    """

    def __init__(self, rows: dict, splits: list, config: DemoConfig) -> None:
        self.rows, self.splits, self.config = rows, splits, config
        self.records: dict[str, list] = {family: [] for family in rows}
        self.first: dict[str, dict] = {}
        self.tasks = [(family, seed, cal, test) for family in rows
                      for seed, (cal, test) in zip(config.split_seeds[1:], splits[1:],
                                                   strict=True)]
        self.pool = self.pending = self.folder = None

    def __enter__(self) -> SplitRunner:
        if self.tasks and self.config.threads > 1:
            import multiprocessing

            self.folder = tempfile.TemporaryDirectory(prefix="hcp-demo-rows-")
            for family, models in self.rows.items():
                for model, scene_rows in models.items():
                    for part, array in zip("pyivo", (scene_rows.probabilities,
                                                     scene_rows.labels, scene_rows.index,
                                                     scene_rows.visible, scene_rows.offsets),
                                           strict=True):
                        np.save(Path(self.folder.name) / f"{family}-{model}-{part}.npy", array)
            # one worker fewer than the threads: the main process computes the first split
            # and the report's stages meanwhile, so a worker per thread oversubscribes
            self.pool = multiprocessing.get_context("spawn").Pool(
                max(1, min(self.config.threads - 1, len(self.tasks))))
            self.pending = self.pool.imap_unordered(
                _worker, [(self.folder.name, f, s, c, t, self.config)
                          for f, s, c, t in self.tasks])
        return self

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.terminate() if exc[0] is not None else self.pool.close()
            self.pool.join()
            self.pool = None
        if self.folder is not None:
            self.folder.cleanup()
            self.folder = None

    def first_split(self, family: str) -> dict:
        """The first split seed of ``family`` in full (its record is kept for :meth:`collect`)."""
        record, self.first[family] = split_record(self.rows[family], *self.splits[0],
                                                  self.config.split_seeds[0], self.config,
                                                  full=True)
        self.records[family].append(record)
        return self.first[family]

    def collect(self) -> dict:
        """Wait for every split seed; the merged numbers per family."""
        for family in self.rows:
            if family not in self.first:
                self.first_split(family)
        if self.pending is not None:
            for family, record in self.pending:
                self.records[family].append(record)
        else:
            for family, seed, cal, test in self.tasks:
                self.records[family].append(split_record(self.rows[family], cal, test, seed,
                                                         self.config, full=False)[0])
        out = {}
        order = list(self.config.split_seeds)
        for family, records in self.records.items():
            records.sort(key=lambda r: order.index(r["seed"]))
            out[family] = {
                "per_seed": records, "first": self.first[family],
                "table2": over_seeds([r["table2"] for r in records]),
                "voxel_split": over_seeds([r["voxel_split"] for r in records]),
                "table2_floor": over_seeds([r["floor"] for r in records], ("CovGap",)),
                "figure4": over_seeds([{"kl_gate": r["figure4"]} for r in records],
                                      tuple(records[0]["figure4"]))["kl_gate"],
                "headroom": records[0]["headroom"]}
        return out
