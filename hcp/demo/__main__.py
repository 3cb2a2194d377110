"""``python -m hcp.demo --out DIR [--quick] [--seed S]``: run the end-to-end demo."""

from __future__ import annotations

import argparse
import sys

from hcp.demo.config import default_config, quick_config
from hcp.demo.pipeline import run_demo


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, run the demo, return the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m hcp.demo",
        description="End-to-end α-OCC demo on synthetic scenes: Depth-UP and SCP/CCCP/HCP.",
    )
    parser.add_argument("--out", required=True, help="output folder for report.md, CSVs, PNGs")
    parser.add_argument("--quick", action="store_true", help="small preset, under a minute")
    parser.add_argument("--seed", type=int, default=0, help="seed of everything (default 0)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars/summary")
    args = parser.parse_args(argv)
    config = quick_config(args.seed) if args.quick else default_config(args.seed)
    if args.threads is not None:
        if args.threads < 1:
            parser.error(f"--threads: expected a positive integer, got {args.threads}")
        config = config.replace(threads=args.threads)
    run_demo(args.out, progress=not args.no_progress, config=config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
