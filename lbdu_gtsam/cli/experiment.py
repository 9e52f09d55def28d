"""``lbdu experiment NAME``: one paper experiment as a cached grid of runs, with tables and plots."""

from __future__ import annotations

import argparse
from pathlib import Path

from lbdu_gtsam.cli.args import add_overwrite, nonneg_float, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from lbdu_gtsam.eval.experiments import EXPERIMENTS, OUTAGE_START_S

    names = "\n".join(f"  {e.name}: {e.doc}" for e in EXPERIMENTS.values())
    p = sub.add_parser("experiment", help="run a paper experiment (tables + plots)",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Run one experiment over its test sequences, estimators, "
                       "IMU modes and repeats. Writes config.json, cells/<key>/ (each run's "
                       "trajectory.tum, metrics.json, cov_diag.npy, timing.json, series.npz), "
                       "metrics.json, tables.md and figures/*.png|pdf into --out. A rerun into "
                       "the same --out skips finished cells (resume); a non-empty --out that is "
                       "not an experiment's is refused unless --overwrite, which empties it and "
                       "starts afresh. The run holds a lock on --out: a second run into the same "
                       "folder fails at once.\n\nexperiments:\n" + names)
    p.add_argument("name", choices=sorted(EXPERIMENTS))
    p.add_argument("--data", required=True, type=Path,
                   help="root holding euroc/ and/or tumvi/, or one sequence folder")
    p.add_argument("--model", action="append", metavar="[DATASET=]RUN_DIR",
                   help="model directory from `lbdu train`, for every dataset or, as "
                   "euroc=DIR / tumvi=DIR, for one (repeatable)")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    add_overwrite(p)
    p.add_argument("--repeats", type=positive_int, default=3,
                   help="repeats (seeds of the semi-synthetic vision; default 3)")
    p.add_argument("--estimators", help="comma-separated (default: the experiment's, "
                   "msckf,smoother; filter-vs-smoother adds batch)")
    p.add_argument("--sequences", help="comma-separated sequence names (short names like "
                   "MH_04 or room2 work); default: the experiment's test sequences")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="stop each run S s after its start")
    p.add_argument("--outage-start", type=nonneg_float, default=OUTAGE_START_S, metavar="S",
                   help=f"outage start, s from the sequence start (default {OUTAGE_START_S:g})")
    p.add_argument("--executor", default="local", choices=["local", "ray"],
                   help="local process pool (default) or Ray")
    p.add_argument("--ray-address", help="Ray cluster to join (default: start a local one)")
    p.add_argument("--workers", type=positive_int,
                   help="parallel cells, >= 1 (default: all CPUs)")
    p.set_defaults(func=main)


def _csv(s: str | None) -> list[str] | None:
    return [x.strip() for x in s.split(",") if x.strip()] if s else None


def _command(args: argparse.Namespace) -> list[str]:
    """The command line equivalent to ``args`` (what config.json records to rerun)."""
    cmd = ["lbdu", "experiment", args.name]
    for flag in ("data", "model", "out", "repeats", "estimators", "sequences", "duration",
                 "outage_start", "executor", "ray_address", "workers"):
        v = getattr(args, flag)
        for x in (v if isinstance(v, list) else [v]):
            if x is not None:
                cmd += [f"--{flag.replace('_', '-')}", str(x)]
    return cmd


def main(args: argparse.Namespace) -> int:
    from lbdu_gtsam.io.out_dir import check_out_dir, locked

    check_out_dir(args.out)
    with locked(args.out, "experiment"):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.eval.experiments import parse_models, run_experiment
    from lbdu_gtsam.io.out_dir import prepare_out_dir

    # An experiment's own folder resumes; any other non-empty folder needs --overwrite.
    resume = (args.out / "config.json").is_file() and not args.overwrite
    if not resume:
        prepare_out_dir(args.out, overwrite=args.overwrite, inputs=(args.data,))
    res = run_experiment(args.name, args.data, args.out, models=parse_models(args.model),
                         repeats=args.repeats, estimators=_csv(args.estimators),
                         sequences=_csv(args.sequences), duration_s=args.duration,
                         outage_start_s=args.outage_start, executor=args.executor,
                         workers=args.workers, ray_address=args.ray_address,
                         argv=_command(args))
    print(f"{len(res.results)} cells done ({res.skipped} cached), {len(res.failed)} failed "
          f"-> {args.out / 'tables.md'}")
    for key, tb in res.failed.items():
        print(f"  failed: {key}: {tb.strip().splitlines()[-1]}")
    return 1 if res.failed else 0
