"""``lbdu run``: build one :class:`EstimationProblem` from the options, run an
estimator on it, write its outputs.

Every estimator shares this path, so a filter/smoother comparison is one flag
apart. ``ESTIMATORS`` maps a name to ``"module:function"``; the function takes an
:class:`EstimationProblem` and returns an :class:`EstimatorResult`.

Outputs in the run folder: ``trajectory.tum`` (estimates at the camera stamps),
``metrics.json`` (APE/AOE/RPE/ROE against the ground truth, when there is one, and
the mean diagonal NEES ``nees_pos``/``nees_rot`` when the estimator gives covariances),
``cov_diag.npy`` ((M,15) error-state variances at the same stamps), ``bias.npy``
((M,6) estimated [b_g rad/s, b_a m/s^2] at the same stamps), ``timing.json``
``run.json`` (the resolved config, the sequence and what was chosen) and
``config.yaml`` (the same config as a ``--config`` file: :mod:`lbdu_gtsam.config`) and,
with a ground truth, ``trajectory.png`` and ``errors.png`` (:mod:`lbdu_gtsam.eval.run_figures`).

``metrics.json`` also says whether the run diverged (:mod:`lbdu_gtsam.health`:
``diverged``, ``divergence``, ``resets``, ``bridged_imu_gaps``, ``vision_end_s``,
``imu_only_s``, ``imu_only_tail_s``); each divergence and warning also goes to
stderr. A diverged run still writes every output; ``lbdu run`` then exits
:data:`~lbdu_gtsam.health.DIVERGED_EXIT`.
"""

from __future__ import annotations

import dataclasses
import gc
import importlib
import json
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from lbdu_gtsam.choices import (BiasMode, CameraPath, Distortion, EstimatorName, ImuGapMode,
                                InitMode, Integration, NoiseMode)
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimationProblem, EstimatorResult, default_options
from lbdu_gtsam.health import assess
from lbdu_gtsam.imu_gaps import ImuGapOptions
from lbdu_gtsam.io.atomic import atomic_path, write_text
from lbdu_gtsam.types import Sequence

if TYPE_CHECKING:   # the option structs import gtsam: not at ``lbdu --help``
    from lbdu_gtsam.options import EstimatorOptions

# The registry (open to more entries); the built-in names are :class:`EstimatorName`.
ESTIMATORS: dict[str, str] = {
    EstimatorName.MSCKF: "lbdu_gtsam.msckf.filter:run_msckf",
    EstimatorName.SMOOTHER: "lbdu_gtsam.smoother.fixed_lag:run_smoother",
    EstimatorName.BATCH: "lbdu_gtsam.smoother.batch:run_batch",
}


@dataclass
class RunConfig:
    """What ``lbdu run`` was asked for; see ``lbdu run --help``. The choices accept
    their words and become Enums (a bad word is a DataError listing the valid ones);
    :mod:`lbdu_gtsam.config` reads and writes it as YAML."""

    data: Path
    estimator: str = EstimatorName.MSCKF
    model: Path | None = None
    bias: BiasMode = BiasMode.RAW
    noise: NoiseMode = NoiseMode.FIXED
    vision: str = "simulate"
    outage: str | None = None
    distortion: Distortion | None = None
    seed: int = 0
    init: InitMode = InitMode.GT
    duration_s: float | None = None
    options: "EstimatorOptions" = field(default_factory=default_options)
    start_ns: int | None = None  # --init gt only: start at the first sample at or after this
    max_imu_gap_s: float | None = None  # None: IMU_GAP_PERIODS x the median interval
    imu_gaps: ImuGapMode = ImuGapMode.ERROR
    integration: Integration | None = None  # None: the model's scheme, else midpoint
    camera_path: CameraPath = CameraPath.GROUND_TRUTH   # --vision simulate's camera

    def __post_init__(self) -> None:
        self.bias = BiasMode.parse(self.bias, "--bias")
        self.noise = NoiseMode.parse(self.noise, "--noise")
        self.init = InitMode.parse(self.init, "--init")
        self.imu_gaps = ImuGapMode.parse(self.imu_gaps, "--imu-gaps")
        self.camera_path = CameraPath.parse(self.camera_path, "--camera-path")
        if self.integration is not None:
            self.integration = Integration.parse(self.integration, "--integration")
        if self.distortion is not None:
            self.distortion = Distortion.parse(self.distortion, "--distortion")
        from lbdu_gtsam.options import EstimatorOptions
        if not isinstance(self.options, EstimatorOptions):
            raise TypeError(f"options must be EstimatorOptions, got {type(self.options)}")


def load_estimator(name: str) -> Callable[[EstimationProblem], EstimatorResult]:
    if name not in ESTIMATORS:
        raise DataError("--estimator", f"unknown estimator {name!r}; expected one of "
                        f"{sorted(ESTIMATORS)}")
    module, func = ESTIMATORS[name].split(":")
    return getattr(importlib.import_module(module), func)


def make_tracks(seq: Sequence, vision: str, seed: int, distortion: str | None = None,
                camera_path: CameraPath = CameraPath.GROUND_TRUTH) -> tuple[object, dict]:
    """Tracks for ``--vision`` and notes: ``simulate``, ``tracks:FILE`` (saved tracks
    or an EqVIO csv), ``klt`` (the sequence's images) or ``none`` (IMU only).

    ``distortion`` (a ``--distortion`` spec) is applied to the images for ``klt``,
    which then tracks the shifted images; the caller applies it to the other tracks.
    ``camera_path``: the path ``simulate``'s camera follows
    (:mod:`lbdu_gtsam.vision.camera_path`)."""
    from lbdu_gtsam.io.asl import require_calib

    if vision == "none":
        return None, {"vision": "none"}
    calib = require_calib(seq, f"--vision {vision}")
    if vision == "simulate":
        from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks
        return (simulate_tracks(seq, seed=seed, config=SynthConfig(camera_path=camera_path)),
                {"vision": "simulate", "seed": seed, "camera_path": str(camera_path)})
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
        from lbdu_gtsam.vision.eqvio import is_eqvio_csv, read_eqvio_tracks
        if is_eqvio_csv(path):
            tracks, meta = read_eqvio_tracks(path, calib=calib, cam_t_ns=seq.cam_t_ns)
            return tracks, {"vision": f"eqvio:{path}", "T_BC_file": meta["T_BC"]}
        from lbdu_gtsam.vision.store import load_tracks
        return load_tracks(path), {"vision": f"tracks:{path}"}
    raise DataError("--vision", f"expected simulate, tracks:FILE, klt or none, got {vision!r}")


def build_problem(cfg: RunConfig, seq: Sequence | None = None) -> tuple[EstimationProblem, dict]:
    """The problem ``cfg`` describes and a dict of notes on what was chosen."""
    from lbdu_gtsam import initial_state
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.io.asl import load_sequence

    if seq is None:
        seq = load_sequence(cfg.data)
    try:
        model = bind(seq.imu, cfg.model, bias=cfg.bias, noise=cfg.noise, noise_params=seq.noise,
                     integration=cfg.integration)
    except ValueError as e:
        raise DataError("--model/--bias/--noise", str(e)) from None
    if cfg.model is not None and (cfg.bias, cfg.noise) != ("raw", "fixed"):
        from lbdu_gtsam.model_dir import check_domain
        check_domain(cfg.model, seq)
    tracks, notes = make_tracks(seq, cfg.vision, cfg.seed, cfg.distortion, cfg.camera_path)
    options, end_ns = cfg.options, None
    T_file = notes.pop("T_BC_file", None)
    if T_file is not None:
        from lbdu_gtsam.vision.rig import file_extrinsics
        T_BC = tuple(map(tuple, file_extrinsics(seq.calib, T_file, notes).tolist()))
        options = dataclasses.replace(options, camera=dataclasses.replace(options.camera,
                                                                          T_BC=T_BC))
    if cfg.vision.startswith("tracks:") and tracks.num_frames:
        # A track file may cover part of the sequence: stop where its frames end.
        end_ns = int(tracks.frame_t_ns[-1])
    # KLT tracked the distorted images already; other tracks get the shift here.
    track_distortion = None if cfg.vision == "klt" else cfg.distortion
    if tracks is not None and (cfg.outage or track_distortion):
        from lbdu_gtsam.vision.protocols import apply_protocols
        tracks = apply_protocols(tracks, seq.calib, seq.t0_ns, outage=cfg.outage,
                                 distortion=track_distortion)
    if cfg.init == InitMode.GT:
        x0 = initial_state.from_ground_truth(seq, model, cfg.start_ns)
    elif cfg.start_ns is not None:
        raise DataError("--init", f"a start stamp needs --init gt, got '{cfg.init}'")
    else:
        x0 = initial_state.static(seq, model)
    if cfg.duration_s is not None:
        end = x0.t_ns + int(round(cfg.duration_s * 1e9))
        end_ns = end if end_ns is None else min(end, end_ns)
    notes.update(sequence=seq.name, dataset=seq.dataset, init=cfg.init, start_ns=x0.t_ns,
                 b0=x0.b.tolist())
    gaps = ImuGapOptions(cfg.max_imu_gap_s, cfg.imu_gaps)
    return EstimationProblem(seq, model, tracks, x0, options, end_ns, gaps), notes


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Run the block with what exists now (the sequence, the tracks, the loaded modules)
    out of the cyclic GC's reach: it lives through an estimator's run, and its full
    collections would traverse it again and again (about 10 % of an MSCKF run). Given
    back on exit, so a long-lived process (an experiment worker) still collects it."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def evaluate(seq: Sequence, result: EstimatorResult) -> dict:
    """APE/AOE/RPE/ROE of the estimate against ``seq.gt`` (``lbdu_gtsam.eval.metrics``)."""
    from lbdu_gtsam.eval.metrics import coverage
    from lbdu_gtsam.eval.metrics import evaluate as eval_metrics
    from lbdu_gtsam.types import GroundTruth

    if seq.gt is None:
        return {"note": "no ground truth: no metrics"}
    est = GroundTruth(result.t_ns, result.p_WB, result.q_WB_wxyz)
    covered = seq.gt.covered(result.t_ns)
    if covered.sum() < 3:
        cov = coverage(est, seq.gt, int(covered.sum()))
        return {"note": f"only {int(covered.sum())} estimates inside the ground truth",
                "est_span_s": cov.est_span_s, "gt_covered_s": cov.gt_covered_s,
                "scored_fraction": cov.scored_fraction}
    try:
        return eval_metrics(est, seq.gt).to_dict()
    except DataError as e:
        # A diverged run still gets its timing and diagnostics written; the metrics say why
        # there are no numbers instead of the whole run failing (and health.assess why
        # it diverged).
        return {"note": str(e)}


def _mean_nees(seq: Sequence, result: EstimatorResult) -> dict:
    """``nees_pos``, ``nees_rot``: mean diagonal NEES against the ground truth, as the
    experiments compute it (:func:`lbdu_gtsam.eval.cells.run_nees`)."""
    from lbdu_gtsam.eval.cells import run_nees

    return run_nees(seq, result.t_ns, result.p_WB, result.q_WB_wxyz, result.cov_diag)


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
    with frozen_heap():
        t1, cpu1 = time.perf_counter(), time.process_time()
        result = estimator(problem)
        t_run, cpu_run = time.perf_counter() - t1, time.process_time() - cpu1
    if len(result.t_ns) == 0:
        if result.stopped is not None:
            raise DataError(cfg.estimator, f"stopped before its first estimate: {result.stopped}")
        raise DataError(cfg.data, "the estimator produced no estimate (no camera stamp in the "
                        "span it ran over)")
    write_tum(out / "trajectory.tum", result.t_ns, result.p_WB, result.q_WB_wxyz)
    if result.cov_diag is not None:
        _save_npy(out / "cov_diag.npy", result.cov_diag)
    _save_npy(out / "bias.npy", result.b)
    for name, (t, p, q) in result.trajectories.items():
        write_tum(out / f"trajectory_{name}.tum", t, p, q)
    metrics = evaluate(problem.seq, result)
    health = assess(problem, result)
    for line in health.warnings + [f"diverged: {d}" for d in health.divergences]:
        warnings.warn(line, stacklevel=2)
    metrics.update(health.to_json(result))
    if result.cov_diag is not None and "ape_m" in metrics:
        metrics.update(_mean_nees(problem.seq, result))
    span_s = result.span_s(problem.x0.t_ns)
    timing = dict(result.timing_s, build_s=t_build, estimator_s=t_run, estimator_cpu_s=cpu_run,
                  span_s=span_s, realtime_factor=span_s / t_run if t_run > 0 else None,
                  realtime_factor_cpu=span_s / cpu_run if cpu_run > 0 else None)
    from lbdu_gtsam.config import run_config_dict, write_config

    config = run_config_dict(cfg)
    diag = {k: v for k, v in result.diagnostics.items() if not isinstance(v, np.ndarray)}
    _write_json(out / "metrics.json", metrics)
    _write_json(out / "timing.json", timing)
    _write_json(out / "run.json", {"config": config, "notes": notes, "diagnostics": diag})
    write_config(out / "config.yaml", config)
    from lbdu_gtsam.eval.run_figures import write_for_run
    write_for_run(problem.seq, result, out, unaligned=cfg.init == "gt", outage=cfg.outage,
                  estimator=cfg.estimator)
    return result, metrics


def _save_npy(path: Path, a: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, a)


def _write_json(path: Path, obj: dict) -> None:
    def default(x):
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, np.generic):
            return x.item()
        return str(x)
    write_text(path, json.dumps(obj, indent=2, default=default) + "\n")
