"""``lbdu experiment NAME``: one paper experiment as a cached grid of runs, with tables and plots."""

from __future__ import annotations

import argparse
from pathlib import Path

from lbdu_gtsam.cli.args import (add_camera_path, add_integration, add_overwrite, nonneg_float,
                                 positive_float, positive_int)

# Each flag's place in the config file (lbdu_gtsam.config.ExperimentFile); a flag given wins.
FLAG_KEYS = {"name": "experiment", "data": "data", "model": "imu.models",
             "integration": "imu.integration", "camera_path": "vision.camera_path",
             "repeats": "grid.repeats", "duration": "grid.duration_s",
             "outage_start": "protocols.outage_start_s", "executor": "executor.kind",
             "workers": "executor.workers", "ray_address": "executor.ray_address"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    from lbdu_gtsam.choices import Executor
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
                       "folder fails at once. Settings come from the defaults, then --config, "
                       "then the flags given.\n\nexperiments:\n" + names)
    p.add_argument("name", nargs="?", choices=sorted(EXPERIMENTS),
                   help="the experiment (or experiment: in --config)")
    p.add_argument("--config", type=Path, metavar="YAML",
                   help="experiment config file (lbdu_gtsam.config); flags given override it")
    p.add_argument("--data", type=Path,
                   help="root holding euroc/ and/or tumvi/, or one sequence folder")
    p.add_argument("--model", action="append", metavar="[DATASET=]RUN_DIR",
                   help="model directory from `lbdu train`, for every dataset or, as "
                   "euroc=DIR / tumvi=DIR, for one (repeatable)")
    add_integration(p)
    add_camera_path(p)
    p.add_argument("--out", required=True, type=Path, help="run directory")
    add_overwrite(p)
    p.add_argument("--repeats", type=positive_int,
                   help="repeats (seeds of the semi-synthetic vision; default 3)")
    p.add_argument("--estimators", help="comma-separated (default: the experiment's, "
                   "msckf,smoother; filter-vs-smoother adds batch)")
    p.add_argument("--sequences", help="comma-separated sequence names (short names like "
                   "MH_04 or room2 work); default: the experiment's test sequences")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="stop each run S s after its start")
    p.add_argument("--outage-start", type=nonneg_float, metavar="S",
                   help=f"outage start, s from the sequence start (default {OUTAGE_START_S:g})")
    p.add_argument("--executor", choices=Executor.values(),
                   help="local process pool (default) or Ray")
    p.add_argument("--ray-address", help="Ray cluster to join (default: start a local one)")
    p.add_argument("--workers", type=positive_int, help="parallel cells (default: all CPUs)")
    p.set_defaults(func=main)


def _csv(s: str | None) -> list[str] | None:
    return [x.strip() for x in s.split(",") if x.strip()] if s else None


def _command(args: argparse.Namespace) -> list[str]:
    """The command line equivalent to ``args`` (what config.json records to rerun)."""
    cmd = ["lbdu", "experiment"] + ([args.name] if args.name else [])
    for flag in ("config", "data", "model", "integration", "camera_path", "out", "repeats",
                 "estimators", "sequences", "duration", "outage_start", "executor",
                 "ray_address", "workers"):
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
    from lbdu_gtsam.config import load_experiment_file
    from lbdu_gtsam.eval.experiments import parse_models, run_experiment
    from lbdu_gtsam.io.out_dir import prepare_out_dir

    flags = {key: getattr(args, name) for name, key in FLAG_KEYS.items()}
    flags.update({"grid.estimators": _csv(args.estimators), "grid.sequences": _csv(args.sequences)})
    ef = load_experiment_file(args.config, flags)
    grid, ex = ef.grid, ef.executor
    # An experiment's own folder resumes; any other non-empty folder needs --overwrite.
    if args.overwrite or not (args.out / "config.json").is_file():
        prepare_out_dir(args.out, overwrite=args.overwrite, inputs=(ef.data,))
    res = run_experiment(ef.experiment, ef.data, args.out,
                         models=parse_models(list(ef.imu.models)), repeats=grid.repeats,
                         estimators=list(grid.estimators) if grid.estimators else None,
                         sequences=list(grid.sequences) if grid.sequences else None,
                         duration_s=grid.duration_s,
                         outage_start_s=ef.protocols.outage_start_s, executor=ex.kind.value,
                         workers=ex.workers, ray_address=ex.ray_address, options=ef.options,
                         argv=_command(args), integration=ef.imu.integration,
                         camera_path=ef.vision.camera_path)
    print(f"{len(res.results)} cells done ({res.skipped} cached), {len(res.failed)} failed "
          f"-> {args.out / 'tables.md'}")
    for key, tb in res.failed.items():
        print(f"  failed: {key}: {tb.strip().splitlines()[-1]}")
    return 1 if res.failed else 0
