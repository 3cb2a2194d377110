"""The end-to-end α-OCC demo on synthetic data (needs torch and matplotlib).

``run_demo(out_dir, quick=False, seed=0)`` generates scenes, trains the σ̂ head and four
occupancy networks (base, PGC, PSS, Depth-UP), runs SCP / CCCP / HCP on their outputs and
writes ``report.md`` with CSV tables and PNG figures. ``python -m hcp.demo --out DIR`` runs it
from the shell. See ``docs/demo.md``.
"""

from hcp.demo.config import DemoConfig, default_config, quick_config
from hcp.demo.pipeline import run_demo

__all__ = ["run_demo", "DemoConfig", "default_config", "quick_config"]
