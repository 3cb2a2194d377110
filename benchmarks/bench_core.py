"""Speed of fit + predict_set for SCP / CCCP / HCP against MAPIE, TorchCP, crepes and a floor.

Everything is measured in one run on the same array (this machine is noisy, so only ratios
are meaningful): ``n`` rows of ``K`` float32 softmax probabilities, calibrated and predicted on
the same rows. The floor is one numpy pass over the array (``P.argmax(1)``).

Run: ``.venv/bin/python benchmarks/bench_core.py [--rows 1000000] [--repeats 5]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings

import numpy as np

import hcp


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


def timed(function, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--classes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--crepes-rows", type=int, default=5000)
    args = parser.parse_args()
    P, y = make_probabilities(args.rows, args.classes)
    alpha, k = args.alpha, args.classes
    results: dict[str, float] = {}
    sets: dict[str, np.ndarray] = {}

    results["floor: P.argmax(1)"], _ = timed(lambda: P.argmax(1), args.repeats)

    def ours(model):
        return lambda: model.fit(P, y).predict_set(P)

    results["hcp SCP"], sets["hcp SCP"] = timed(
        ours(hcp.SplitConformalClassifier(alpha=alpha)), args.repeats
    )
    results["hcp CCCP"], sets["hcp CCCP"] = timed(
        ours(hcp.ClassConditionalConformalClassifier(alpha=alpha)), args.repeats
    )
    hcp_model = hcp.HierarchicalConformalClassifier(
        alpha=alpha, rare_classes=[k - 2, k - 1], occupied_alpha=alpha / 2
    )
    results["hcp HCP (kl)"], _ = timed(ours(hcp_model), args.repeats)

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
            results["MAPIE 1.x SCP"], sets["MAPIE 1.x SCP"] = timed(
                mapie_scp, max(1, args.repeats // 2)
            )
    except ImportError:
        print("MAPIE not installed: skipped")

    try:
        import types

        import torch

        # TorchCP's package import wants torchsort, which only its training losses use.
        stand_in = types.ModuleType("torchsort")

        def _unavailable(*args, **kwargs):
            raise NotImplementedError("torchsort stand-in: TorchCP training losses unsupported")

        stand_in.soft_rank = stand_in.soft_sort = _unavailable
        sys.modules.setdefault("torchsort", stand_in)
        from torchcp.classification.predictor import ClassConditionalPredictor, SplitPredictor
        from torchcp.classification.score import LAC

        P_t, y_t = torch.from_numpy(P), torch.from_numpy(y)

        def torchcp(predictor_class):
            def run():
                predictor = predictor_class(LAC(score_type="identity"), alpha=alpha)
                predictor.calculate_threshold(P_t, y_t, alpha)
                return predictor.predict_with_logits(P_t)

            return run

        results["TorchCP SCP"], torchcp_sets = timed(torchcp(SplitPredictor), args.repeats)
        sets["TorchCP SCP"] = np.asarray(torchcp_sets, dtype=bool)
        results["TorchCP CCCP"], torchcp_sets = timed(
            torchcp(ClassConditionalPredictor), args.repeats
        )
        sets["TorchCP CCCP"] = np.asarray(torchcp_sets, dtype=bool)
    except ImportError as error:
        print(f"TorchCP not importable ({error}): skipped")

    try:
        from crepes import ConformalClassifier

        # crepes computes a p-value per test cell by searching the calibration scores; it is
        # ~4 orders of magnitude slower, so it runs on a slice and is compared on that slice.
        m = min(args.crepes_rows, P.shape[0])
        P_small, y_small = P[:m], y[:m]

        def crepes_scp():
            model = ConformalClassifier()
            model.fit(1.0 - P_small[np.arange(m), y_small].astype(np.float64))
            return model.predict_set(1.0 - P_small.astype(np.float64), confidence=1 - alpha,
                                     smoothing=False)

        small = hcp.SplitConformalClassifier(alpha=alpha)
        seconds_small, sets["hcp SCP (slice)"] = timed(
            lambda: small.fit(P_small, y_small).predict_set(P_small), args.repeats
        )
        crepes_seconds, crepes_sets = timed(crepes_scp, 1)
        sets[f"crepes SCP ({m:,} rows)"] = np.asarray(crepes_sets, dtype=bool)
        results[f"crepes SCP ({m:,} rows)"] = crepes_seconds
        results["hcp SCP (slice)"] = seconds_small
    except ImportError:
        print("crepes not installed: skipped")

    floor = results["floor: P.argmax(1)"]
    print(f"\n{args.rows:,} x {k} float32, alpha={alpha}, median of {args.repeats}\n")
    print(f"{'method':<22}{'seconds':>10}{'x floor':>10}")
    for name, seconds in results.items():
        print(f"{name:<22}{seconds:>10.4f}{seconds / floor:>10.2f}")
    print()
    for ours_name, peer in [
        ("hcp SCP", "MAPIE 1.x SCP"), ("hcp SCP", "TorchCP SCP"), ("hcp CCCP", "TorchCP CCCP"),
        ("hcp SCP (slice)", f"crepes SCP ({min(args.crepes_rows, args.rows):,} rows)"),
    ]:
        if peer in results:
            same = np.array_equal(sets[ours_name], sets[peer]) if peer in sets else None
            print(f"{peer:<26} / {ours_name:<15}: {results[peer] / results[ours_name]:6.1f}x "
                  f"slower than hcp; identical sets: {same}")
    print(f"HCP / CCCP: {results['hcp HCP (kl)'] / results['hcp CCCP']:.2f}")


if __name__ == "__main__":
    main()
