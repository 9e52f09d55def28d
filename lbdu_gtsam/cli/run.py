"""``lbdu run``: one estimator on one sequence, outputs in a folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from lbdu_gtsam.cli.args import add_overwrite, nonneg_int, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    from lbdu_gtsam.runner import ESTIMATORS

    p = sub.add_parser("run", help="run an estimator (filter, smoother) on a sequence",
                       description="Build one estimation problem and run an estimator on it. "
                       "Writes trajectory.tum, metrics.json, cov_diag.npy, timing.json, run.json "
                       "into --out, which must be new or empty unless --overwrite.")
    p.add_argument("--estimator", default="msckf", choices=sorted(ESTIMATORS))
    p.add_argument("--data", required=True, type=Path, help="ASL sequence folder")
    p.add_argument("--model", type=Path, help="model directory from `lbdu train` "
                   "(needed unless --bias raw --noise fixed)")
    p.add_argument("--bias", default="raw", choices=["raw", "learned"],
                   help="random-walk bias or the learned bias ODE")
    p.add_argument("--noise", default="fixed", choices=["fixed", "learned"],
                   help="datasheet noise densities or the learned uncertainty model")
    p.add_argument("--vision", default="simulate",
                   help="simulate | tracks:FILE (saved tracks or EqVIO csv) | klt | none")
    p.add_argument("--outage", metavar="S:D", help="drop all features from S s for D s")
    p.add_argument("--distortion", choices=["paper"], help="the paper's pixel-shift ramp")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the synthetic tracks")
    p.add_argument("--init", default="gt", choices=["gt", "static"],
                   help="initial state from ground truth or a static alignment")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop S s after the start")
    p.add_argument("--sigma-px", type=positive_float, help="feature noise std in px (default 1)")
    p.add_argument("--window", type=positive_int, help="MSCKF clone window (default 10)")
    p.add_argument("--out", required=True, type=Path, help="output folder (new or empty)")
    add_overwrite(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from lbdu_gtsam.io.out_dir import prepare_out_dir
    from lbdu_gtsam.runner import RunConfig, run

    options = {k: v for k, v in (("sigma_px", args.sigma_px), ("window", args.window))
               if v is not None}
    cfg = RunConfig(data=args.data, estimator=args.estimator, model=args.model, bias=args.bias,
                    noise=args.noise, vision=args.vision, outage=args.outage,
                    distortion=args.distortion, seed=args.seed, init=args.init,
                    duration_s=args.duration, options=options)
    tracks = args.vision[len("tracks:"):] if args.vision.startswith("tracks:") else None
    inputs = tuple(Path(p) for p in (args.data, args.model, tracks) if p is not None)
    prepare_out_dir(args.out, overwrite=args.overwrite, inputs=inputs)
    result, metrics = run(cfg, args.out)
    line = f"{len(result.t_ns)} estimates -> {args.out}"
    if "ape_m" in metrics:
        line += f"; APE {metrics['ape_m']:.3f} m, AOE {metrics['aoe_deg']:.2f} deg"
    if "rpe_m" in metrics and metrics["rpe_m"] is not None:
        line += f", RPE {metrics['rpe_m']:.3f} m, ROE {metrics['roe_deg']:.2f} deg"
    print(line)
    return 0
