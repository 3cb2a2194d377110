"""``hcp demo``: the end-to-end synthetic demo; ``hcp demo train``: retrain its networks.

``hcp demo`` evaluates the networks shipped in ``hcp/demo/weights`` (or ``--weights DIR``)
with :func:`hcp.demo.run_demo`; ``hcp demo train`` trains them from scratch with
:func:`hcp.demo.train_weights`. ``hcp.demo`` (and with it torch) is imported only when a
command runs, so ``hcp --help`` and the other commands work without it.
"""

from __future__ import annotations

import argparse
import shlex
from typing import Any

from hcp.cli._errors import CommandError

__all__ = ["add_parser", "run", "run_train"]

EXAMPLES = """\
examples:
  hcp demo --out demo_out                      # the full demo from the shipped weights
  hcp demo --out demo_out --quick              # 30 scenes, 2 split seeds, the first seed only
  hcp demo --out demo_out --threads 1          # one torch thread, one scene process
  hcp demo --out demo_out --no-cache           # render every scene again, leave the cache
  hcp demo --out demo_out --families default --n-val 100 --split-seeds 0 1 2
  hcp demo train --out my_weights --jobs 2     # retrain every network (background-friendly)
  hcp demo --out demo_mine --weights my_weights
"""

TRAIN_EXAMPLES = """\
examples:
  hcp demo train --out my_weights                       # the shipped weights' settings
  hcp demo train --out my_weights --seeds 5 6 7 --jobs 2
  nohup hcp demo train --out my_weights > train.out 2>&1 &   # progress lines, no bar
"""


def _threads(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _at_least(least: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected an integer >= {least}, got {text!r}") from None
        if value < least:
            raise argparse.ArgumentTypeError(f"expected an integer >= {least}, got {value}")
        return value

    return parse


def _seed(text: str) -> int:
    return _at_least(0)(text)


def _occupied_alpha(text: str) -> float | str:
    if text == "even":
        return text
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"expected 'even' or a number in (0, 1), got {text!r}")
    return value


def add_parser(commands: Any, common: argparse.ArgumentParser) -> None:
    """Register ``demo`` (and its ``train`` subcommand) on the ``hcp`` subparsers."""
    raw = argparse.RawDescriptionHelpFormatter
    demo = commands.add_parser(
        "demo", parents=[common], formatter_class=raw, epilog=EXAMPLES,
        help="run the end-to-end synthetic demo (or `hcp demo train` its networks)",
        usage="hcp demo --out DIR [--quick] [--weights DIR] [--threads N] "
              "[--occupied-alpha A]\n"
              "                [--families NAME ...] [--n-val N] [--n-table1 N] "
              "[--split-seeds S ...] [--no-cache]\n"
              "                [--quiet] [--verbose]\n"
              "       hcp demo train --out DIR [options]",
        description="Evaluate the shipped Depth-UP / occupancy networks on a synthetic "
                    "driving world, run SCP / CCCP / HCP on them and write a report.",
    )
    # Not argparse-required: `hcp demo train` is a subcommand with its own --out, and a required
    # option here would be demanded before the subcommand is parsed. run() enforces it.
    demo.add_argument("--out", metavar="DIR",
                      help="output folder for the report (needed to run the demo)")
    demo.add_argument("--quick", action="store_true",
                      help="32 validation scenes (Table 1 on 8), 2 split seeds, the first "
                           "training seed, short sweeps")
    demo.add_argument("--weights", metavar="DIR", default=None,
                      help="weights written by `hcp demo train` (default: the shipped ones)")
    demo.add_argument("--threads", type=_threads, default=None, metavar="N",
                      help="torch CPU threads and scene-generating processes (default 2)")
    demo.add_argument("--occupied-alpha", type=_occupied_alpha, default=None, metavar="A",
                      help="HCP's rare-class occupied α: a number in (0, 1) or 'even' "
                           "(default 0.1, the estimator's)")
    demo.add_argument("--families", nargs="+", default=None, metavar="NAME",
                      help="network families to evaluate (default: default voxformer-like; "
                           "the first one's numbers are also the summary's top-level tables)")
    demo.add_argument("--n-val", type=_at_least(2), default=None, metavar="N",
                      help="validation scenes of the conformal tables (default 200, quick 32)")
    demo.add_argument("--n-table1", type=_threads, default=None, metavar="N",
                      help="the first N validation scenes score Table 1 (default 48, quick 8)")
    demo.add_argument("--split-seeds", type=_seed, nargs="+", default=None, metavar="S",
                      help="seeds of the random calibration / test splits (default 0 1 2 3 4, "
                           "quick 0 1)")
    demo.add_argument("--no-cache", action="store_true",
                      help="render every validation scene instead of reading the scene cache "
                           "($HCP_CACHE/demo or ~/.cache/hcp/demo), and write nothing there")
    demo.set_defaults(run=run, demo_parser=demo)
    sub = demo.add_subparsers(dest="demo_command", metavar="{train}")
    train = sub.add_parser(
        "train", parents=[common], formatter_class=raw, epilog=TRAIN_EXAMPLES,
        help="train the σ̂ head and the four occupancy networks from scratch",
        description="Train the σ̂ head and base / PGC / PSS / Depth-UP for every seed and "
                    "write the weights, weights.json (settings, git commit, command), "
                    "losses.json and train.log into --out. A progress bar on a terminal, "
                    "progress lines otherwise.",
    )
    train.add_argument("--out", required=True, metavar="DIR", help="output folder")
    train.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                       help="training seeds (default 0 1 2)")
    train.add_argument("--jobs", type=_threads, default=2, metavar="N",
                       help="networks trained at once, one process each (default 2)")
    train.add_argument("--steps", type=_threads, default=None, metavar="N",
                       help="AdamW steps per network (default: the shipped weights')")
    train.add_argument("--n-train", type=_threads, default=None, metavar="N",
                       help="training scenes (default: the shipped weights')")
    train.add_argument("--data-seed", type=int, default=None, metavar="S",
                       help="seed of the training and validation scenes (default 0)")
    train.add_argument("--families", nargs="+", default=None, metavar="NAME",
                       help="network families to train (default: all, i.e. default and "
                            "voxformer-like; the default family goes into --out, every other "
                            "one into --out/NAME); networks already there are kept")
    train.set_defaults(run=run_train)


def _import_demo():
    import importlib

    try:
        demo = importlib.import_module("hcp.demo")
        importlib.import_module("hcp.demo.pipeline")  # torch and matplotlib, or ImportError
    except ImportError as error:
        raise CommandError(
            f"the demo is not available in this installation (importing hcp.demo failed: "
            f"{error}; it needs torch and matplotlib: pip install 'hcp-conformal[demo]')"
        ) from None
    return demo


def run(args: argparse.Namespace) -> int:
    """Run ``hcp demo``; returns the exit status."""
    if args.out is None:
        args.demo_parser.error("the following arguments are required: --out")
    demo = _import_demo()
    config = demo.quick_config() if args.quick else demo.default_config()
    if args.threads is not None:
        config = config.replace(threads=args.threads)
    changes: dict[str, Any] = {}
    if args.occupied_alpha is not None:
        changes["occupied_alpha_rule"] = args.occupied_alpha
    if args.families is not None:
        changes["families"] = tuple(args.families)
    if args.n_val is not None:
        changes["n_val"] = args.n_val
        if args.n_table1 is None:  # Table 1 keeps its count unless that exceeds the scenes
            changes["n_table1"] = min(config.n_table1, args.n_val)
    if args.n_table1 is not None:
        changes["n_table1"] = args.n_table1
    if args.split_seeds is not None:
        changes["split_seeds"] = tuple(args.split_seeds)
    if args.no_cache:
        changes["cache"] = False
    try:
        config = config.replace(**changes)
    except ValueError as error:
        option = {"families": "--families", "n_val": "--n-val", "n_table1": "--n-table1",
                  "split_seeds": "--split-seeds", "calibration_fraction": "--n-val"}
        name = str(error).split(":", 1)[0]
        raise CommandError(f"{option.get(name, name)}: {str(error).split(':', 1)[-1].strip()}"
                           ) from None
    try:
        demo.run_demo(args.out, config=config, weights=args.weights, progress=not args.quiet)
    except (FileNotFoundError, ValueError) as error:
        raise CommandError(str(error)) from None
    return 0


def run_train(args: argparse.Namespace) -> int:
    """Run ``hcp demo train``; returns the exit status."""
    demo = _import_demo()
    changes = {}
    if args.seeds is not None:
        changes["seeds"] = tuple(args.seeds)
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.n_train is not None:
        changes["n_train"] = args.n_train
    if args.data_seed is not None:
        changes["data_seed"] = args.data_seed
    try:
        demo.train_families(args.out, args.families, jobs=args.jobs, progress=not args.quiet,
                            command=_command_line(args), **changes)
    except ValueError as error:
        raise CommandError(str(error)) from None
    return 0


def _command_line(args: argparse.Namespace) -> str:
    """The training command as a user would retype it (from the parsed arguments)."""
    parts = ["hcp", "demo", "train", "--out", args.out]
    if args.seeds is not None:
        parts += ["--seeds", *map(str, args.seeds)]
    parts += ["--jobs", str(args.jobs)]
    for flag, value in (("--steps", args.steps), ("--n-train", args.n_train),
                        ("--data-seed", args.data_seed)):
        if value is not None:
            parts += [flag, str(value)]
    if args.families is not None:
        parts += ["--families", *args.families]
    return shlex.join(parts)
