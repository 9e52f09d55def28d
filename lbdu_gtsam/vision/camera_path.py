"""The path the semi-synthetic camera follows: the ground truth as recorded, or with
the reference's own jitter taken out (``--camera-path smoothed``).

Motion capture's attitude jitters and, near its dropouts, glitches. Its 0.1 s increments
against the gyro's (:func:`reference_jitter`, printed by ``lbdu info``): TUM-VI room2
0.19 deg median, p99 2.0 deg, and off by more than 1 deg in 26 % of the windows within
0.5 s of a dropout (1.2 % beyond 2 s); room4 / room6 0.14 / 0.15 deg; EuRoC V1_03's Vicon
0.013 deg, p99 0.034 deg. A synthetic camera that follows the recorded path sees every
feature of a frame move with that jitter at once: a frame-common error that no camera on
the real rig makes, that the estimators take for motion, and that the real IMU
contradicts. ``smoothed`` keeps the reference's attitude above a time scale
(``attitude_window_s``) and takes the gyro's increments below it, and fits the position
locally (TUM-VI's jitters by 0.2-0.4 mm rms, EuRoC MH_04's laser tracker by about 1 mm);
the dataset's ground truth stays the reference every metric is scored against.

Per contiguous stretch of the ground truth (split where it has gaps,
:meth:`~lbdu_gtsam.types.GroundTruth.gaps`), with ``R_g(t)`` the gyro integrated over the
stretch (midpoint rule) after removing its median bias against the reference (over
``bias_window_s`` windows),

    C(t) = R_gt(t) R_g(t)^T                (world frame: what the gyro misses; slow)
    R(t) = C_s(t) R_g(t),   C_s = C_0 Exp(SavGol_2(median(Log(C_0^T C))))

the median filter (``glitch_window_s``) takes out the glitches, the quadratic
Savitzky-Golay filter (``attitude_window_s``) the jitter. ``C`` changes as fast as the
world-frame integral of what the bias removal left (a drift), so the filters pass it. The
position is a cubic Savitzky-Golay fit over ``position_window_s``. What the smoothed path
carries from the IMU is its error below ``attitude_window_s`` (its white noise and, on a
fast turn, its scale error: 0.1 % of a 90 deg turn is 0.09 deg), small against the jitter
it replaces on TUM-VI. Stretches shorter than a window are kept as recorded.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import median_filter
from scipy.signal import savgol_filter

from lbdu_gtsam import so3
from lbdu_gtsam.types import GroundTruth, ImuSamples


@dataclass(frozen=True)
class ReferenceJitter:
    """How far the ground truth's attitude increments over ``window_s`` disagree with the
    gyro's (deg, the stretch's bias removed): median and 99th percentile; the share of
    windows off by more than 1 deg within 0.5 s of a gap and more than 2 s from one; and
    the position's RMS jitter about a local cubic fit (mm, per axis)."""

    window_s: float
    attitude_median_deg: float
    attitude_p99_deg: float
    over_1deg_near_gap: float | None
    over_1deg_far_from_gap: float | None
    position_rms_mm: tuple[float, float, float]


@dataclass(frozen=True)
class SmoothingOptions:
    """Time scales of :func:`smoothed_ground_truth`, s (module doc)."""

    attitude_window_s: float = 1.0
    glitch_window_s: float = 0.25
    position_window_s: float = 0.25
    bias_window_s: float = 0.2


def smoothed_ground_truth(gt: GroundTruth, imu: ImuSamples,
                          opts: SmoothingOptions = SmoothingOptions()) -> GroundTruth:
    """``gt`` with its attitude made consistent with the gyro and its position smoothed
    (module doc), at the same stamps; the other fields as they are."""
    R = gt.R_WB.copy()
    p = gt.p_WB.copy()
    rate_hz = 1e9 / np.median(np.diff(gt.t_ns))
    window = _samples(opts.attitude_window_s, rate_hz)
    for s in _stretches(gt, imu):
        t_ns = gt.t_ns[s]
        if len(t_ns) <= window:
            continue
        R_g = _bias_free_gyro_attitude(imu, t_ns, gt.R_WB[s], opts)
        R[s] = _smoothed_attitude(gt.R_WB[s], R_g, window, _samples(opts.glitch_window_s, rate_hz))
        p[s] = _position_fit(gt.p_WB[s], _samples(opts.position_window_s, rate_hz))
    return replace(gt, p_WB=p, q_WB_wxyz=so3.quat_from_matrix(R))


def reference_jitter(gt: GroundTruth, imu: ImuSamples, window_s: float = 0.1,
                     opts: SmoothingOptions = SmoothingOptions()) -> ReferenceJitter | None:
    """:class:`ReferenceJitter` of ``gt`` against ``imu``'s gyro (``lbdu info``); None when
    no stretch spans a window."""
    rate_hz = 1e9 / np.median(np.diff(gt.t_ns))
    n = max(1, int(round(window_s * rate_hz)))
    gap_ns = np.array([t for g in gt.gaps() for t in g], dtype=np.int64)
    err, dist, jit = [], [], []
    for s in _stretches(gt, imu):
        t_ns, R_gt = gt.t_ns[s], gt.R_WB[s]
        if len(t_ns) <= n:
            continue
        R_g = _bias_free_gyro_attitude(imu, t_ns, R_gt, opts)
        d = np.swapaxes(R_g[:-n], -1, -2) @ R_g[n:]
        d_gt = np.swapaxes(R_gt[:-n], -1, -2) @ R_gt[n:]
        err.append(np.degrees(np.linalg.norm(so3.log(np.swapaxes(d, -1, -2) @ d_gt), axis=1)))
        mid = (t_ns[:-n] + t_ns[n:]) // 2
        dist.append(np.abs(mid[:, None] - gap_ns[None]).min(1) * 1e-9 if len(gap_ns)
                    else np.full(len(mid), np.inf))
        w = _samples(opts.position_window_s, rate_hz)
        if len(t_ns) > w:
            jit.append(gt.p_WB[s] - _position_fit(gt.p_WB[s], w))
    if not err:
        return None
    e, d = np.concatenate(err), np.concatenate(dist)
    share = (lambda m: float(np.mean(e[m] > 1.0)) if m.any() else None)
    rms = np.sqrt(np.mean(np.concatenate(jit) ** 2, axis=0)) * 1e3 if jit else np.full(3, np.nan)
    return ReferenceJitter(window_s, float(np.median(e)), float(np.percentile(e, 99)),
                           share(d < 0.5), share(d > 2.0), tuple(float(x) for x in rms))


def _samples(window_s: float, rate_hz: float) -> int:
    """An odd window length in samples, at least 5."""
    return max(5, int(round(window_s * rate_hz)) | 1)


def _stretches(gt: GroundTruth, imu: ImuSamples) -> list[slice]:
    """Index ranges of ``gt`` between its gaps, each cut to the IMU's span (empty ones
    left out)."""
    cut = np.flatnonzero(np.diff(gt.t_ns) * 1e-9 > gt.max_interp_gap_s) + 1
    edges = np.r_[0, cut, len(gt)]
    lo = np.searchsorted(gt.t_ns, imu.t_ns[0])
    hi = np.searchsorted(gt.t_ns, imu.t_ns[-1], side="right")
    spans = [(max(int(a), lo), min(int(b), hi)) for a, b in zip(edges[:-1], edges[1:])]
    return [slice(a, b) for a, b in spans if b - a >= 2]


def _position_fit(p: np.ndarray, window: int) -> np.ndarray:
    """Positions (N,3) fitted by a cubic Savitzky-Golay filter over ``window`` samples."""
    return savgol_filter(p, window, 3, axis=0, mode="interp")


def _bias_free_gyro_attitude(imu: ImuSamples, t_ns: np.ndarray, R_gt: np.ndarray,
                             opts: SmoothingOptions) -> np.ndarray:
    """:func:`_gyro_attitude` over one stretch, less the gyro's bias against ``R_gt``."""
    return _gyro_attitude(imu, t_ns, _gyro_bias(imu, t_ns, R_gt, opts.bias_window_s))


def _gyro_attitude(imu: ImuSamples, t_ns: np.ndarray, b_g: np.ndarray) -> np.ndarray:
    """The gyro (less ``b_g``) integrated from ``t_ns[0]``, at ``t_ns`` (N,3,3); the identity
    at ``t_ns[0]``. Midpoint rule (the mean of a step's two samples; a zero-order hold would
    lag the path by half a sample); a query inside a step takes that step's rate up to it."""
    t = imu.t_ns
    k0 = max(int(np.searchsorted(t, t_ns[0], side="right")) - 1, 0)
    k1 = min(int(np.searchsorted(t, t_ns[-1], side="right")), len(t) - 1)
    g = imu.gyro_radps[k0:k1 + 1] - b_g
    w = 0.5 * (g[:-1] + g[1:])
    starts = np.r_[t_ns[0], t[k0 + 1:k1]].astype(np.int64)
    ends = np.r_[t[k0 + 1:k1], max(t[k1], t_ns[-1])].astype(np.int64)
    dR = so3.exp(w * ((ends - starts) * 1e-9)[:, None])
    R = np.empty((len(starts), 3, 3))
    R[0] = np.eye(3)
    for j in range(len(dR) - 1):
        R[j + 1] = R[j] @ dR[j]
    j = np.clip(np.searchsorted(starts, t_ns, side="right") - 1, 0, len(starts) - 1)
    return R[j] @ so3.exp(w[j] * ((t_ns - starts[j]) * 1e-9)[:, None])


def _gyro_bias(imu: ImuSamples, t_ns: np.ndarray, R_gt: np.ndarray, window_s: float) -> np.ndarray:
    """The gyro's bias (3,) rad/s against ``R_gt`` over one stretch: the median over
    ``window_s`` windows of (gyro increment - reference increment) / window, both in the
    body frame (first order: the bias step is small against the window's rotation)."""
    n = int(np.searchsorted(t_ns, t_ns[0] + int(window_s * 1e9)))
    if n < 1 or n >= len(t_ns):
        return np.zeros(3)
    R_g = _gyro_attitude(imu, t_ns, np.zeros(3))
    dt = (t_ns[n:] - t_ns[:-n]) * 1e-9
    inc_g = so3.log(np.swapaxes(R_g[:-n], -1, -2) @ R_g[n:])
    inc_gt = so3.log(np.swapaxes(R_gt[:-n], -1, -2) @ R_gt[n:])
    return np.median((inc_g - inc_gt) / dt[:, None], axis=0)


def _smoothed_attitude(R_gt: np.ndarray, R_g: np.ndarray, window: int,
                       glitch_window: int) -> np.ndarray:
    """``C_s R_g`` (module doc) over one stretch longer than ``window`` samples."""
    n = len(R_gt)
    C = R_gt @ np.swapaxes(R_g, -1, -2)
    C0 = C[n // 2]
    c = so3.log(C0.T[None] @ C)
    c = median_filter(c, size=(glitch_window, 1), mode="nearest")
    c = savgol_filter(c, window, 2, axis=0, mode="interp")
    return C0[None] @ so3.exp(c) @ R_g
