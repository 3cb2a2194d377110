"""Speed of fit + predict_set for SCP / CCCP / HCP against MAPIE, TorchCP, crepes and a floor.

Everything is measured in one run on the same array (this machine is noisy, so only ratios
are meaningful): ``n`` rows of ``K`` float32 softmax probabilities, calibrated and predicted on
the same rows. The floor is one numpy pass over the array (``P.argmax(1)``). Each peer's
prediction sets are compared with ours element for element.

Run: ``.venv/bin/python benchmarks/bench_core.py [--rows 1000000] [--repeats 7] [--json PATH]``
(``--quick``: 100,000 rows, 3 repeats). ``report(result)`` turns the ``--json`` dict into the
markdown section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from typing import Any

import numpy as np
from _common import agreement, markdown_table, median_time, package_version, write_json

#: Display names of the measured methods, in table order. ``{m}`` is the crepes slice size.
LABELS = {
    "floor": "floor: `P.argmax(1)`",
    "hcp_scp": "hcp SCP",
    "hcp_cccp": "hcp CCCP",
    "hcp_hcp": "hcp HCP (KL)",
    "mapie_scp": "MAPIE {mapie} SCP (LAC)",
    "torchcp_scp": "TorchCP {torchcp} SCP (LAC, CPU)",
    "torchcp_cccp": "TorchCP {torchcp} CCCP (LAC, CPU)",
    "hcp_scp_slice": "hcp SCP ({m:,}-row slice)",
    "crepes_scp": "crepes {crepes} SCP ({m:,}-row slice)",
}

#: (peer, ours): each peer is compared with the hcp method that computes the same sets.
PAIRS = (("mapie_scp", "hcp_scp"), ("torchcp_scp", "hcp_scp"), ("torchcp_cccp", "hcp_cccp"),
         ("crepes_scp", "hcp_scp_slice"))

#: Methods timed on the crepes slice rather than the full array.
SLICE = ("hcp_scp_slice", "crepes_scp")


def make_probabilities(n: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy-like rows: class 0 (empty) ≈ 90 % and mostly confident, two rare classes
    (0.2 %, 0.1 %), softmax rows that favour the true class."""
    rng = np.random.default_rng(seed)
    prior = np.r_[0.9, np.full(k - 1, 0.1 / (k - 1))]
    prior[-2:] = [0.002, 0.001]
    prior /= prior.sum()
    y = rng.choice(k, size=n, p=prior)
    logits = rng.normal(size=(n, k)).astype(np.float32)
    boost = np.where(y == 0, rng.uniform(3.0, 8.0, size=n), rng.uniform(0.5, 4.0, size=n))
    logits[np.arange(n), y] += boost.astype(np.float32)
    logits -= logits.max(axis=1, keepdims=True)
    probs = np.exp(logits)
    probs /= probs.sum(axis=1, keepdims=True)
    return probs.astype(np.float32), y


class _Identity:
    """A 'fitted classifier' whose predict_proba returns its input (for MAPIE)."""

    def __init__(self, k: int):
        self.classes_ = np.arange(k)
        self.n_features_in_ = k

    def fit(self, X, y):
        return self

    def predict_proba(self, X):
        return X

    def predict(self, X):
        return np.argmax(X, axis=1)

    def __sklearn_is_fitted__(self):
        return True




def _torchcp_predictors():
    """TorchCP's split and class-conditional predictors and its LAC score (ImportError if
    TorchCP cannot be imported)."""
    import types

    # TorchCP's package import wants torchsort, which only its training losses use.
    stand_in = types.ModuleType("torchsort")

    def _unavailable(*args, **kwargs):
        raise NotImplementedError("torchsort stand-in: TorchCP training losses unsupported")

    stand_in.soft_rank = stand_in.soft_sort = _unavailable
    sys.modules.setdefault("torchsort", stand_in)
    from torchcp.classification.predictor import ClassConditionalPredictor, SplitPredictor
    from torchcp.classification.score import LAC

    return SplitPredictor, ClassConditionalPredictor, LAC


def measure(rows: int, classes: int, repeats: int, alpha: float,
            crepes_rows: int) -> dict[str, Any]:
    """Time every method on one generated array; return the ``--json`` dict.

    ``seconds[name]`` is the median of ``times[name]`` (``repeats`` calls for ours and
    TorchCP, about half as many for MAPIE and crepes, which are slower); ``identical_sets``
    says, per peer, whether its sets equal ours element for element.
    """
    import hcp  # here, so that importing this module for report() stays cheap

    P, y = make_probabilities(rows, classes)
    k = classes
    seconds: dict[str, float] = {}
    times: dict[str, list[float]] = {}
    sets: dict[str, np.ndarray] = {}
    skipped: dict[str, str] = {}

    def record(name, function, n_repeats, keep_sets=True):
        seconds[name], result, times[name] = median_time(function, n_repeats)
        if keep_sets:
            sets[name] = np.asarray(result, dtype=bool)

    record("floor", lambda: P.argmax(1), repeats, keep_sets=False)

    def ours(model, P=P, y=y):
        return lambda: model.fit(P, y).predict_set(P)

    record("hcp_scp", ours(hcp.SplitConformalClassifier(alpha=alpha)), repeats)
    record("hcp_cccp", ours(hcp.ClassConditionalConformalClassifier(alpha=alpha)), repeats)
    hcp_model = hcp.HierarchicalConformalClassifier(
        alpha=alpha, rare_classes=[k - 2, k - 1], occupied_alpha=alpha / 2
    )
    record("hcp_hcp", ours(hcp_model), repeats, keep_sets=False)

    try:
        from mapie.classification import SplitConformalClassifier as MapieSCP

        def mapie_scp():
            model = MapieSCP(
                estimator=_Identity(k), confidence_level=1 - alpha, conformity_score="lac",
                prefit=True,
            )
            model.conformalize(P, y)
            return model.predict_set(P)[1][:, :, 0]

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            record("mapie_scp", mapie_scp, max(1, repeats // 2))
    except ImportError as error:
        skipped["mapie_scp"] = f"MAPIE not importable: {error}"

    try:
        import torch

        split_predictor, class_conditional_predictor, lac = _torchcp_predictors()
        P_t, y_t = torch.from_numpy(P), torch.from_numpy(y)

        def torchcp(predictor_class):
            def run():
                predictor = predictor_class(lac(score_type="identity"), alpha=alpha)
                predictor.calculate_threshold(P_t, y_t, alpha)
                return predictor.predict_with_logits(P_t)

            return run

        record("torchcp_scp", torchcp(split_predictor), repeats)
        record("torchcp_cccp", torchcp(class_conditional_predictor), repeats)
    except ImportError as error:
        skipped["torchcp_scp"] = skipped["torchcp_cccp"] = f"TorchCP not importable: {error}"

    # crepes computes a p-value per test cell by searching the calibration scores; it is
    # ~4 orders of magnitude slower, so it runs on a slice and is compared on that slice.
    m = min(crepes_rows, rows)
    P_small, y_small = P[:m], y[:m]
    try:
        from crepes import ConformalClassifier

        def crepes_scp():
            model = ConformalClassifier()
            model.fit(1.0 - P_small[np.arange(m), y_small].astype(np.float64))
            return model.predict_set(1.0 - P_small.astype(np.float64), confidence=1 - alpha,
                                     smoothing=False)

        small = hcp.SplitConformalClassifier(alpha=alpha)
        record("hcp_scp_slice", ours(small, P_small, y_small), repeats)
        record("crepes_scp", crepes_scp, max(1, repeats // 2))
    except ImportError as error:
        skipped["crepes_scp"] = f"crepes not importable: {error}"

    identical = {peer: bool(np.array_equal(sets[ours_name], sets[peer]))
                 for peer, ours_name in PAIRS if peer in sets}
    return {
        "benchmark": "core",
        "args": {"rows": rows, "classes": classes, "repeats": repeats, "alpha": alpha,
                 "crepes_rows": crepes_rows},
        "crepes_slice_rows": m,
        "seconds": seconds,
        "times": times,
        "identical_sets": identical,
        "skipped": skipped,
        "versions": {name: package_version(name) for name in ("mapie", "torchcp", "crepes")},
    }


def measure_volume(devices: list[str], repeats: int, shape=(20, 256, 256, 32),
                   alpha: float = 0.1) -> dict[str, Any]:
    """predict_set on one SemanticKITTI-size ``(K, X, Y, Z)`` float32 volume: numpy rows
    against the same volume as a torch tensor on each device (Array API dispatch).

    The model (HCP, KL gate; and CCCP) is fitted once on numpy rows; each timing is one
    ``predict_set`` over the volume's rows (a free ``(V, K)`` view of the volume) including,
    for CUDA, the synchronisation that makes the result usable. A CPU tensor takes the numpy
    path by default; the device code (what a GPU runs) is also timed on it, at torch's default
    thread count and at one thread. Sets are compared with the numpy path's element for
    element.
    """
    import hcp

    k = shape[0]
    n_voxels = int(np.prod(shape[1:]))
    rows, y = make_probabilities(n_voxels, k, seed=1)
    volume = np.ascontiguousarray(rows.T.reshape(shape))
    numpy_rows = volume.reshape(k, n_voxels).T
    models = {
        "cccp": hcp.ClassConditionalConformalClassifier(alpha=alpha).fit(rows[:500_000],
                                                                         y[:500_000]),
        "hcp": hcp.HierarchicalConformalClassifier(
            alpha=alpha, rare_classes=[k - 2, k - 1], occupied_alpha=alpha / 2
        ).fit(rows[:500_000], y[:500_000]),
    }
    del rows
    out: dict[str, Any] = {"shape": list(shape), "repeats": repeats, "seconds": {},
                           "identical_sets": {}, "skipped": {}}
    for name, model in models.items():
        seconds, expected, _ = median_time(lambda m=model: m.predict_set(numpy_rows), repeats)
        out["seconds"][f"{name}_numpy"] = seconds
        for device in devices:
            try:
                import torch
            except ImportError:
                out["skipped"][device] = "torch is not installed"
                continue
            if device.startswith("cuda") and not torch.cuda.is_available():
                out["skipped"][device] = "no CUDA device on this machine"
                continue
            tensor = torch.from_numpy(volume).to(device)
            tensor_rows = tensor.reshape(k, n_voxels).T

            def run(m=model, t=tensor_rows, d=device):
                sets = m.predict_set(t)
                if d.startswith("cuda"):
                    torch.cuda.synchronize()
                return sets

            run()  # warm-up: kernels, the floors' first transfer
            default_threads = torch.get_num_threads()
            # (key, torch threads, whether a CPU tensor may take the numpy path)
            settings = [(f"{name}_torch_{device}", default_threads, True)]
            if device == "cpu":
                # CPU tensors take the numpy path (hcp.config, cpu_tensors="numpy"); the
                # device code, which a GPU runs, is timed on them too. torch's OpenMP threads
                # stall when the cores are shared: the 1-thread row shows what the device code
                # costs without that (the library never changes the thread setting).
                settings.append((f"{name}_torch_{device}_device", default_threads, False))
                if default_threads > 1:
                    settings.append((f"{name}_torch_{device}_device_1thread", 1, False))
            for key, threads, on_host in settings:
                torch.set_num_threads(threads)
                try:
                    with hcp.config_context(cpu_tensors="numpy" if on_host else "torch"):
                        seconds, sets, _ = median_time(run, repeats)
                finally:
                    torch.set_num_threads(default_threads)
                out["seconds"][key] = seconds
                out["identical_sets"][key] = bool(np.array_equal(sets.cpu().numpy(), expected))
            out["torch_threads"] = default_threads
            del tensor, tensor_rows, sets
    return out


def report_volume(volume: dict) -> list[str]:
    """Markdown lines of the volume rows (numpy against torch per device).

    Examples
    --------
    >>> lines = report_volume({"shape": [20, 4, 4, 2], "repeats": 1, "skipped": {},
    ...     "seconds": {"hcp_numpy": 2.0, "hcp_torch_cpu": 1.0},
    ...     "identical_sets": {"hcp_torch_cpu": True}})
    >>> any("0.50" in line for line in lines)
    True
    """
    shape = " × ".join(str(s) for s in volume["shape"])
    rows = []
    for key, seconds in volume["seconds"].items():
        model, _, rest = key.partition("_")
        base = volume["seconds"][f"{model}_numpy"]
        threads = volume.get("torch_threads", "default")
        where = "numpy" if rest == "numpy" else rest.replace("torch_", "torch, ").replace(
            "_device", ", device code").replace("_1thread", ", 1 thread")
        if rest == "torch_cpu":
            where += " (numpy path)"
        elif rest != "numpy" and not rest.endswith("_1thread") and "cpu" in rest:
            where += f", {threads} threads (default)"
        same = "-" if rest == "numpy" else agreement(volume["identical_sets"].get(key))
        rows.append([model.upper(), where, f"{seconds:.3f}", f"{seconds / base:.2f}", same])
    lines = [
        "",
        f"**predict_set on one {shape} float32 volume** (`bench_core.py --device`; the same "
        f"fitted model, numpy rows against a torch tensor; a CPU tensor takes the numpy path, "
        f"the device code is timed on it too; median of {volume['repeats']}):",
        "",
        markdown_table(["model", "input", "seconds", "× numpy", "sets"], rows),
    ]
    for device, reason in volume["skipped"].items():
        lines.append(f"* {device}: skipped, {reason}")
    return lines


def _labels(result: dict) -> dict[str, str]:
    versions = {"mapie": "?", "torchcp": "?", "crepes": "?", **result["versions"]}
    return {name: label.format(m=result["crepes_slice_rows"], **versions)
            for name, label in LABELS.items()}


def _ratio_lines(result: dict) -> list[tuple[str, str, float, bool | None]]:
    """(peer label, our label, peer seconds / our seconds, identical sets) per measured pair."""
    seconds, labels = result["seconds"], _labels(result)
    return [(labels[peer], labels[ours], seconds[peer] / seconds[ours],
             result["identical_sets"].get(peer))
            for peer, ours in PAIRS if peer in seconds and ours in seconds]


def _targets(seconds: dict[str, float]) -> list[str]:
    """Each speed target of the core with its measured ratio and whether it is met."""

    def check(text: str, ratio: float, met: bool) -> str:
        return f"{text} {ratio:.2f} ({'met' if met else '**not met**'})"

    floor, out = seconds["floor"], []
    if "mapie_scp" in seconds:
        ratio = seconds["mapie_scp"] / seconds["hcp_scp"]
        out.append(check("MAPIE / SCP ≥ 10:", ratio, ratio >= 10))
    if "torchcp_scp" in seconds:
        ratio = seconds["torchcp_scp"] / seconds["hcp_scp"]
        out.append(check("TorchCP / SCP ≥ 1.5:", ratio, ratio >= 1.5))
    for name, label, goal in (("hcp_scp", "SCP", 2), ("hcp_cccp", "CCCP", 2),
                              ("hcp_hcp", "HCP", 3)):
        ratio = seconds[name] / floor
        out.append(check(f"{label} / floor ≤ {goal}:", ratio, ratio <= goal))
    ratio = seconds["hcp_hcp"] / seconds["hcp_cccp"]
    out.append(check("HCP / CCCP ≤ 2:", ratio, ratio <= 2))
    return out


def report(result: dict) -> str:
    """The markdown section of RESULTS.md for one ``bench_core`` result dict.

    Examples
    --------
    >>> result = {"args": {"rows": 10, "classes": 3, "repeats": 1, "alpha": 0.1,
    ...                    "crepes_rows": 10}, "crepes_slice_rows": 10,
    ...           "seconds": {"floor": 1.0, "hcp_scp": 2.0, "hcp_cccp": 3.0, "hcp_hcp": 4.5},
    ...           "times": {}, "identical_sets": {}, "skipped": {}, "versions": {}}
    >>> "HCP / CCCP ≤ 2: 1.50 (met)" in report(result)
    True
    >>> "HCP / floor ≤ 3: 4.50 (**not met**)" in report(result)
    True
    """
    args, seconds, labels = result["args"], result["seconds"], _labels(result)
    floor = seconds["floor"]
    # The slice rows are a different array size, so a ratio to the full-array floor means
    # nothing; they are compared with each other below.
    rows = [[labels[name], f"{value:.4f}",
             "-" if name in SLICE else f"{value / floor:.2f}",
             len(result["times"].get(name, [])) or "-"]
            for name, value in seconds.items()]
    lines = [
        "### Core: fit + predict_set vs MAPIE, TorchCP, crepes (`bench_core.py`)",
        "",
        f"{args['rows']:,} rows × {args['classes']} classes of float32 softmax probabilities "
        f"(class 0 = empty ≈ 90 %, two rare classes), calibrated and predicted on the same "
        f"rows, α = {args['alpha']}; HCP: the two rare classes, α_o = {args['alpha'] / 2:g}, "
        f"KL score. Medians of the repeats (ours and TorchCP: {args['repeats']}, MAPIE and "
        f"crepes: {max(1, args['repeats'] // 2)}), all in one process.",
        "",
        markdown_table(["method", "seconds (median)", "× floor", "repeats"], rows),
        "",
    ]
    for peer, ours, ratio, same in _ratio_lines(result):
        lines.append(f"* {peer} takes **{ratio:.1f}×** the time of {ours}; "
                     f"prediction sets: {agreement(same)}")
    lines.append(f"* targets: {'; '.join(_targets(seconds))}")
    for reason in dict.fromkeys(result["skipped"].values()):
        lines.append(f"* skipped: {reason}")
    if "volume" in result:
        lines.extend(report_volume(result["volume"]))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Parse the arguments, measure, print the table and optionally write ``--json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=None, help="default 1,000,000")
    parser.add_argument("--classes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=None, help="default 7")
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--crepes-rows", type=int, default=5000)
    parser.add_argument("--quick", action="store_true", help="100,000 rows, 3 repeats")
    parser.add_argument("--json", help="also write the measured results to this JSON file")
    parser.add_argument("--device", action="append", default=None, metavar="DEVICE",
                        help="torch device(s) for the volume rows (default: cpu, and cuda "
                             "when available); --device none skips them")
    args = parser.parse_args(argv)
    rows = args.rows or (100_000 if args.quick else 1_000_000)
    repeats = args.repeats or (3 if args.quick else 7)
    result = measure(rows, args.classes, repeats, args.alpha, args.crepes_rows)
    result["args"]["quick"] = args.quick
    devices = args.device or ["cpu", "cuda"]
    if devices != ["none"]:
        shape = (args.classes, 64, 64, 32) if args.quick else (args.classes, 256, 256, 32)
        result["volume"] = measure_volume(devices, 3, shape=shape, alpha=args.alpha)
        print("\n".join(report_volume(result["volume"])))

    seconds, labels = result["seconds"], _labels(result)
    floor = seconds["floor"]
    print(f"\n{rows:,} x {args.classes} float32, alpha={args.alpha}, median of {repeats}\n")
    print(f"{'method':<40}{'seconds':>10}{'x floor':>10}")
    for name, value in seconds.items():
        ratio = "-" if name in SLICE else f"{value / floor:.2f}"
        print(f"{labels[name].replace('`', ''):<40}{value:>10.4f}{ratio:>10}")
    print()
    for peer, ours, ratio, same in _ratio_lines(result):
        print(f"{peer:<40} / {ours:<28}: {ratio:7.1f}x slower than hcp; identical sets: {same}")
    print(f"HCP / CCCP: {seconds['hcp_hcp'] / seconds['hcp_cccp']:.2f}")
    print("targets: " + "; ".join(_targets(seconds)).replace("**", ""))
    for reason in result["skipped"].values():
        print(f"skipped: {reason}")
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
