"""``lbdu bench NAME``: benchmarks that print side-by-side ratios measured in one run."""

from __future__ import annotations

import argparse
import importlib

from lbdu_gtsam.cli.args import model_dir, positive_float, positive_int

# name -> "module:function"; each function takes the parsed args and prints its table.
BENCHES: dict[str, str] = {
    "msckf": "lbdu_gtsam.msckf.bench:bench",
    "train": "lbdu_gtsam.training.bench:bench_train",
    "models": "lbdu_gtsam.bench_models:bench_models",
    "smoother": "lbdu_gtsam.smoother.bench:bench",
    "loop": "lbdu_gtsam.diagnose.loop_bench:bench_loop",
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print measured ratios")
    p.add_argument("name", choices=sorted(BENCHES), help="which benchmark")
    p.add_argument("--data", help="dataset root or sequence folder (default: LBDU_DATA)")
    p.add_argument("--model", type=model_dir,
                   help="model directory from `lbdu train` or a shipped model (euroc, tumvi)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--preset", default="cpu-quick", help="train: the training preset")
    p.add_argument("--steps", type=int, default=4, help="train: Adam steps per measured row")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="msckf, loop: the sequence's first S s (as `lbdu run --duration S`; "
                   "default: whole)")
    p.add_argument("--repeats", type=positive_int,
                   help="msckf: bench and `lbdu run` runs, alternating (default 3); "
                   "loop: vision seeds 0..N-1 (default 5)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    module, func = BENCHES[args.name].split(":")
    return int(getattr(importlib.import_module(module), func)(args) or 0)
