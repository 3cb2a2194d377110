"""The end-to-end α-OCC demo on synthetic data (needs torch and matplotlib).

``run_demo(out_dir)`` loads the σ̂ heads and occupancy networks of both network families
shipped in ``hcp/demo/weights``, renders (or reads from the scene cache) the validation scenes
of their world, evaluates the networks, runs SCP / CCCP / HCP on their outputs over several
random splits and writes ``report.md`` with CSV tables and PNG figures. ``train_weights(out_dir)``
retrains one family from scratch, ``train_families(out_dir)`` every family.
From the shell: ``hcp demo --out DIR`` and ``hcp demo train --out DIR``. See ``docs/demo.md``.

The names below are imported on first access, so a worker process that needs only the
numpy parts (``hcp.demo.splits``) does not import torch.
"""

from hcp._lazy import lazy_attributes

__all__ = ["run_demo", "train_weights", "train_families", "load_weights", "DemoConfig",
           "TrainConfig", "default_config", "quick_config"]

_TABLE = {"run_demo": ("hcp.demo.pipeline", "run_demo"),
          "train_weights": ("hcp.demo.training", "train_weights"),
          "train_families": ("hcp.demo.training", "train_families"),
          "load_weights": ("hcp.demo.training", "load_weights"),
          **{name: ("hcp.demo.config", name) for name in ("DemoConfig", "TrainConfig",
                                                          "default_config", "quick_config")}}

__getattr__, __dir__ = lazy_attributes(__name__, _TABLE, globals())
