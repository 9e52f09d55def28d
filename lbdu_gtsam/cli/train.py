"""``lbdu train``: fit the learned IMU models (three stages) on a dataset's train split."""

from __future__ import annotations

import argparse
from pathlib import Path

from lbdu_gtsam.cli.args import (add_overwrite, held_fraction, model_dir, nonneg_int,
                                 positive_int)


def add_parser(sub: argparse._SubParsersAction) -> None:
    from lbdu_gtsam.choices import Integration, NoiseFloor, OdeInput

    p = sub.add_parser("train", help="train bias ODE, uncertainty model and Linear baseline")
    p.add_argument("--data", required=True, help="dataset root holding the split's sequence folders")
    p.add_argument("--dataset", required=True, choices=["euroc", "tumvi"])
    p.add_argument("--stages", default="gyro,accel,noise",
                   help="comma-separated, in order (default: gyro,accel,noise); 'tuned' "
                        "adds the 12 tuned-constant densities of --noise tuned (a fit of "
                        "minutes, after the others or alone with --init)")
    p.add_argument("--preset", default="cpu-quick", choices=["cpu-quick", "cpu-full", "paper"],
                   help="cpu-quick (minutes), cpu-full (10x its steps, width 64) or paper "
                   "(1600 epochs at width 512, a GPU's work)")
    p.add_argument("--out", required=True, help="run directory (model directory + checkpoint); "
                   "new or empty unless --resume or --overwrite")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    add_overwrite(p)
    p.add_argument("--init", default=None, metavar="MODEL_DIR", type=model_dir,
                   help="start from this model directory's bias ODE and Linear weights "
                        "(same split and preset), e.g. with --stages noise")
    p.add_argument("--ode-input", default="linear", choices=OdeInput.values(),
                   help="what the learned bias is subtracted from: the fitted Linear "
                        "calibration A u~ + c (default) or the raw samples (the paper)")
    p.add_argument("--integration", default=Integration.MIDPOINT.value, choices=Integration.values(),
                   help="how consecutive samples are integrated: midpoint rule (default) or "
                        "the paper's zero-order hold (eq. 11); recorded in the model directory")
    p.add_argument("--val-fraction", type=held_fraction, default=0.0, metavar="F",
                   help="hold out the last F of each training sequence from the bias stages "
                        "and end each with its best epoch there (early stopping; default 0: off)")
    p.add_argument("--noise-floor", default=NoiseFloor.DATASHEET.value, choices=NoiseFloor.values(),
                   help="floor of the uncertainty net's white densities: the datasheet's "
                        "(default, a hard bound) or the tuned constants stage 3 fits first, "
                        "the net then fitted as the excess over them (recorded in the model)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default: 1, or OMP_NUM_THREADS if set; "
                        "one is fastest here, see `lbdu bench train`)")
    p.set_defaults(func=run)


def find_split(data: Path, dataset: str, part: str) -> list[Path]:
    """Folders of the split's sequences under ``data`` (searched recursively)."""
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import find_sequences
    from lbdu_gtsam.training.splits import split

    found = {p.name: p for p in find_sequences(data)}
    names = split(dataset, part)
    missing = [n for n in names if n not in found]
    if missing:
        raise DataError(data, f"{dataset} {part} split needs {', '.join(missing)} (not found below)")
    return [found[n] for n in names]


def run(args: argparse.Namespace) -> int:
    import torch

    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import domain_meta
    from lbdu_gtsam.pretrained import provenance
    from lbdu_gtsam.io.out_dir import check_out_dir, prepare_out_dir
    from lbdu_gtsam.training.data import prepare
    from lbdu_gtsam.training.trainer import PRESETS, STAGES, TUNED, train

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in (*STAGES, TUNED)]
    if bad:
        raise SystemExit(f"lbdu train: unknown stage(s) {bad}; choose from "
                         f"{[*STAGES, TUNED]}")
    if args.resume and args.overwrite:
        raise DataError("--resume/--overwrite", "choose one: continue the run or start afresh")
    if args.resume:
        check_out_dir(Path(args.out))
    else:
        inputs = (Path(args.data),) + ((Path(args.init),) if args.init else ())
        prepare_out_dir(args.out, overwrite=args.overwrite, inputs=inputs)
    seq_dirs = find_split(Path(args.data), args.dataset, "train")
    seqs = [load_sequence(p) for p in seq_dirs]
    meta = {"data": str(args.data), **domain_meta(seqs),
            "provenance": provenance(seq_dirs, args.preset, args.seed)}
    train([prepare(s) for s in seqs], args.out, stages=stages, preset=PRESETS[args.preset],
          noise=seqs[0].noise, dataset=args.dataset, seed=args.seed, resume=args.resume,
          meta=meta, init=args.init,
          ode_input=args.ode_input, integration=args.integration,
          val_fraction=args.val_fraction, noise_floor=args.noise_floor)
    print(f"model directory: {args.out}")
    return 0
