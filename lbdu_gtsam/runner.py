"""``lbdu run``: build one :class:`EstimationProblem` from the options, run an
estimator on it, write its outputs.

Every estimator shares this path, so a filter/smoother comparison is one flag
apart. ``ESTIMATORS`` maps a name to ``"module:function"``; the function takes an
:class:`EstimationProblem` and returns an :class:`EstimatorResult`.

Outputs in the run folder: ``trajectory.tum`` (estimates at the camera stamps),
``metrics.json`` (APE/AOE/RPE/ROE against the ground truth, when there is one),
``cov_diag.npy`` ((M,15) error-state variances at the same stamps), ``bias.npy``
((M,6) estimated [b_g rad/s, b_a m/s^2] at the same stamps), ``timing.json``,
``run.json`` (the options, the sequence and what was chosen) and, with a ground truth,
``trajectory.png`` and ``errors.png`` (:mod:`lbdu_gtsam.eval.run_figures`).
"""

from __future__ import annotations

import importlib
import json
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimationProblem, EstimatorResult
from lbdu_gtsam.types import Sequence

ESTIMATORS: dict[str, str] = {
    "msckf": "lbdu_gtsam.msckf.filter:run_msckf",
    "smoother": "lbdu_gtsam.smoother.fixed_lag:run_smoother",
    "batch": "lbdu_gtsam.smoother.batch:run_batch",
}

# Eqvio extrinsics and the sequence calibration must agree this well (rad, m).
T_BC_TOL = (1e-3, 1e-3)


@dataclass
class RunConfig:
    """What ``lbdu run`` was asked for; see ``lbdu run --help``."""

    data: Path
    estimator: str = "msckf"
    model: Path | None = None
    bias: str = "raw"
    noise: str = "fixed"
    vision: str = "simulate"
    outage: str | None = None
    distortion: str | None = None
    seed: int = 0
    init: str = "gt"
    duration_s: float | None = None
    options: dict = field(default_factory=dict)
    start_ns: int | None = None  # --init gt only: start at the first sample at or after this


def load_estimator(name: str) -> Callable[[EstimationProblem], EstimatorResult]:
    if name not in ESTIMATORS:
        raise DataError("--estimator", f"unknown estimator {name!r}; expected one of "
                        f"{sorted(ESTIMATORS)}")
    module, func = ESTIMATORS[name].split(":")
    return getattr(importlib.import_module(module), func)


def _is_eqvio_csv(path: Path) -> bool:
    with open(path) as f:
        return f.readline().lstrip().startswith("row_type")


def make_tracks(seq: Sequence, vision: str, seed: int,
                distortion: str | None = None) -> tuple[object, dict]:
    """Tracks for ``--vision`` and notes: ``simulate``, ``tracks:FILE`` (saved tracks
    or an EqVIO csv), ``klt`` (the sequence's images) or ``none`` (IMU only).

    ``distortion`` (a ``--distortion`` spec) is applied to the images for ``klt``,
    which then tracks the shifted images; the caller applies it to the other tracks."""
    from lbdu_gtsam.io.asl import require_calib

    if vision == "none":
        return None, {"vision": "none"}
    calib = require_calib(seq, f"--vision {vision}")
    if vision == "simulate":
        from lbdu_gtsam.vision.synth import simulate_tracks
        return simulate_tracks(seq, seed=seed), {"vision": "simulate", "seed": seed}
    if vision == "klt":
        from lbdu_gtsam.vision.klt import track_klt
        if not seq.image_paths:
            raise DataError(seq.path, "--vision klt needs the camera images (mav0/cam0/data)")
        from lbdu_gtsam.vision.protocols import parse_distortion
        cam_t = np.asarray(seq.cam_t_ns)[:len(seq.image_paths)]
        ramp = parse_distortion(distortion) if distortion else None
        return (track_klt(seq.image_paths, cam_t, calib, distortion=ramp, t0_ns=seq.t0_ns),
                {"vision": "klt", "distortion": "images" if ramp else None})
    if vision.startswith("tracks:"):
        path = Path(vision[len("tracks:"):])
        if not path.is_file():
            raise DataError(path, "file not found (expected saved tracks .npz/.csv or an "
                            "EqVIO csv)")
        if path.suffix == ".csv" and _is_eqvio_csv(path):
            from lbdu_gtsam.vision.eqvio import read_eqvio_tracks
            tracks, meta = read_eqvio_tracks(path, calib=calib, cam_t_ns=seq.cam_t_ns)
            return tracks, {"vision": f"eqvio:{path}", "T_BC_file": meta["T_BC"]}
        from lbdu_gtsam.vision.store import load_tracks
        return load_tracks(path), {"vision": f"tracks:{path}"}
    raise DataError("--vision", f"expected simulate, tracks:FILE, klt or none, got {vision!r}")


def _extrinsics(seq: Sequence, notes: dict) -> np.ndarray | None:
    """The file's ``T_BC`` where it comes with one, after checking it against ``seq.calib``."""
    T_file = notes.pop("T_BC_file", None)
    if T_file is None:
        return None
    from lbdu_gtsam import so3
    T_cal = seq.calib.T_BC
    d_rot = float(np.linalg.norm(so3.log(T_cal[:3, :3].T @ T_file[:3, :3])))
    d_pos = float(np.linalg.norm(T_cal[:3, 3] - T_file[:3, 3]))
    notes["T_BC_difference"] = {"rotation_rad": d_rot, "translation_m": d_pos}
    if d_rot > T_BC_TOL[0] or d_pos > T_BC_TOL[1]:
        warnings.warn(f"track file extrinsics differ from the sequence calibration by "
                      f"{d_rot:.2e} rad, {d_pos:.2e} m: using the file's (the tracks were "
                      "made with it)", stacklevel=2)
    return np.asarray(T_file, dtype=float)


def build_problem(cfg: RunConfig, seq: Sequence | None = None) -> tuple[EstimationProblem, dict]:
    """The problem ``cfg`` describes and a dict of notes on what was chosen."""
    from lbdu_gtsam import initial_state
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.io.asl import load_sequence

    if seq is None:
        seq = load_sequence(cfg.data)
    try:
        model = bind(seq.imu, cfg.model, bias=cfg.bias, noise=cfg.noise, noise_params=seq.noise)
    except ValueError as e:
        raise DataError("--model/--bias/--noise", str(e)) from None
    tracks, notes = make_tracks(seq, cfg.vision, cfg.seed, cfg.distortion)
    options = dict(cfg.options)
    T_BC = _extrinsics(seq, notes)
    if T_BC is not None:
        options["T_BC"] = T_BC
    if cfg.vision.startswith("tracks:") and tracks.num_frames:
        # A track file may cover part of the sequence: stop where its frames end.
        options["end_ns"] = int(tracks.frame_t_ns[-1])
    # KLT tracked the distorted images already; other tracks get the shift here.
    track_distortion = None if cfg.vision == "klt" else cfg.distortion
    if tracks is not None and (cfg.outage or track_distortion):
        from lbdu_gtsam.vision.protocols import apply_protocols
        tracks = apply_protocols(tracks, seq.calib, seq.t0_ns, outage=cfg.outage,
                                 distortion=track_distortion)
    if cfg.init == "gt":
        x0 = initial_state.from_ground_truth(seq, model, cfg.start_ns)
    elif cfg.start_ns is not None:
        raise DataError("--init", f"a start stamp needs --init gt, got {cfg.init!r}")
    elif cfg.init == "static":
        x0 = initial_state.static(seq, model)
    else:
        raise DataError("--init", f"expected gt or static, got {cfg.init!r}")
    if cfg.duration_s is not None:
        end = x0.t_ns + int(round(cfg.duration_s * 1e9))
        options["end_ns"] = min(end, options.get("end_ns", end))
    notes.update(sequence=seq.name, dataset=seq.dataset, init=cfg.init, start_ns=x0.t_ns,
                 b0=x0.b.tolist())
    return EstimationProblem(seq, model, tracks, x0, options), notes


def evaluate(seq: Sequence, result: EstimatorResult) -> dict:
    """APE/AOE/RPE/ROE of the estimate against ``seq.gt`` (``lbdu_gtsam.eval.metrics``)."""
    from lbdu_gtsam.eval.metrics import evaluate as eval_metrics
    from lbdu_gtsam.types import GroundTruth

    if seq.gt is None:
        return {"note": "no ground truth: no metrics"}
    est = GroundTruth(result.t_ns, result.p_WB, result.q_WB_wxyz)
    covered = seq.gt.covered(result.t_ns)
    if covered.sum() < 3:
        return {"note": f"only {int(covered.sum())} estimates inside the ground truth"}
    try:
        return eval_metrics(est, seq.gt).to_dict()
    except DataError as e:
        # A diverged run still gets its timing and diagnostics written; the metrics say why
        # there are no numbers instead of the whole run failing.
        return {"diverged": True, "note": str(e)}


def run(cfg: RunConfig, out_dir: str | Path, seq: Sequence | None = None
        ) -> tuple[EstimatorResult, dict]:
    """Build, run and write; returns the result and the metrics dict."""
    from lbdu_gtsam.io.tum import write_tum

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    problem, notes = build_problem(cfg, seq)
    t_build = time.perf_counter() - t0
    estimator = load_estimator(cfg.estimator)
    t1 = time.perf_counter()
    result = estimator(problem)
    t_run = time.perf_counter() - t1
    if len(result.t_ns) == 0:
        raise DataError(cfg.data, "the estimator produced no estimate (no camera stamp in the "
                        "span it ran over)")
    write_tum(out / "trajectory.tum", result.t_ns, result.p_WB, result.q_WB_wxyz)
    if result.cov_diag is not None:
        np.save(out / "cov_diag.npy", result.cov_diag)
    np.save(out / "bias.npy", result.b)
    for name, (t, p, q) in result.trajectories.items():
        write_tum(out / f"trajectory_{name}.tum", t, p, q)
    metrics = evaluate(problem.seq, result)
    span_s = result.span_s(problem.x0.t_ns)
    timing = dict(result.timing_s, build_s=t_build, estimator_s=t_run, span_s=span_s,
                  realtime_factor=span_s / t_run if t_run > 0 else None)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    config["options"] = {k: v for k, v in cfg.options.items()}
    diag = {k: v for k, v in result.diagnostics.items() if not isinstance(v, np.ndarray)}
    _write_json(out / "metrics.json", metrics)
    _write_json(out / "timing.json", timing)
    _write_json(out / "run.json", {"config": config, "notes": notes, "diagnostics": diag})
    from lbdu_gtsam.eval.run_figures import write_for_run
    write_for_run(problem.seq, result, out, unaligned=cfg.init == "gt", outage=cfg.outage,
                  estimator=cfg.estimator)
    return result, metrics


def _write_json(path: Path, obj: dict) -> None:
    def default(x):
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, np.generic):
            return x.item()
        return str(x)
    path.write_text(json.dumps(obj, indent=2, default=default) + "\n")
