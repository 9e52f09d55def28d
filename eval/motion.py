"""Does a learned model follow the motion? Measured, not assumed.

Two questions about a trained :class:`~lbdu_gtsam.models.ImuModel` on real sequences:

- **Bias dynamics or a common drift.** The learned bias change ``db(t) = b(t) - b(0)``
  of the ODE rolled from the estimators' ``b0`` is compared between sequences:
  :func:`pairwise_bias_change` gives, for two sequences over their common time, the
  rms of ``db_i(t) - db_j(t)`` against the rms of ``db``. A ratio near 0 is one drift
  learned for every sequence; near 1.4 (independent changes) is sequence-specific.
- **Rates and densities against motion features** (:func:`motion_features`, from the
  IMU and the ground-truth attitude at the IMU stamps): ``|w|`` (rad/s), ``|a - g|``
  the world-frame linear acceleration ``|R_WB f + g_W|`` (m/s^2), jerk ``|df/dt|``
  (m/s^3) and vibration, the accelerometer's high-passed magnitude ``|f - smooth(f)|``
  (m/s^2). Each model output (``|db_g/dt|``, ``|db_a/dt|``, and the mean gyro and
  accel log-density) and each feature are averaged over :data:`WINDOW_S` windows
  (white sensor noise would otherwise dominate and each sample is far from
  independent), then Spearman's rank correlation is taken (:func:`rank_correlations`).
  The spread of a log-density is its std over those windows, in natural-log units
  (0.1: the density moves by about 10 % over the sequence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter
from scipy.stats import spearmanr

from lbdu_gtsam.types import GRAVITY_MPS2, Sequence, median_rate_hz, seconds

WINDOW_S = 1.0
JERK_WINDOW_S = 0.05     # Savitzky-Golay derivative window (smooths sensor noise)
VIBRATION_WINDOW_S = 0.5  # what is slower than this is motion, faster is vibration
FEATURES = ("omega_radps", "lin_acc_mps2", "jerk_mps3", "vibration_mps2")
OUTPUTS = ("bias_rate_gyro", "bias_rate_accel", "log_psd_gyro", "log_psd_accel")


def _savgol(x: np.ndarray, t_ns: np.ndarray, window_s: float, deriv: int) -> np.ndarray:
    dt = 1.0 / median_rate_hz(t_ns)
    win = max(5, 2 * int(round(0.5 * window_s / dt)) + 1)
    return savgol_filter(x, win, 3, deriv=deriv, delta=dt, axis=0, mode="interp")


def motion_features(seq: Sequence) -> dict[str, np.ndarray]:
    """The four features (N,) at the IMU stamps; NaN where the ground truth does not cover."""
    from lbdu_gtsam.training.data import gt_at_imu

    R_WB = gt_at_imu(seq)[0]
    t, w, f = seq.imu.t_ns, seq.imu.gyro_radps, seq.imu.accel_mps2
    a_W = np.einsum("nij,nj->ni", R_WB, f) + np.array([0.0, 0.0, -GRAVITY_MPS2])
    return {"omega_radps": np.linalg.norm(w, axis=1),
            "lin_acc_mps2": np.linalg.norm(a_W, axis=1),
            "jerk_mps3": np.linalg.norm(_savgol(f, t, JERK_WINDOW_S, 1), axis=1),
            "vibration_mps2": np.linalg.norm(f - _savgol(f, t, VIBRATION_WINDOW_S, 0), axis=1)}


@dataclass
class LearnedOutputs:
    """The model along one sequence: bias ``b`` (N,6) rolled from ``b0``, its rate
    ``db_dt`` (N,6) and the log-densities ``log_psd`` (N,6) of the uncertainty net."""

    b: np.ndarray
    db_dt: np.ndarray
    log_psd: np.ndarray

    def outputs(self) -> dict[str, np.ndarray]:
        return {"bias_rate_gyro": np.linalg.norm(self.db_dt[:, :3], axis=1),
                "bias_rate_accel": np.linalg.norm(self.db_dt[:, 3:], axis=1),
                "log_psd_gyro": self.log_psd[:, :3].mean(1),
                "log_psd_accel": self.log_psd[:, 3:].mean(1)}


def learned_outputs(model, seq: Sequence) -> LearnedOutputs:
    """Roll the bias ODE from the estimators' ``b0`` as ``lbdu integrate`` does (on the
    model's fixed calibration of the samples), and evaluate its rate and the noise net
    at every sample."""
    from lbdu_gtsam.imu_model import (LearnedBiasDynamics, calibrated_imu, learned_noise_psd,
                                      ode_measurements)
    from lbdu_gtsam.training.data import initial_bias

    imu = calibrated_imu(model, seq.imu)
    dyn = LearnedBiasDynamics(model, imu)
    b = dyn.trajectory(initial_bias(ode_measurements(model, imu), seq.dataset))
    db_dt = np.stack([dyn.rate(k, b[k], jac=False)[0] for k in range(len(b))])
    return LearnedOutputs(b, db_dt, np.log(learned_noise_psd(model, imu)))


def window_means(x: np.ndarray, t_ns: np.ndarray, window_s: float = WINDOW_S) -> np.ndarray:
    """Means of ``x`` (N,...) over consecutive ``window_s`` windows (NaN-aware)."""
    idx = (seconds(t_ns, int(t_ns[0])) // window_s).astype(int)
    n = int(idx[-1]) + 1
    out = np.full((n,) + x.shape[1:], np.nan)
    for i in range(n):
        sel = x[idx == i]
        ok = np.isfinite(sel).all(axis=tuple(range(1, sel.ndim))) if sel.ndim > 1 else \
            np.isfinite(sel)
        if ok.any():
            out[i] = sel[ok].mean(0)
    return out


def rank_correlations(outputs: dict[str, np.ndarray], features: dict[str, np.ndarray],
                      t_ns: np.ndarray, window_s: float = WINDOW_S) -> dict[str, float]:
    """``{"rho_OUTPUT_FEATURE": Spearman rho}`` over the windows where both are finite,
    and ``{"spread_OUTPUT": std over windows}`` of each log-density."""
    win_o = {k: window_means(v, t_ns, window_s) for k, v in outputs.items()}
    win_f = {k: window_means(v, t_ns, window_s) for k, v in features.items()}
    res: dict[str, float] = {}
    for o, xo in win_o.items():
        for f, xf in win_f.items():
            ok = np.isfinite(xo) & np.isfinite(xf)
            rho = spearmanr(xo[ok], xf[ok])[0] if ok.sum() > 2 else np.nan
            res[f"rho_{o}_{f}"] = float(rho)
        if o.startswith("log_psd"):
            res[f"spread_{o}"] = float(np.nanstd(xo))
    return res


def pairwise_bias_change(db: dict[str, tuple[np.ndarray, np.ndarray]], block: slice
                         ) -> dict[tuple[str, str], float]:
    """For each pair of sequences, ``rms_t |db_i - db_j| / rms_t |db|`` (both pooled)
    over their common time. ``db``: ``{name: (t_s (M,) since b0, db (M,6))}`` on a
    common grid spacing; ``block``: the gyro (``slice(0, 3)``) or accel half."""
    names = sorted(db)
    out = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            m = min(len(db[a][0]), len(db[b][0]))
            da, dbb = db[a][1][:m, block], db[b][1][:m, block]
            scale = np.sqrt(0.5 * (np.mean(np.sum(da ** 2, 1)) + np.mean(np.sum(dbb ** 2, 1))))
            diff = np.sqrt(np.mean(np.sum((da - dbb) ** 2, 1)))
            out[(a, b)] = float(diff / scale) if scale > 0 else float("nan")
    return out
