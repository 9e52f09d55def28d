"""``lbdu simulate``: write a simulated recording as an ASL folder."""

from __future__ import annotations

import argparse

import numpy as np

from lbdu_gtsam.cli.args import nonneg_int, positive_float


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate IMU, ground truth and camera stamps "
                       "(ASL folder, no download)")
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument("--preset", default="euroc-like", choices=["euroc-like", "tumvi-like"],
                   help="room, motion, IMU and camera (default: euroc-like)")
    p.add_argument("--duration", type=positive_float, default=60.0, help="seconds (default: 60)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed (default: 0)")
    p.add_argument("--effect", action="append", default=[], metavar="NAME=VALUE",
                   help="plant an IMU effect (repeatable), e.g. gyro_scale=0.01, "
                   "imu_lever_arm=0.05,0,0.02; names in lbdu_gtsam.effects")
    p.add_argument("--declare-effects", action="store_true",
                   help="record the effects in effects.yaml (default: undeclared)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.effects import parse_effect
    from lbdu_gtsam.sim import simulate

    effects = [parse_effect(text) for text in args.effect]
    seq = simulate(args.out, args.preset, args.duration, args.seed, effects,
                   declare_effects=args.declare_effects)
    w = np.linalg.norm(seq.imu.gyro_radps - seq.gt.b_g, axis=1)
    speed = np.linalg.norm(seq.gt.v_WB, axis=1)
    path_m = np.sum(np.linalg.norm(np.diff(seq.gt.p_WB, axis=0), axis=1))
    print(f"wrote {seq.path}: {args.preset}, seed {args.seed}, {seq.duration_s:.1f} s")
    print(f"  imu0 {len(seq.imu)} samples at 200 Hz; ground truth {len(seq.gt)} poses; "
          f"cam0 {len(seq.cam_t_ns)} stamps at 20 Hz (no images)")
    print(f"  motion: path {path_m:.1f} m, peak speed {speed.max():.2f} m/s, "
          f"peak |w| {w.max():.2f} rad/s")
    print(f"  bias: |b_g| up to {np.abs(seq.gt.b_g).max():.4f} rad/s, "
          f"|b_a| up to {np.abs(seq.gt.b_a).max():.4f} m/s^2")
    if effects and args.declare_effects:
        print(f"  effects (declared in effects.yaml): {', '.join(n for n, _ in effects)}")
    elif effects:
        print(f"  effects: {len(effects)} applied, not declared in any output file")
    return 0
