"""``lbdu report RUN_DIR``: rewrite an experiment's tables.md and figures from its saved files."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="regenerate an experiment's tables and plots",
                       description="Rewrite tables.md and figures/*.png|pdf of an `lbdu "
                       "experiment` run directory from its config.json, metrics.json and "
                       "cells/*/series.npz, without running anything.")
    p.add_argument("run_dir", type=Path)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from lbdu_gtsam.eval.experiments import write_report

    paths = write_report(args.run_dir)
    print(f"{args.run_dir / 'tables.md'} and {len(paths) - 1} figure files")
    return 0
