"""``lbdu diagnose``: trace IMU residuals to effects the model lacks, fit the fix,
report the error before and after."""

from __future__ import annotations

import argparse
import json

from lbdu_gtsam.cli.args import (add_integration, add_overwrite, model_dir, nonneg_int,
                                 positive_float, probability)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("diagnose", help="diagnose IMU residuals against ground truth")
    p.add_argument("--data", nargs="+", required=True, help="ASL sequence folder(s) to diagnose")
    p.add_argument("--train", nargs="*", default=None,
                   help="sequences to fit the fix on (default: first half of each --data)")
    p.add_argument("--model", type=model_dir, help="model directory from `lbdu train` "
                   "or a shipped model (euroc, tumvi); default: the raw model")
    p.add_argument("--mode", choices=["raw", "linear", "learned"],
                   help="residuals under the raw measurements, the model's Linear calibration "
                   "or its learned bias and noise (default: learned with --model, else raw)")
    add_integration(p)
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    add_overwrite(p)
    p.add_argument("--window", type=positive_float, default=1.0, help="trace window, s (default 1)")
    p.add_argument("--segment", type=positive_float, default=20.0,
                   help="bias nuisance segment, s (default 20)")
    p.add_argument("--alpha", type=probability, default=0.01,
                   help="family-wise level (default 0.01)")
    p.add_argument("--vision", help="also run the estimators with these tracks, test their "
                   "innovations and, with a fix, compare their APE/RPE before and after it on "
                   "the held-out data: simulate | tracks:FILE | klt (one --data sequence for a "
                   "file)")
    p.add_argument("--estimators", default="msckf,smoother,batch",
                   help="with --vision: comma-separated, of msckf, smoother, batch (default all)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the synthetic tracks")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="with --vision: stop the estimators S s after the start")
    p.add_argument("--sigma-px", type=positive_float,
                   help="estimators' feature noise std in px (default 1)")
    p.add_argument("--write-model", metavar="M2",
                   help="with --model M: write M plus the accepted effects (fitted on the "
                   "fitting split, a fixed calibration before the model) as a new model "
                   "directory M2, and report M against M2 on the held-out data (new or "
                   "empty unless --overwrite)")
    p.add_argument("--retrain", action="store_true",
                   help="with --write-model: continue M's training stages on the corrected "
                   "measurements of its training split (as `lbdu train --init M2`)")
    p.add_argument("--second-gt", choices=["csv", "tum", "mocap"],
                   help="a second, independent ground truth of each --data sequence (that file "
                   "of its folder): split the claims' residuals into the IMU's error and each "
                   "reference's (three-cornered hat)")
    p.add_argument("--json", action="store_true", help="print diagnosis.json to stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.diagnose import innovations, pipeline, report
    from lbdu_gtsam.diagnose.bindings import ModelBinding
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.io.out_dir import prepare_out_dir
    from lbdu_gtsam.model_dir import resolve_integration

    mode = args.mode or ("learned" if args.model else "raw")
    _check_fold_args(args, mode)
    inputs = tuple(args.data + (args.train or []) + ([args.model] if args.model else []))
    prepare_out_dir(args.out, overwrite=args.overwrite, inputs=inputs)
    raw_data = [load_sequence(p) for p in args.data]
    raw_train = [load_sequence(p) for p in args.train] if args.train else None
    scheme = resolve_integration(args.integration, args.model)
    model = ModelBinding(args.model, mode, raw_data + (raw_train or []), scheme)
    opts = pipeline.Options(trace_window_s=args.window, segment_s=args.segment,
                            alpha=args.alpha)
    name = (mode if mode == "raw" else f"{mode} ({args.model})") + f", {scheme} integration"
    vio = None
    if args.vision:
        if args.vision.startswith("tracks:") and len(raw_data) > 1:
            raise DataError("--vision", "a track file belongs to one sequence; pass one --data")
        from lbdu_gtsam.options import CameraOptions, EstimatorOptions
        options = (EstimatorOptions() if args.sigma_px is None else
                   EstimatorOptions(camera=CameraOptions(sigma_px=args.sigma_px)))
        vo = innovations.VisionOptions(
            args.vision, tuple(e.strip() for e in args.estimators.split(",") if e.strip()),
            args.seed, args.duration, options, args.alpha, scheme)
        vio = innovations.Estimators(vo, args.model, mode, {s.name: s for s in raw_data})
    second = _second_gt(args.data, raw_data, args.second_gt) if args.second_gt else None
    d = pipeline.diagnose_raw(raw_data, raw_train, opts, model, name, vio, second)
    if args.write_model:
        from lbdu_gtsam.diagnose import fold, loop
        fold.write_model(args.model, args.write_model, d.fix, args.retrain)
        after = ModelBinding(args.write_model, mode, raw_data + (raw_train or []),
                             scheme)
        d.json["loop"] = loop.compare(raw_data, raw_train, model, after, opts, args.model,
                                      args.write_model, vio.vision if vio else None)
        print(f"wrote model {args.write_model}: {', '.join(e.name for e in d.fix.effects)}")
    out = report.write(d, args.out)
    if args.json:
        print(json.dumps(d.json, indent=2))
    else:
        print(f"wrote {out / 'report.md'}")
        for line in d.json["claims"] + (d.json["vio"]["claims"] if vio else []):
            print(line)
        if vio:
            print("VIO before/after the fix:", report.vio_fix_summary(d.json["before_after_vio"]))
        print("accepted effects:", ", ".join(d.json["accepted"]) or "none")
    return 0


def _second_gt(paths: list[str], seqs: list, source: str) -> dict:
    """``--second-gt``: that ground-truth file of each --data folder, which must differ
    from the one the sequence was loaded with."""
    import numpy as np

    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import load_groundtruth

    out = {}
    for path, seq in zip(paths, seqs):
        gt = load_groundtruth(path, gt=source)
        if (len(gt.t_ns) == len(seq.gt.t_ns) and np.array_equal(gt.t_ns, seq.gt.t_ns)
                and np.allclose(gt.q_WB_wxyz, seq.gt.q_WB_wxyz)):
            raise DataError("--second-gt", f"{path}: '{source}' is the ground truth the "
                            "sequence was loaded with; expected the other, independent one")
        out[seq.name] = gt
    return out


def _check_fold_args(args: argparse.Namespace, mode: str) -> None:
    """--write-model needs a model it can extend; refused before any work."""
    from lbdu_gtsam.errors import DataError

    if args.retrain and not args.write_model:
        raise DataError("--retrain", "needs --write-model M2")
    if args.write_model:
        if not args.model or mode == "raw":
            raise DataError("--write-model", "needs --model M and --mode linear or learned "
                            "(the raw mode has no model to extend)")
        from lbdu_gtsam.diagnose.fold import check_new_model_dir
        check_new_model_dir(args.write_model, args.model, args.overwrite)
