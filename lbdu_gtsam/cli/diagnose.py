"""``lbdu diagnose``: trace IMU residuals to effects the model lacks, fit the fix,
report the error before and after."""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("diagnose", help="diagnose IMU residuals against ground truth")
    p.add_argument("--data", nargs="+", required=True, help="ASL sequence folder(s) to diagnose")
    p.add_argument("--train", nargs="*", default=None,
                   help="sequences to fit the fix on (default: first half of each --data)")
    p.add_argument("--model", help="model directory from `lbdu train` (default: raw model)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--window", type=float, default=1.0, help="trace window, s (default 1)")
    p.add_argument("--segment", type=float, default=20.0,
                   help="bias nuisance segment, s (default 20)")
    p.add_argument("--alpha", type=float, default=0.01, help="family-wise level (default 0.01)")
    p.add_argument("--json", action="store_true", help="print diagnosis.json to stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.diagnose import pipeline, report
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import load_sequence

    if args.model:
        raise DataError(args.model, "learned-model diagnosis needs a torch model binding, "
                        "which is not available yet; run without --model (raw model)")
    data = [load_sequence(p) for p in args.data]
    train = [load_sequence(p) for p in args.train] if args.train else None
    opts = pipeline.Options(trace_window_s=args.window, segment_s=args.segment,
                            alpha=args.alpha)
    d = pipeline.diagnose(data, train, opts)
    out = report.write(d, args.out)
    if args.json:
        print(json.dumps(d.json, indent=2))
    else:
        print(f"wrote {out / 'report.md'}")
        for line in d.json["claims"]:
            print(line)
        print("accepted effects:", ", ".join(d.json["accepted"]) or "none")
    return 0
