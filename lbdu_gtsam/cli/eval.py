"""``lbdu eval EST GT``: APE / AOE / RPE / ROE of a TUM trajectory against ground truth."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lbdu_gtsam.cli.args import nonneg_float, positive_float
from lbdu_gtsam.eval.align import ALIGNMENTS, ASSOCIATIONS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="trajectory errors of an estimate against ground truth",
                       description="APE/AOE after alignment, RPE/ROE over ground-truth "
                       "segments of fixed path length (the paper's metrics).")
    p.add_argument("est", help="estimated trajectory, TUM file (t x y z qx qy qz qw)")
    p.add_argument("gt", help="ground truth: ASL sequence folder, ASL csv, or TUM file")
    p.add_argument("--align", choices=ALIGNMENTS, default="se3",
                   help="Umeyama alignment of the estimate (default: se3)")
    p.add_argument("--delta", type=positive_float, default=1.0,
                   help="RPE/ROE segment path length in m (default: 1.0)")
    p.add_argument("--assoc", choices=ASSOCIATIONS, default="nearest",
                   help="nearest: nearest stamps within --max-diff, as evo (default); "
                   "interp: ground truth interpolated at the estimate stamps")
    p.add_argument("--max-diff", type=nonneg_float, default=0.01,
                   help="largest stamp difference for --assoc nearest, s (default: 0.01)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--plot", metavar="PNG", type=Path,
                   help="write the trajectory (top and side views) to PNG and the errors over "
                   "time to PNG's name with _errors, e.g. run.png and run_errors.png")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.eval.metrics import evaluate
    from lbdu_gtsam.io.asl import load_groundtruth
    from lbdu_gtsam.io.tum import read_tum

    est = read_tum(args.est)
    gt = load_groundtruth(args.gt)
    ev = evaluate(est, gt, align_method=args.align, delta_m=args.delta,
                  association=args.assoc, max_diff_s=args.max_diff)
    if args.plot:
        _plot(args, est, gt)
    if args.json:
        print(json.dumps({"est": str(args.est), "gt": str(args.gt), **ev.to_dict()}, indent=2))
        return 0
    a, r = ev.absolute, ev.relative
    print(f"estimate      {args.est}  ({len(est)} poses)")
    print(f"ground truth  {args.gt}  ({len(gt)} poses)")
    print(f"associated    {ev.n_associated} poses ({args.assoc}), {ev.duration_s:.1f} s, "
          f"path {ev.path_length_m:.2f} m")
    print(f"coverage      {ev.coverage.summary()}")
    al = ev.alignment
    scale = f", scale {al.s:.4f}" if al.method == "sim3" else ""
    std = f", rotation +-{al.rot_std_deg:.2g} deg" if al.fallback is None and al.rot_std_deg else ""
    print(f"alignment     {al.description}{scale}{std}")
    print(f"APE  {a.ape_m:10.4f} m     (RMSE)")
    print(f"AOE  {a.aoe_deg:10.4f} deg   (RMSE)")
    if r.n:
        print(f"RPE  {r.rpe_m:10.4f} m     (mean over {r.n} segments of {r.delta_m:g} m)")
        print(f"ROE  {r.roe_deg:10.4f} deg   (mean over {r.n} segments of {r.delta_m:g} m)")
    else:
        print(f"RPE/ROE  n/a: the ground-truth path ({ev.path_length_m:.2f} m) is shorter "
              f"than --delta {r.delta_m:g} m")
    return 0


def _plot(args: argparse.Namespace, est, gt) -> None:
    from lbdu_gtsam.eval.run_figures import run_view, write_run_figures

    if args.plot.suffix.lower() != ".png":
        from lbdu_gtsam.errors import DataError
        raise DataError("--plot", f"expected a .png file name, got {str(args.plot)!r}")
    v = run_view(est, gt, align_method=args.align, association=args.assoc,
                 max_diff_s=args.max_diff, title=Path(args.est).name)
    paths = write_run_figures(v, args.plot, args.plot.with_name(f"{args.plot.stem}_errors.png"))
    # stderr: stdout stays the table or the JSON, whatever was asked for.
    print("plots: " + ", ".join(map(str, paths)), file=sys.stderr)
