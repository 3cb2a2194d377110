"""``hcp calibrate``: calibrate SCP, CCCP or HCP exactly on paired scans, one scan in memory.

Writes the calibration JSON (``to_json()`` of the fitted estimator) and a
``<name>.config.json`` sidecar recording the configuration actually used. With ``--risk`` it
certifies a per-scan loss instead (:class:`hcp.ConformalRiskControl` on the curves of
:mod:`hcp.occ.risk`): the JSON holds the risk controller, the sidecar the loss.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

import hcp
from hcp.alpha import marginal_alpha_from_counts, scaled_error_alpha_from_counts
from hcp.cli._dask_engine import DaskEngine as _DaskEngine
from hcp.cli._errors import CommandError
from hcp.cli._io import (
    CONFIG_FORMAT,
    CONFIG_VERSION,
    finite_or_none,
    output_file,
    sidecar_path,
    write_calibration_pair,
)
from hcp.cli._options import add_data_options, parse_alpha, parse_classes
from hcp.cli._scans import (
    InputStates,
    PairLoader,
    argmax_error_counts,
    class_names,
    input_files,
    paired_scans,
)
from hcp.occ import LazyScans, fit_stream
from hcp.occ.sets import MAX_CLASSES
from hcp.scores import GEOMETRIC_SCORE_NAMES

__all__ = ["add_parser", "run"]

METHODS = ("scp", "cccp", "hcp")
MIN_ALPHA = 1e-4  # floor of the λ protocol, as in hcp.alpha.scaled_error_alpha

#: --occupied-alpha default: the estimator's. The even split is offered but is no default: under
#: the λ protocol a rare class the network gets wrong has a large α_y, the even split then gives
#: a large α_o, a narrow gate, and unattainable targets for the common classes.
DEFAULT_OCCUPIED_ALPHA = 0.1

EXAMPLES = """\
examples:
  # HCP on SemanticKITTI, the paper's lambda protocol, person and bicyclist rare
  hcp calibrate --probs outputs/08 --labels sequences/08/voxels --format semantickitti \\
      --method hcp --lambda 0.86 --rare-classes person,bicyclist --out calib/hcp.json
  # class-conditional CP, one alpha for every class, logits stored as .npy
  hcp calibrate --probs outputs --labels labels --format npy --method cccp --alpha 0.1 \\
      --logits --out calib/cccp.json
  # a per-scan guarantee: on an average scan the kl gate misses at most 10 % of the person
  # voxels (conformal risk control over scans; the JSON holds the gate threshold)
  hcp calibrate --probs outputs/08 --labels sequences/08/voxels --format semantickitti \\
      --risk person-miss --alpha 0.1 --out calib/person_risk.json
  # the same HCP calibration on a running Dask cluster (same thresholds, needs the dask extra)
  hcp calibrate --probs outputs/08 --labels sequences/08/voxels --format semantickitti \\
      --method hcp --lambda 0.86 --rare-classes person,bicyclist --out calib/hcp.json \\
      --dask-scheduler tcp://10.0.0.5:8786

The sidecar <out stem>.config.json records the method, the alpha protocol, the resolved
per-class alpha, the occupied-alpha rule, (for scp with --lambda) SCP's single alpha and the
engine (one process, or Dask).
"""


def add_parser(commands: Any, common: argparse.ArgumentParser) -> None:
    """Register ``calibrate`` on the ``hcp`` subparsers."""
    calibrate = commands.add_parser(
        "calibrate", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXAMPLES, help="calibrate SCP, CCCP or HCP on labelled scans",
        description="Calibrate a conformal classifier on paired probability and label scans, "
                    "exactly, one scan in memory at a time.",
    )
    add_data_options(calibrate, labels=True, format_required=True)
    calibrate.add_argument("--method", choices=METHODS,
                           help="scp: split CP, cccp: class-conditional CP, hcp: hierarchical "
                                "(required unless --risk)")
    calibrate.add_argument("--risk", metavar="LOSS",
                           help="instead of a classifier, certify a per-scan loss by conformal "
                                "risk control over scans at --alpha: CLASS-miss (the share of a "
                                "scan's CLASS voxels the geometric gate misses; CLASS a name or "
                                "index, e.g. person-miss) or occupied-miss")
    calibrate.add_argument("--delta", type=float, metavar="D",
                           help="--risk: hold with probability 1 - D over the calibration "
                                "(Learn then Test) instead of in expectation")
    level = calibrate.add_mutually_exclusive_group(required=True)
    level.add_argument("--alpha", metavar="A", help="one target error rate in (0, 1)")
    level.add_argument("--lambda", dest="scale", metavar="L",
                       help="per-class alpha_y = L x argmax error rate of class y, measured on "
                            "the calibration scans (the paper uses 0.86)")
    calibrate.add_argument("--rare-classes", metavar="LIST",
                           help="hcp: rare classes, indices or names (e.g. 6,7)")
    calibrate.add_argument("--occupied-alpha", metavar="A|even",
                           help="hcp: occupied error rate of the rare classes (default 0.1), "
                                "or 'even' (1 - alpha_o = sqrt(1 - alpha_y))")
    calibrate.add_argument("--occupied-risk", metavar="A",
                           help="hcp: choose the rare classes' gate per scan instead: on a new "
                                "scan the expected share of a rare class's voxels the gate "
                                "misses is at most A (conformal risk control over the scans; "
                                "replaces --occupied-alpha)")
    calibrate.add_argument("--geometric-score", choices=GEOMETRIC_SCORE_NAMES,
                           help="hcp: geometric score (default kl)")
    calibrate.add_argument("--epsilon", type=float, metavar="E",
                           help="hcp: epsilon of the kl reference (default 1e-3)")
    calibrate.add_argument("--empty-class", type=int, metavar="N",
                           help="index of the empty class (default: the format's, 0 or 17)")
    calibrate.add_argument("--out", default="calib.json", metavar="FILE",
                           help="calibration JSON to write (default calib.json)")
    engine = calibrate.add_mutually_exclusive_group()
    engine.add_argument("--dask-local", type=int, metavar="N",
                        help="calibrate on a local Dask cluster of N worker processes "
                             "(needs the dask extra); same thresholds as without")
    engine.add_argument("--dask-scheduler", metavar="ADDRESS",
                        help="calibrate on a running Dask cluster, e.g. tcp://10.0.0.5:8786; "
                             "the workers must read the same paths")
    calibrate.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run ``hcp calibrate``; returns the exit status."""
    _check_method_options(args)
    engine = None
    if args.dask_local is not None or args.dask_scheduler is not None:
        engine = _DaskEngine(args)
    try:
        return _calibrate(args, engine)
    finally:
        if engine is not None:
            engine.close()


def _check_method_options(args: argparse.Namespace) -> None:
    if args.risk is not None:
        if args.method is not None:
            raise CommandError("--risk: certifies a per-scan loss on its own; drop --method "
                               f"{args.method}")
        if args.alpha is None:
            raise CommandError("--risk: needs --alpha (the target risk), not --lambda")
        for option, value in (("--occupied-alpha", args.occupied_alpha),
                              ("--occupied-risk", args.occupied_risk)):
            if value is not None:
                raise CommandError(f"{option}: does not apply to --risk")
        return
    if args.delta is not None:
        raise CommandError("--delta: only applies to --risk")
    if args.method is None:
        raise CommandError("--method: required (scp, cccp or hcp), unless --risk")
    if args.method != "hcp":
        for option, value in (
            ("--rare-classes", args.rare_classes), ("--occupied-alpha", args.occupied_alpha),
            ("--geometric-score", args.geometric_score), ("--epsilon", args.epsilon),
            ("--occupied-risk", args.occupied_risk),
        ):
            if value is not None:
                raise CommandError(f"{option}: only applies to --method hcp")
    elif args.rare_classes is None:
        raise CommandError("--rare-classes: required for --method hcp (e.g. 6,7)")
    elif args.occupied_risk is not None and args.occupied_alpha is not None:
        raise CommandError("--occupied-alpha: the per-scan gate of --occupied-risk replaces it")


def _scans(args: argparse.Namespace):
    """The paired scans and what the options and the first scan decide, before any pass."""
    pairs, data_format = paired_scans(args)
    inputs = input_files(pairs)
    out = output_file(args.out, "--out", inputs, sidecar=True)  # before any pass
    states = InputStates(inputs)
    empty_class = data_format.empty_class if args.empty_class is None else args.empty_class

    # Everything the options and the first scan decide, before any pass over the data.
    first_probs, _ = PairLoader(data_format, args.logits)(pairs[0])
    n_classes = int(first_probs.shape[0])
    del first_probs
    if n_classes > MAX_CLASSES:
        raise CommandError(
            f"scan {pairs[0][0]}: {n_classes} classes; 'hcp predict' packs a set into at most "
            f"{MAX_CLASSES} bits (uint64), so calibrate at most {MAX_CLASSES} classes"
        )
    if not 0 <= empty_class < n_classes:
        raise CommandError(f"--empty-class: {empty_class} is outside 0..{n_classes - 1}")
    names = class_names(args.format, n_classes)
    scans = LazyScans(pairs, PairLoader(data_format, args.logits, n_classes,
                                        f"the first scan, {pairs[0][0]}"),
                      names=[scan_id for scan_id, _, _ in pairs])
    return pairs, empty_class, n_classes, names, scans, out, states


def _calibrate(args: argparse.Namespace, engine: _DaskEngine | None) -> int:
    if args.alpha is not None:
        alpha = parse_alpha(args.alpha, "--alpha")
    else:
        scale = parse_alpha(args.scale, "--lambda")
    if args.risk is not None:
        return _calibrate_risk(args, engine, alpha)
    pairs, empty_class, n_classes, names, scans, out, states = _scans(args)
    ids = [scan_id for scan_id, _, _ in pairs]
    progress = not args.quiet
    hcp_options = _hcp_options(args, names, n_classes, empty_class)
    if engine is not None:
        engine.load(pairs, scans.load)

    # The per-class α: one for all (--alpha), or the paper's λ protocol (--lambda).
    protocol: dict[str, Any]
    if args.alpha is not None:
        fit_alpha: float | np.ndarray = alpha
        target_alpha = np.full(n_classes, alpha)
        protocol = {"kind": "fixed", "alpha": alpha}
    else:
        if engine is None:
            support, errors = argmax_error_counts(scans, ids, progress)
        else:
            support, errors = engine.argmax_error_counts()
        target_alpha = scaled_error_alpha_from_counts(support, errors, scale, MIN_ALPHA)
        protocol = {
            "kind": "lambda", "lambda": scale, "min_alpha": MIN_ALPHA,
            "rule": "alpha_y = lambda x (argmax error rate of class y on the calibration "
                    "scans), floored at min_alpha; a class without calibration voxels gets "
                    "alpha = lambda",
            "class_support": support.tolist(), "argmax_errors": errors.tolist(),
        }
        fit_alpha = target_alpha
        if args.method == "scp":
            if np.delete(support, empty_class).sum() == 0:
                raise CommandError("--lambda: the calibration scans hold no non-empty voxels")
            # SCP calibrates on every voxel, so its alpha is averaged over every voxel, the
            # empty class's own target included (averaging over the occupied voxels only and
            # applying that to a mostly empty calibration set makes SCP predict {empty}).
            fit_alpha = marginal_alpha_from_counts(target_alpha, support)
            protocol["scp_alpha"] = fit_alpha
            protocol["scp_alpha_rule"] = (
                "SCP has one alpha: the marginal error the per-class targets imply over the "
                "voxels SCP is calibrated on (all of them, empty included), sum_y pi_y alpha_y "
                "(hcp.alpha.marginal_alpha)"
            )

    # The exact fit, streamed or on Dask.
    estimator = _build_estimator(args.method, fit_alpha, hcp_options)
    if engine is None:
        model = fit_stream(estimator, scans, progress=progress)  # + the per-scan gate's pass
    else:
        if isinstance(estimator, hcp.HierarchicalConformalClassifier) and \
                estimator.needs_gate_curves():
            estimator.set_gate_curves({
                y: engine.loss_curves(pairs, scans.load, _gate_miss(
                    y, estimator.geometric_score, estimator.empty_class, estimator.epsilon))
                for y in estimator.rare_classes})
        model = engine.fit(estimator, progress)

    # The calibration and its sidecar, if no input changed while it was read.
    states.check_unchanged()
    targets = target_alpha.astype(np.float64).copy()
    if args.method == "hcp":
        targets[empty_class] = np.nan  # HCP gives the empty class no target
    config: dict[str, Any] = {
        "format": CONFIG_FORMAT, "version": CONFIG_VERSION, "calibration": out.name,
        "method": args.method, "data_format": args.format, "logits": bool(args.logits),
        "probs": str(args.probs), "labels": str(args.labels),
        "engine": "stream (one process)" if engine is None else engine.description,
        "n_scans": len(pairs), "n_classes": n_classes, "n_calibration_rows":
        int(model.n_calibration_), "empty_class": empty_class, "class_names": names,
        "alpha_protocol": protocol, "target_alpha": finite_or_none(targets),
        "fit_alpha": finite_or_none(fit_alpha) if np.ndim(fit_alpha) else fit_alpha,
    }
    if args.method == "hcp":
        config["hcp"] = _hcp_config(model)
    write_calibration_pair(out, model.to_json(), config)
    if not args.quiet:
        what = f"alpha {alpha}" if args.alpha is not None else f"lambda {scale}"
        print(f"calibrated {args.method} ({what}) on {len(pairs)} scan(s), "
              f"{model.n_calibration_} voxels -> {args.out} (+ {sidecar_path(out).name})")
    return 0


def _risk_loss(args: argparse.Namespace, names: list[str], n_classes: int, empty_class: int):
    """The per-scan loss of ``--risk`` (a miss share of :mod:`hcp.occ.risk`) and its record."""
    text = args.risk
    score = args.geometric_score or "kl"
    epsilon = 1e-3 if args.epsilon is None else args.epsilon
    if not epsilon > 0:
        raise CommandError(f"--epsilon: must be positive, got {epsilon}")
    record: dict[str, Any] = {"loss": text, "geometric_score": score, "epsilon": epsilon}
    if not text.endswith("-miss") or text == "-miss":
        raise CommandError(f"--risk: {text!r} is not CLASS-miss (e.g. person-miss) or "
                           "occupied-miss")
    subject = text[: -len("-miss")]
    if subject == "occupied":
        rare = None
        from hcp.score_objects import geometric_score

        if geometric_score(score).per_class:
            if args.rare_classes is None:
                raise CommandError("--rare-classes: the lac gate of occupied-miss needs them")
            rare = parse_classes(args.rare_classes, names, "--rare-classes")
        elif args.rare_classes is not None:
            raise CommandError("--rare-classes: only the lac gate of occupied-miss uses them")
        record.update(kind="occupied miss share of the geometric gate", rare_classes=rare)
        from hcp.occ.risk import OccupiedMiss  # here: `hcp --help` stays free of scikit-learn

        return OccupiedMiss(score, empty_class, epsilon, rare_classes=rare), record
    if args.rare_classes is not None:
        raise CommandError("--rare-classes: does not apply to --risk CLASS-miss")
    (target,) = parse_classes(subject, names, "--risk")
    if not 0 <= target < n_classes or target == empty_class:
        raise CommandError(f"--risk: {subject} is not an occupied class (0..{n_classes - 1}, "
                           f"empty class {empty_class})")
    record.update(kind="class miss share of the geometric gate", target_class=target,
                  target_class_name=names[target])
    return _gate_miss(target, score, empty_class, epsilon), record


def _gate_miss(*args: Any) -> Any:
    """:class:`hcp.occ.risk.GateMiss`, imported on use so `hcp --help` stays light."""
    from hcp.occ.risk import GateMiss

    return GateMiss(*args)


def score_name(record: dict) -> str:
    """How a sidecar names the gate of a ``--risk`` loss."""
    return f"{record['geometric_score']} geometric"


def _calibrate_risk(args: argparse.Namespace, engine: _DaskEngine | None, alpha: float) -> int:
    """``--risk``: conformal risk control of a per-scan loss over the scans."""
    delta = args.delta
    if delta is not None and not 0 < delta < 1:
        raise CommandError(f"--delta: must lie strictly between 0 and 1, got {delta}")
    pairs, empty_class, n_classes, names, scans, out, states = _scans(args)
    loss, record = _risk_loss(args, names, n_classes, empty_class)
    model = hcp.ConformalRiskControl(alpha=alpha, delta=delta)
    if engine is None:
        fit_stream(model, scans, loss=loss, progress=not args.quiet)
    else:
        model.fit_curves(engine.loss_curves(pairs, scans.load, loss))
    per_scan = model.curves_.losses_at(model.threshold_)
    n_items = model.curves_.n_items
    assert n_items is not None  # miss shares count their voxels
    present = n_items > 0
    record.update(
        alpha=alpha, delta=delta, threshold=model.threshold_,
        empirical_risk=model.empirical_risk_, adjusted_risk=model.adjusted_risk_,
        min_alpha=model.min_alpha_,
        statement=(f"on a new scan exchangeable with the {len(pairs)} calibration scans, the "
                   f"expected {args.risk} share of the {score_name(record)} gate at threshold "
                   f"{model.threshold_!r} is at most {alpha}"
                   + ("" if delta is None else
                      f" (given the calibration, with probability >= {1 - delta:g})")),
        scans_with_voxels=int(present.sum()),
        per_scan_loss={"mean": float(per_scan.mean()), "max": float(per_scan.max()),
                       "quantiles_0.5_0.9": [float(v) for v in np.quantile(per_scan, [.5, .9])],
                       "mean_over_scans_with_voxels":
                           float(per_scan[present].mean()) if present.any() else None},
        note="a scan without counted voxels has loss 0 and counts in the average",
    )
    states.check_unchanged()  # write nothing if an input changed while it was read
    config: dict[str, Any] = {
        "format": CONFIG_FORMAT, "version": CONFIG_VERSION, "calibration": out.name,
        "method": "risk", "data_format": args.format, "logits": bool(args.logits),
        "probs": str(args.probs), "labels": str(args.labels),
        "engine": "stream (one process)" if engine is None else engine.description,
        "n_scans": len(pairs), "n_classes": n_classes, "empty_class": empty_class,
        "class_names": names, "risk": record,
    }
    write_calibration_pair(out, model.to_json(), config)
    if not args.quiet:
        print(f"certified {args.risk} <= {alpha} per scan at gate threshold "
              f"{model.threshold_:.6g} on {len(pairs)} scan(s) -> {out} "
              f"(+ {sidecar_path(out).name})")
    return 0


def _hcp_options(args: argparse.Namespace, names: list[str], n_classes: int,
                 empty_class: int) -> dict[str, Any] | None:
    """HCP's keyword arguments from ``--rare-classes`` & co. (None for the other methods)."""
    if args.method != "hcp":
        return None
    rare = parse_classes(args.rare_classes, names, "--rare-classes")
    for value in rare:
        if not 0 <= value < n_classes or value == empty_class:
            raise CommandError(
                f"--rare-classes: {value} is not an occupied class (0..{n_classes - 1}, "
                f"empty class {empty_class})"
            )
    epsilon = 1e-3 if args.epsilon is None else args.epsilon
    if not epsilon > 0:
        raise CommandError(f"--epsilon: must be positive, got {epsilon}")
    risk = None if args.occupied_risk is None else parse_alpha(args.occupied_risk,
                                                               "--occupied-risk")
    return {"rare_classes": rare, "occupied_alpha": _occupied_alpha_rule(args.occupied_alpha),
            "empty_class": empty_class, "geometric_score": args.geometric_score or "kl",
            "epsilon": epsilon, "occupied_risk": risk}


def _build_estimator(method: str, fit_alpha: float | np.ndarray,
                     hcp_options: dict[str, Any] | None):
    if method == "scp":
        return hcp.SplitConformalClassifier(alpha=fit_alpha)
    if method == "cccp":
        return hcp.ClassConditionalConformalClassifier(alpha=fit_alpha)
    return hcp.HierarchicalConformalClassifier(alpha=fit_alpha, **(hcp_options or {}))


def _occupied_alpha_rule(text: str | None) -> float | str:
    if text is None:
        return DEFAULT_OCCUPIED_ALPHA
    if text == "even":
        return "even"
    return parse_alpha(text, "--occupied-alpha")


def _hcp_config(model: hcp.HierarchicalConformalClassifier) -> dict[str, Any]:
    """The sidecar's ``hcp`` entry: what the two levels were calibrated to."""
    if model.occupied_risk is not None:
        return {
            "rare_classes": model.rare_classes_.tolist(),
            "geometric_score": model.geometric_score, "epsilon": model.epsilon,
            "gate": "per scan: each rare class's gate threshold by conformal risk control over "
                    "the calibration scans (hcp.risk)",
            "occupied_risk": finite_or_none(model.occupied_risk_),
            "gate_scan_risk": finite_or_none(model.gate_scan_risk_),
            "gate_scan_empirical_risk": finite_or_none(model.gate_scan_empirical_risk_),
            "n_scans": int(model.n_scans_),
            "occupied_alpha": finite_or_none(model.occupied_alpha_),
            "occupied_alpha_note": "every occupied class (rare ones included): its calibration "
                                   "miss rate of the geometric gate",
            "semantic_alpha": finite_or_none(model.semantic_alpha_),
            "occupied_thresholds": finite_or_none(model.occupied_thresholds_),
            "statements": model.guarantees(),
        }
    return {
        "rare_classes": model.rare_classes_.tolist(),
        "geometric_score": model.geometric_score, "epsilon": model.epsilon,
        "occupied_alpha_rule": (
            "even: 1 - alpha_o = sqrt(1 - alpha_y) for each rare class"
            if model.occupied_alpha == "even" else f"fixed alpha_o = {model.occupied_alpha}"
        ),
        "occupied_alpha": finite_or_none(model.occupied_alpha_),
        "occupied_alpha_note": "rare classes: the rule above; other occupied classes: "
                               "their calibration miss rate of the geometric gate",
        "semantic_alpha": finite_or_none(model.semantic_alpha_),
        "occupied_thresholds": finite_or_none(model.occupied_thresholds_),
    }
