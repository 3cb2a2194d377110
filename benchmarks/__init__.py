"""The benchmarks: ``python -m benchmarks`` runs them all and writes benchmarks/RESULTS.md.

Each ``bench_<name>.py`` also runs on its own (``python benchmarks/bench_<name>.py``); they
import their shared helpers as the top-level module ``_common``, so they are scripts rather
than submodules of this package.
"""
