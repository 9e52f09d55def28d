"""``lbdu run``: one estimator on one sequence, outputs in a folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lbdu_gtsam.cli.args import (add_camera_path, add_integration, add_overwrite, model_dir,
                                 nonneg_int, positive_float, positive_int)

# Each flag's place in the config file (lbdu_gtsam.config.RunFile); a flag given wins.
FLAG_KEYS = {"data": "data", "estimator": "estimator", "model": "imu.model", "bias": "imu.bias",
             "noise": "imu.noise", "vision": "vision.source", "seed": "vision.seed",
             "outage": "protocols.outage", "distortion": "protocols.distortion",
             "init": "init.mode", "duration": "duration_s",
             "sigma_px": "options.camera.sigma_px", "window": "options.msckf.window",
             "max_imu_gap": "imu.max_gap_s", "imu_gaps": "imu.gaps",
             "integration": "imu.integration", "camera_path": "vision.camera_path"}


class _PrintConfig(argparse.Action):
    """``--print-config``: the full default config as YAML on stdout, then exit."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from lbdu_gtsam.config import RunFile, dump_yaml
        from lbdu_gtsam.options import to_mapping

        print(dump_yaml(to_mapping(RunFile())), end="")
        parser.exit(0)


def add_parser(sub: argparse._SubParsersAction) -> None:
    from lbdu_gtsam.choices import BiasMode, Distortion, ImuGapMode, InitMode, NoiseMode
    from lbdu_gtsam.runner import ESTIMATORS

    p = sub.add_parser("run", help="run an estimator (filter, smoother) on a sequence",
                       description="Build one estimation problem and run an estimator on it. "
                       "Writes trajectory.tum, metrics.json, cov_diag.npy, timing.json, run.json "
                       "and config.yaml (the resolved config: --config it to repeat the run). "
                       "Settings come from the defaults, then --config, then the flags given. "
                       "--out must be new or empty unless --overwrite. "
                       "Exit status: 0 done; 2 bad input (e.g. an IMU gap without --imu-gaps "
                       "bridge); 3 the estimate diverged (outputs written, metrics.json "
                       "'diverged' says why).")
    p.add_argument("--config", type=Path, metavar="YAML",
                   help="run config file (see --print-config); flags given override it")
    p.add_argument("--print-config", action=_PrintConfig, nargs=0,
                   help="print the full default config (YAML) and exit")
    p.add_argument("--estimator", choices=sorted(ESTIMATORS), help="default msckf")
    p.add_argument("--data", type=Path, help="ASL sequence folder (or data: in --config)")
    p.add_argument("--model", type=model_dir, help="model directory from `lbdu train` "
                   "or a shipped model (euroc, tumvi); needed unless --bias raw --noise fixed")
    p.add_argument("--bias", choices=BiasMode.values(),
                   help="random-walk bias or the learned bias ODE (default raw)")
    p.add_argument("--noise", choices=NoiseMode.values(),
                   help="datasheet noise densities (default fixed) or the learned uncertainty "
                   "model")
    add_integration(p)
    add_camera_path(p)
    p.add_argument("--vision",
                   help="simulate (default) | tracks:FILE (saved tracks or EqVIO csv) | klt | none")
    p.add_argument("--outage", metavar="S:D", help="drop all features from S s for D s")
    p.add_argument("--distortion", choices=Distortion.values(), help="the paper's pixel-shift ramp")
    p.add_argument("--seed", type=nonneg_int, help="seed of the synthetic tracks (default 0)")
    p.add_argument("--init", choices=InitMode.values(),
                   help="initial state from ground truth (default) or a static alignment")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop S s after the start")
    p.add_argument("--sigma-px", type=positive_float, help="feature noise std in px (default 1)")
    p.add_argument("--window", type=positive_int,
                   help="MSCKF clone window (default 10, the paper's; 30: more accurate, 3x slower)")
    p.add_argument("--max-imu-gap", type=positive_float, metavar="S",
                   help="longest IMU sample interval that is not a gap, s (default 5 x the "
                   "median interval: 25 ms at 200 Hz)")
    p.add_argument("--imu-gaps", choices=ImuGapMode.values(),
                   help="a longer gap stops the run (error, the default: exit 2) or is bridged "
                   "(bridge: inflated IMU noise across it, recorded in metrics.json)")
    p.add_argument("--out", required=True, type=Path, help="output folder (new or empty)")
    add_overwrite(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from lbdu_gtsam.config import load_run_file, to_run_config
    from lbdu_gtsam.health import DIVERGED_EXIT
    from lbdu_gtsam.io.out_dir import prepare_out_dir
    from lbdu_gtsam.runner import run

    flags = {key: getattr(args, name) for name, key in FLAG_KEYS.items()}
    cfg = to_run_config(load_run_file(args.config, flags))
    tracks = cfg.vision[len("tracks:"):] if cfg.vision.startswith("tracks:") else None
    inputs = tuple(Path(p) for p in (cfg.data, cfg.model, tracks) if p is not None)
    prepare_out_dir(args.out, overwrite=args.overwrite, inputs=inputs)
    result, metrics = run(cfg, args.out)
    line = f"{len(result.t_ns)} estimates -> {args.out}"
    if "ape_m" in metrics:
        line += f"; APE {metrics['ape_m']:.3f} m, AOE {metrics['aoe_deg']:.2f} deg"
    if "rpe_m" in metrics and metrics["rpe_m"] is not None:
        line += f", RPE {metrics['rpe_m']:.3f} m, ROE {metrics['roe_deg']:.2f} deg"
    print(line)
    if metrics.get("align") == "origin":
        print(f"alignment: {metrics['alignment']}")
    if metrics.get("scored_fraction", 1.0) < 1.0:
        print(f"coverage: ground truth covers {metrics['gt_covered_s']:.1f} s of the estimate's "
              f"{metrics['est_span_s']:.1f} s; {metrics['scored_fraction']:.1%} of the estimates "
              "scored")
    if metrics.get("diverged"):
        # The outputs are written (to look at), but the numbers are not a result.
        print(f"lbdu run: error: the estimate diverged ({'; '.join(metrics['divergence'])}); "
              f"see {args.out / 'metrics.json'}", file=sys.stderr)
        return DIVERGED_EXIT
    return 0
