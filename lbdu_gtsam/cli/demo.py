"""``lbdu demo``: simulate, train, run filter and smoother through an outage, diagnose."""

from __future__ import annotations

import argparse
from pathlib import Path

from lbdu_gtsam.cli.args import add_overwrite, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole toolkit end to end on simulated (or real) data")
    p.add_argument("--data", help="EuRoC or TUM-VI root (default: simulate small data sets)")
    p.add_argument("--out", default="runs/demo",
                   help="output folder, new or empty (default runs/demo)")
    add_overwrite(p)
    p.add_argument("--quick", action="store_true", help="shorter data and training (for CI)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default: 1, or OMP_NUM_THREADS if set; "
                        "one is fastest here, see `lbdu bench train`)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from lbdu_gtsam.demo import results_table, run_demo
    from lbdu_gtsam.io.out_dir import prepare_out_dir

    prepare_out_dir(args.out, overwrite=args.overwrite,
                    inputs=(Path(args.data),) if args.data else ())
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    s = run_demo(Path(args.out), Path(args.data) if args.data else None, quick=args.quick)
    print()
    print(results_table(s["runs"]))
    print("diagnosis, accepted effects:", ", ".join(s["diagnosis"]["accepted"]) or "none",
          f"(planted: {s['planted_effect'][0]}={s['planted_effect'][1]}, undeclared)")
    print("time:", ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in s["time_s"].items()))
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0
