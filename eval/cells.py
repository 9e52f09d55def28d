"""One experiment cell: a run of :func:`lbdu_gtsam.runner.run` (or an open-loop integration)
plus what the tables and figures need beyond the runner's own metrics.

Per cell the runner writes ``trajectory.tum``, ``metrics.json``, ``cov_diag.npy``,
``timing.json`` (and ``bias.npy``); this module adds ``series.npz``, the time series
the report plots without touching the data again. Times in it are seconds from the
sequence start ``seq.t0_ns`` (the protocols' clock).

Consistency: the estimators start from the ground-truth state, so the estimate and
the ground truth share one world frame and the *unaligned* errors are the filter's
actual errors. With the estimator contract's error state (``R = R^ Exp(dtheta)``,
``p = p^ + dp`` in the world frame, :class:`lbdu_gtsam.estimator.EstimatorResult`)

- position NEES_k = sum_i dp_i^2 / P_pp,ii (dof 3), dp = p_gt - p^;
- orientation NEES_k = sum_i dtheta_i^2 / P_thth,ii (dof 3), dtheta = Log(R^^T R_gt).

Only the diagonal marginals are saved (``cov_diag.npy``), so these ignore the
cross-correlations between axes: an approximation of the full-block NEES
``e^T P^-1 e``; a consistent estimator averages about 3 on either.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.choices import CameraPath
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval.align import align
from lbdu_gtsam.eval.grid import Cell
from lbdu_gtsam.eval.metrics import relative_errors
from lbdu_gtsam.io.atomic import atomic_path
from lbdu_gtsam.types import Sequence, seconds

SERIES = "series.npz"
RECOVERY_WINDOW_S = 10.0   # recovery RPE: segments starting in the first 10 s after the outage
RECOVERY_DT_S = 1.0        # ... each 1 s long (the paper's Fig. outage (b))
# What a diverged cell reports as NaN (the keys the report's tables read).
ERROR_METRICS = ("ape_m", "aoe_deg", "rpe_m", "roe_deg", "recovery_rpe_m", "nees_pos_mean",
                 "nees_rot_mean")


def nees_diag(err: np.ndarray, var: np.ndarray) -> np.ndarray:
    """``sum_i err_i^2 / var_i`` per row of (M,3) errors and (M,3) variances (diagonal NEES)."""
    return np.sum(err ** 2 / var, axis=1)


def time_pairs(t_s: np.ndarray, start_s: float, stop_s: float, dt_s: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """``(i, j)``: starts ``start_s <= t_i < stop_s`` and the first ``j`` with ``t_j >= t_i + dt_s``."""
    i = np.nonzero((t_s >= start_s) & (t_s < stop_s))[0]
    j = np.searchsorted(t_s, t_s[i] + dt_s - 1e-9, side="left")
    keep = j < len(t_s)
    return i[keep], j[keep]


def _gt_at(seq: Sequence, t_ns: np.ndarray):
    """The ground truth at ``t_ns`` and the (M,) mask of the stamps it covers (>= 3)."""
    gt = seq.gt.interpolate(t_ns, strict=False)
    ok = np.all(np.isfinite(gt.p_WB), axis=1) & np.all(np.isfinite(gt.q_WB_wxyz), axis=1)
    if ok.sum() < 3:
        raise ValueError(f"only {int(ok.sum())} estimates inside the ground truth")
    return gt, ok


def unaligned_errors(p: np.ndarray, R: np.ndarray, p_gt: np.ndarray, R_gt: np.ndarray,
                     cov_diag: np.ndarray | None) -> dict[str, np.ndarray]:
    """The unaligned errors ``dp_W``, ``dtheta`` (module doc) of (M,3) positions and (M,3,3)
    rotations and, with (M,15) ``cov_diag``, the per-row diagonal ``nees_pos``, ``nees_rot``."""
    out = {"dp_W": p_gt - p, "dtheta": so3.log(np.swapaxes(R, 1, 2) @ R_gt)}
    if cov_diag is not None:
        out["nees_rot"] = nees_diag(out["dtheta"], cov_diag[:, 0:3])
        out["nees_pos"] = nees_diag(out["dp_W"], cov_diag[:, 6:9])
    return out


def run_nees(seq: Sequence, t_ns: np.ndarray, p_WB: np.ndarray, q_WB_wxyz: np.ndarray,
             cov_diag: np.ndarray) -> dict[str, float | None]:
    """Mean diagonal NEES (:func:`mean_nees`) of one run against ``seq.gt``: no alignment,
    the estimators start from the ground truth (module doc)."""
    gt, ok = _gt_at(seq, t_ns)
    return mean_nees(unaligned_errors(p_WB[ok], so3.quat_to_matrix(q_WB_wxyz[ok]), gt.p_WB[ok],
                                      so3.quat_to_matrix(gt.q_WB_wxyz[ok]), cov_diag[ok]))


def cell_series(seq: Sequence, t_ns: np.ndarray, p_WB: np.ndarray, q_WB_wxyz: np.ndarray,
                b: np.ndarray, cov_diag: np.ndarray | None,
                outage: tuple[float, float] | None = None) -> dict[str, np.ndarray]:
    """Errors over time of one estimate against ``seq.gt`` (interpolated at the estimate stamps).

    Returned arrays (M rows, the stamps the ground truth covers): ``t_s``; SE(3)-aligned
    ``p_est``, ``q_est`` and ``p_gt``, ``q_gt``; their errors ``pos_err_m``,
    ``rot_err_deg``; the unaligned (GT-initialized) errors ``dp_W`` (m) and ``dtheta``
    (rad) (see the module doc); ``b_est`` (6) and, where the ground truth has one,
    ``b_gt``; with ``cov_diag`` ``sigma_theta`` (rad), ``sigma_p`` (m), ``nees_pos``,
    ``nees_rot``; with ``outage`` ``pos_err_pre_m``, the position error after an SE(3)
    alignment fitted on the poses before the outage only (unaligned when those poses
    are too few or too static to fix one).
    """
    gt, ok = _gt_at(seq, t_ns)
    p, R = p_WB[ok], so3.quat_to_matrix(q_WB_wxyz[ok])
    p_gt, R_gt = gt.p_WB[ok], so3.quat_to_matrix(gt.q_WB_wxyz[ok])
    al = align(p, p_gt, "se3")
    p_al, R_al = al.apply(p, R)
    out = {
        "t_s": seconds(t_ns[ok], seq.t0_ns),
        "p_est": p_al, "q_est": so3.quat_from_matrix(R_al),
        "p_gt": p_gt, "q_gt": gt.q_WB_wxyz[ok],
        "pos_err_m": np.linalg.norm(p_al - p_gt, axis=1),
        "rot_err_deg": np.degrees(np.linalg.norm(so3.log(np.swapaxes(R_al, 1, 2) @ R_gt), axis=1)),
        **unaligned_errors(p, R, p_gt, R_gt, None if cov_diag is None else cov_diag[ok]),
        "b_est": b[ok],
    }
    if gt.b_g is not None and gt.b_a is not None:
        out["b_gt"] = np.c_[gt.b_g, gt.b_a][ok]
    if cov_diag is not None:
        cov = cov_diag[ok]
        out["sigma_theta"] = np.sqrt(cov[:, 0:3])
        out["sigma_p"] = np.sqrt(cov[:, 6:9])
    if outage is not None:
        pre = out["t_s"] < outage[0]
        try:
            al_pre = align(p[pre], p_gt[pre], "se3")
            out["pos_err_pre_m"] = np.linalg.norm(al_pre.apply(p, R)[0] - p_gt, axis=1)
        except DataError:
            # Too little motion before the outage to fix a rotation: the run started from
            # the ground truth, so its own frame is the pre-outage one.
            out["pos_err_pre_m"] = np.linalg.norm(out["dp_W"], axis=1)
    return out


def recovery_rpe(series: dict[str, np.ndarray], outage: tuple[float, float]) -> float | None:
    """RMSE of the 1 s relative translation errors of segments starting in the 10 s after
    the images resume (m); None when no such segment exists."""
    end = outage[0] + outage[1]
    pairs = time_pairs(series["t_s"], end, end + RECOVERY_WINDOW_S, RECOVERY_DT_S)
    if len(pairs[0]) == 0:
        return None
    R_est, R_gt = so3.quat_to_matrix(series["q_est"]), so3.quat_to_matrix(series["q_gt"])
    rel = relative_errors(series["p_est"], R_est, series["p_gt"], R_gt, pairs=pairs)
    return float(np.sqrt(np.mean(rel.trans_err_m ** 2)))


def mean_nees(series: dict[str, np.ndarray]) -> dict[str, float | None]:
    """``nees_pos``, ``nees_rot``: the mean diagonal NEES of a series (module doc); None
    without covariances or where a NEES is not finite."""
    out = {}
    for k in ("nees_pos", "nees_rot"):
        v = series.get(k)
        out[k] = float(np.mean(v)) if v is not None and np.all(np.isfinite(v)) else None
    return out


def summary(series: dict[str, np.ndarray]) -> dict:
    """Scalar consistency figures of a series: mean NEES (None without covariances)."""
    return {f"{k}_mean": v for k, v in mean_nees(series).items()}


def _outage(cell: Cell) -> tuple[float, float] | None:
    o = cell.protocol_dict.get("outage")
    return (float(o[0]), float(o[1])) if o is not None else None


def _model_for(ctx: dict, dataset: str, cell: Cell) -> str | None:
    if cell.bias == "raw" and cell.noise == "fixed":
        return None
    models = ctx.get("models", {})
    return models.get(dataset, models.get("*"))


def _save_series(cell_dir: Path, series: dict[str, np.ndarray]) -> None:
    with atomic_path(cell_dir / SERIES) as tmp:
        np.savez_compressed(tmp, **series)


def run_cell(cell: Cell, cell_dir: Path, ctx: dict) -> dict:
    """An estimator cell: ``lbdu run`` with the cell's modes, protocol and seed.

    ``ctx``: ``sequences`` {name: {"path", "dataset"}}, ``models`` {dataset or '*': dir},
    optional ``duration_s``, ``options`` (the estimator options that differ from the
    defaults, a nested dict: :func:`lbdu_gtsam.options.overrides`), ``vision`` (default simulate),
    ``camera_path`` (default ground-truth).
    Returns the runner's metrics plus ``dataset``, the NEES means, ``recovery_rpe_m``
    (outage cells) and ``timing`` (wall-clock: differs between runs, unlike the rest).
    """
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.options import EstimatorOptions, from_mapping
    from lbdu_gtsam.runner import RunConfig, run

    info = ctx["sequences"][cell.sequence]
    seq = load_sequence(info["path"])
    outage = _outage(cell)
    proto = cell.protocol_dict
    cfg = RunConfig(data=Path(info["path"]), estimator=cell.estimator,
                    model=_model_for(ctx, seq.dataset, cell), bias=cell.bias, noise=cell.noise,
                    vision=ctx.get("vision", "simulate"),
                    outage=f"{outage[0]:g}:{outage[1]:g}" if outage else None,
                    distortion=proto.get("distortion"), seed=cell.seed, init="gt",
                    duration_s=ctx.get("duration_s"),
                    options=from_mapping(EstimatorOptions, ctx.get("options")),
                    integration=ctx.get("integration"),
                    camera_path=ctx.get("camera_path", CameraPath.GROUND_TRUTH))
    result, metrics = run(cfg, cell_dir, seq)
    if metrics.get("diverged"):
        return diverged_cell(metrics, seq.dataset)
    if "ape_m" not in metrics:
        raise ValueError(f"no metrics for {cell.key}: {metrics.get('note')}")
    series = cell_series(seq, result.t_ns, result.p_WB, result.q_WB_wxyz, result.b,
                         result.cov_diag, outage)
    _save_series(cell_dir, series)
    out = {k: v for k, v in metrics.items() if not k.startswith("align_")}
    out.update(summary(series), dataset=seq.dataset)
    if outage is not None:
        out["recovery_rpe_m"] = recovery_rpe(series, outage)
    timing = json.loads((cell_dir / "timing.json").read_text())
    out["timing"] = {k: timing.get(k) for k in ("realtime_factor", "estimator_s", "span_s")}
    return out


def diverged_cell(metrics: dict, dataset: str) -> dict:
    """A diverged run's cell (:mod:`lbdu_gtsam.health`): every error metric NaN, so the
    tables count it as a diverged repeat ``(k/n finite)`` and never average its
    plausible-looking APE in; what was measured stays under ``as_measured``."""
    out = {k: v for k, v in metrics.items() if not k.startswith("align_")}
    out["as_measured"] = {k: metrics.get(k) for k in ERROR_METRICS}
    out.update({k: math.nan for k in ERROR_METRICS}, dataset=dataset)
    return out


def run_openloop_cell(cell: Cell, cell_dir: Path, ctx: dict) -> dict:
    """An open-loop cell (``lbdu integrate``): mode ``cell.bias`` (raw, raw-static, linear,
    learned), gyro and (where the ground truth has velocities) strapdown integration from
    the ground-truth start; the position entries are None without strapdown."""
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import load_model, resolve_integration
    from lbdu_gtsam.training.openloop import integrate_mode

    info = ctx["sequences"][cell.sequence]
    seq = load_sequence(info["path"])
    models = ctx.get("models", {})
    own = models.get(seq.dataset, models.get("*"))
    path = own if cell.bias in ("linear", "learned") else None
    model = load_model(path) if path else None
    # Strapdown needs the GT velocity at the start (TUM-VI's mocap has none): gyro only
    # there. Every mode integrates by the dataset's model's scheme, the raw ones too.
    res, _ = integrate_mode(seq, cell.bias, model, full=seq.gt.v_WB is not None,
                            integration=resolve_integration(ctx.get("integration"), own))
    _save_series(cell_dir, {k: res[k] for k in ("t_s", "aoe_deg", "pos_err_m") if k in res})
    keys = ("aoe_mean_deg", "aoe_max_deg", "aoe_rms_deg", "pos_mean_m", "pos_max_m",
            "vel_mean_mps")
    return {**{k: res.get(k) for k in keys}, "dataset": seq.dataset,
            "duration_s": float(res["t_s"][-1])}


def run_motion_cell(cell: Cell, cell_dir: Path, ctx: dict) -> dict:
    """A motion-dependence cell (:mod:`lbdu_gtsam.eval.motion`): the learned model of the
    sequence's dataset along the sequence; rank correlations of its bias rate and
    log-densities with the motion features, and the learned bias change at 1 s windows
    (``series.npz``: ``t_s``, ``db``) for the pairwise comparison between sequences."""
    from lbdu_gtsam.eval import motion
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import load_model

    info = ctx["sequences"][cell.sequence]
    seq = load_sequence(info["path"])
    models = ctx.get("models", {})
    path = models.get(seq.dataset, models.get("*"))
    if path is None:
        raise DataError("--model", f"the motion experiment needs a model for {seq.dataset}")
    out = motion.learned_outputs(load_model(path), seq)
    t = seq.imu.t_ns
    stats = motion.rank_correlations(out.outputs(), motion.motion_features(seq), t)
    db = motion.window_means(out.b - out.b[0], t)
    _save_series(cell_dir, {"t_s": motion.WINDOW_S * np.arange(len(db)), "db": db})
    return {**stats, "dataset": seq.dataset, "duration_s": float(seconds(t, int(t[0]))[-1]),
            "bias_rate_gyro_mean": float(np.linalg.norm(out.db_dt[:, :3], axis=1).mean()),
            "bias_rate_accel_mean": float(np.linalg.norm(out.db_dt[:, 3:], axis=1).mean())}
