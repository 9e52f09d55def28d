"""``lbdu integrate``: open-loop IMU integration from the GT initial state, AOE over time."""

from __future__ import annotations

import argparse
import json

from lbdu_gtsam.cli.args import add_integration, model_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("integrate", help="open-loop gyro (and strapdown) integration vs ground truth")
    p.add_argument("--data", required=True, help="sequence folder")
    p.add_argument("--model", type=model_dir,
                   help="model directory or a shipped model (euroc, tumvi); needed by linear "
                   "and learned")
    p.add_argument("--mode", default="learned", choices=["raw", "raw-static", "linear", "learned"])
    p.add_argument("--full", action="store_true", help="also strapdown velocity and position")
    p.add_argument("--max-imu-gap", type=float, metavar="S",
                   help="a longer IMU sample interval stops with exit 2, s (default 5 x the "
                   "median interval)")
    add_integration(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--plot", help="write AOE over time to this image file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import check_domain, load_model
    from lbdu_gtsam.training.openloop import integrate_mode

    seq = load_sequence(args.data)
    model = load_model(args.model) if args.model else None
    if model is not None and args.mode in ("linear", "learned"):
        check_domain(args.model, seq)
    res, scheme = integrate_mode(seq, args.mode, model, full=args.full,
                                 max_imu_gap_s=args.max_imu_gap, integration=args.integration)
    summary = {k: v for k, v in res.items() if not hasattr(v, "shape")}
    summary["mode"], summary["integration"] = args.mode, scheme.value
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        line = (f"{seq.name} {args.mode} ({scheme}): AOE mean {res['aoe_mean_deg']:.3f} deg, "
                f"max {res['aoe_max_deg']:.3f} deg over {res['t_s'][-1]:.1f} s")
        if args.full:
            line += (f"; position error mean {res['pos_mean_m']:.2f} m, max {res['pos_max_m']:.2f} m; "
                     f"velocity error mean {res['vel_mean_mps']:.3f} m/s")
        print(line)
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 3))
        ax.plot(res["t_s"], res["aoe_deg"], lw=1, label=args.mode)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("AOE [deg]")
        ax.set_title(f"{seq.name}: open-loop orientation error")
        ax.legend()
        fig.tight_layout()
        from lbdu_gtsam.io.atomic import atomic_path
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, dpi=120)
    return 0
