"""``run_msckf``: the error-state MSCKF of the paper's Sec. IV-D over one sequence.

Propagation runs at every IMU sample with the bias mean from ``model.step`` (a
learned Euler step, or constant for the random walk) and the per-sample noise
densities of ``model.noise_psd``; a camera stamp inside a sample interval splits
it, so clones sit exactly at the camera times. Each frame: clone the pose, update
with the tracks that ended and with those seen by the oldest clone when the
window is full, then marginalize that clone.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, fields

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimationProblem, EstimatorResult
from lbdu_gtsam.msckf import update as upd
from lbdu_gtsam.msckf.propagation import NB, integrate_nav, process_noise, transition
from lbdu_gtsam.msckf.state import CLONE_DIM, MsckfState
from lbdu_gtsam.vision.motion import at_rest


@dataclass(frozen=True)
class MsckfOptions:
    """Filter settings, read from ``problem.options`` by field name.

    ``window`` clones (the paper's W=10); ``sigma_px`` feature noise in px (isotropic
    in the image, mapped through the undistortion per observation); ``min_track_obs``
    observations needed to use a track; ``max_update_features`` caps the features of
    one update, longest tracks first (as OpenVINS' ``max_msckf_in_update``);
    ``init_sigma`` initial std of ``[theta rad, v m/s, p m, b_g rad/s, b_a m/s^2]``; ``imu_gap_factor``: an IMU interval longer than this times the
    median is reported as a gap (it is still integrated). Zero-velocity update:
    when the median displacement of the features over ``zupt_frames`` frames is
    below ``max(zupt_disparity_px, 2 sigma_px)`` (over at least ``zupt_min_tracks``
    tracks: :func:`lbdu_gtsam.vision.motion.at_rest`, shared with the smoother),
    the camera is taken to be at rest and ``v = 0`` is applied with std ``zupt_sigma_mps``; at
    rest the features have no parallax, so without it the filter would drift on
    the IMU alone (EuRoC starts with seconds standing still). ``store_cov`` keeps the
    full 15x15 IMU covariance per output in ``diagnostics['P_imu']`` (for NEES).
    """

    window: int = 10
    sigma_px: float = 1.0
    min_track_obs: int = 3
    max_update_features: int = 60
    chi2_gate: bool = True
    init_sigma: tuple[float, float, float, float, float] = (0.01, 0.05, 0.01, 0.01, 0.1)
    imu_gap_factor: float = 2.5
    zupt_disparity_px: float = 0.5
    zupt_min_tracks: int = 10
    zupt_frames: int = 5
    zupt_sigma_mps: float = 0.01
    store_cov: bool = False

    @classmethod
    def from_dict(cls, options: dict) -> "MsckfOptions":
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in options.items() if k in names}
        if "init_sigma" in kw:
            kw["init_sigma"] = tuple(float(s) for s in kw["init_sigma"])
        return cls(**kw)


class _Timer:
    def __init__(self) -> None:
        self.s: dict[str, float] = {"propagation": 0.0, "bias_model": 0.0, "update": 0.0}

    def add(self, name: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.s[name] += t1 - t0
        return t1


class _Propagator:
    """Carries the state from its current stamp to a later one, sample by sample."""

    def __init__(self, problem: EstimationProblem, state: MsckfState, timer: _Timer) -> None:
        self.model = problem.model
        imu = self.model.imu
        self.t = np.asarray(imu.t_ns, dtype=np.int64)
        self.gyro = np.asarray(imu.gyro_radps, dtype=float)
        self.acc = np.asarray(imu.accel_mps2, dtype=float)
        self.psd = np.asarray(self.model.noise_psd, dtype=float)
        self.walk = np.asarray(self.model.bias_walk_psd, dtype=float)
        # ``model.step(k, b)`` is ``model.bias.step(k, b, dt_s[k])``; dt_s is computed
        # once here because the property rebuilds the whole array on each access.
        self.dt = self.model.dt_s
        self.state = state
        self.timer = timer
        self.now = int(problem.x0.t_ns)
        if not (self.t[0] <= self.now < self.t[-1]):
            raise DataError("initial state", f"start stamp {self.now} ns is outside the IMU span "
                            f"[{self.t[0]}, {self.t[-1]}]")
        self.k = int(np.searchsorted(self.t, self.now, side="right") - 1)
        self._cached: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def end_ns(self) -> int:
        return int(self.t[-1])

    def _bias_step(self, k: int, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``model.step`` for interval k from the current mean, recomputed after a correction."""
        c = self._cached
        if c is None or c[0] != k or not np.array_equal(c[1], b):
            t0 = time.perf_counter()
            b_next, F = self.model.bias.step(k, b, float(self.dt[k]))
            self.timer.add("bias_model", t0)
            c = (k, b.copy(), np.asarray(b_next, dtype=float), np.asarray(F, dtype=float))
            self._cached = c
        return c[2], c[3]

    def to(self, t_ns: int) -> None:
        st = self.state
        ks, hs, bs, Fs = [], [], [], []
        b = st.b
        while self.now < t_ns:
            k = self.k
            b_next, F = self._bias_step(k, b)
            end = min(int(self.t[k + 1]), t_ns)
            ks.append(k)
            hs.append((end - self.now) * 1e-9)
            bs.append(b)
            Fs.append(F)
            self.now = end
            if end == self.t[k + 1]:
                self.k += 1
                b = b_next
        if not ks:
            return
        t0 = time.perf_counter()
        ks_a = np.asarray(ks)
        h = np.asarray(hs)
        bs_a = np.asarray(bs)
        w = self.gyro[ks_a] - bs_a[:, :3]
        a = self.acc[ks_a] - bs_a[:, 3:]
        R, v, p = integrate_nav(st.R_WB, st.v_WB, st.p_WB, w, a, h)
        Phi = transition(R[:-1], w, a, np.asarray(Fs), h)
        Qd = process_noise(R[:-1], self.psd[ks_a], self.walk, h)
        st.propagate_cov(Phi, Qd)
        st.R_WB, st.v_WB, st.p_WB, st.b = R[-1], v[-1], p[-1], np.asarray(b, dtype=float)
        self.timer.add("propagation", t0)


def _check_imu(t_ns: np.ndarray, gyro: np.ndarray, acc: np.ndarray, gap_factor: float) -> int:
    """Reject non-increasing stamps and non-finite samples; return the number of gaps."""
    dt = np.diff(t_ns)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise DataError("IMU samples", f"timestamps must increase: sample {i + 1} "
                        f"({t_ns[i + 1]} ns) is not after sample {i} ({t_ns[i]} ns)")
    bad = ~np.all(np.isfinite(gyro), 1) | ~np.all(np.isfinite(acc), 1)
    if np.any(bad):
        raise DataError("IMU samples", f"{int(bad.sum())} samples with NaN/inf values, "
                        f"first at index {int(np.argmax(bad))}")
    gaps = np.nonzero(dt > gap_factor * np.median(dt))[0]
    if len(gaps):
        worst = float(dt[gaps].max()) * 1e-9
        warnings.warn(f"IMU stream has {len(gaps)} gap(s) (longest {worst:.3f} s, first at "
                      f"{t_ns[gaps[0]]} ns): integrating across them with the held sample",
                      stacklevel=3)
    return len(gaps)


def _frames(problem: EstimationProblem, start_ns: int, end_ns: int) -> list[tuple[int, int]]:
    """``(frame index or -1, t_ns)`` to process, in strictly increasing time.

    Every camera stamp of the sequence gets an estimate; the track frames bring
    features (-1: a stamp without any, e.g. in an outage, or IMU-only runs).
    Track frames duplicated or out of order are skipped with a warning.
    """
    frames: dict[int, int] = {}
    if problem.tracks is not None:
        last, skipped = None, 0
        for i, ti in enumerate(np.asarray(problem.tracks.frame_t_ns, dtype=np.int64).tolist()):
            if last is not None and ti <= last:
                skipped += 1
                continue
            frames[ti] = i
            last = ti
        if skipped:
            warnings.warn(f"{skipped} camera frame(s) duplicated or out of order: skipped",
                          stacklevel=3)
    if problem.seq.cam_t_ns is not None:
        for ti in np.asarray(problem.seq.cam_t_ns, dtype=np.int64).tolist():
            frames.setdefault(ti, -1)
    return [(frames[t], t) for t in sorted(frames) if start_ns <= t <= end_ns]


def run_msckf(problem: EstimationProblem) -> EstimatorResult:
    """Run the MSCKF over ``problem``; estimates at each processed camera stamp."""
    opts = MsckfOptions.from_dict(problem.options)
    seq, x0 = problem.seq, problem.x0
    calib = seq.calib
    T_BC = np.asarray(problem.options.get("T_BC", calib.T_BC if calib is not None else np.eye(4)))
    if problem.tracks is not None and calib is None and "fx" not in problem.options:
        raise DataError(seq.path, "feature tracks given but no camera calibration (fx, T_BC)")
    fx = float(problem.options.get("fx", calib.intrinsics[0] if calib is not None else 1.0))
    if not opts.sigma_px > 0:
        raise DataError("options", f"expected sigma_px > 0, got {opts.sigma_px!r}",
                        field="sigma_px")
    # An ``fx`` option (tests, calibration-free tracks) means a distortion-free pinhole.
    whitener = _whitener(calib if "fx" not in problem.options else None, fx, opts.sigma_px)

    imu = problem.model.imu
    n_gaps = _check_imu(np.asarray(imu.t_ns, dtype=np.int64), imu.gyro_radps, imu.accel_mps2,
                        opts.imu_gap_factor)
    P0 = np.diag(np.repeat(np.square(opts.init_sigma), 3))
    state = MsckfState(np.asarray(x0.R_WB, float), np.asarray(x0.v_WB, float),
                       np.asarray(x0.p_WB, float), np.asarray(x0.b, float), P0)
    timer = _Timer()
    prop = _Propagator(problem, state, timer)

    tracks = problem.tracks
    offsets = tracks.frame_slices() if tracks is not None else None
    obs: dict[int, list[tuple]] = {}   # track id -> [(clone id, x, y, W row-major 2x2)]
    diag = {"imu_gaps": n_gaps, "nan_observations": 0, "duplicate_observations": 0,
            "features_used": 0, "features_gated": 0, "features_untriangulated": 0,
            "features_capped": 0,
            "updates_failed": 0, "zero_velocity_updates": 0, "frames": 0}
    out_t, out_R, out_p, out_v, out_b, out_cov, out_P = [], [], [], [], [], [], []
    t_start = time.perf_counter()

    # ``end_ns`` (shared runner option): stop there, e.g. for ``lbdu run --duration``.
    end_ns = min(prop.end_ns, int(problem.options.get("end_ns", prop.end_ns)))
    for fi, t_c in _frames(problem, prop.now, end_ns):
        prop.to(t_c)
        clone = state.augment(t_c)
        if fi >= 0:
            t0 = time.perf_counter()
            _add_observations(tracks, offsets, fi, clone.id, whitener, obs, diag)
            if opts.zupt_disparity_px > 0 and _at_rest(obs, clone.id, fx, opts):
                _zero_velocity_update(state, opts.zupt_sigma_mps ** 2, diag)
            selected = _select_tracks(state, obs, clone.id, opts, diag)
            if selected:
                _update(state, selected, T_BC, opts, diag)
            timer.add("update", t0)
        if len(state.clones) > opts.window:
            oldest = state.clones[0].id
            for tid in list(obs):
                o = obs[tid]   # in clone order: only the first can be the oldest
                if o[0][0] == oldest:
                    del o[0]
                    if not o:
                        del obs[tid]
            state.marginalize(0)
        diag["frames"] += 1
        out_t.append(t_c)
        out_R.append(state.R_WB.copy())
        out_p.append(state.p_WB.copy())
        out_v.append(state.v_WB.copy())
        out_b.append(state.b.copy())
        out_cov.append(np.diag(state.P)[:NB].copy())
        if opts.store_cov:
            out_P.append(state.P[:NB, :NB].copy())

    total = time.perf_counter() - t_start
    timing = dict(timer.s, total=total)
    if not out_t:
        warnings.warn("no camera stamp inside the IMU span: empty trajectory", stacklevel=2)
    R = np.asarray(out_R).reshape(-1, 3, 3)
    if opts.store_cov:
        diag["P_imu"] = np.asarray(out_P).reshape(-1, NB, NB)
    return EstimatorResult(
        t_ns=np.asarray(out_t, dtype=np.int64), p_WB=np.asarray(out_p).reshape(-1, 3),
        q_WB_wxyz=so3.quat_from_matrix(R) if len(R) else np.zeros((0, 4)),
        v_WB=np.asarray(out_v).reshape(-1, 3), b=np.asarray(out_b).reshape(-1, 6),
        cov_diag=np.asarray(out_cov).reshape(-1, NB), timing_s=timing, diagnostics=diag)


def _whitener(calib, fx: float, sigma_px: float):
    """Per-observation 2x2 whitener of normalized-coordinate residuals:
    ``D / sigma_px``, ``D = d uv / d xy`` of the camera model (``fx I`` without one)."""
    if calib is None:
        return lambda xy: np.broadcast_to(fx / sigma_px * np.eye(2), (len(xy), 2, 2))
    from lbdu_gtsam.vision.camera import distort_jacobian
    return lambda xy: distort_jacobian(calib, xy) / sigma_px


def _add_observations(tracks, offsets, fi: int, clone_id: int, whitener,
                      obs: dict[int, list[tuple]], diag: dict) -> None:
    s, e = int(offsets[fi]), int(offsets[fi + 1])
    ids = np.asarray(tracks.obs_track[s:e])
    xy = np.asarray(tracks.xy_norm[s:e], dtype=float)
    finite = np.all(np.isfinite(xy), axis=1)
    if not np.all(finite):
        n = int((~finite).sum())
        diag["nan_observations"] += n
        warnings.warn(f"frame {fi}: {n} feature observation(s) with NaN/inf coordinates "
                      "dropped", stacklevel=3)
    ids, xy = ids[finite], xy[finite]
    W = whitener(xy).reshape(-1, 4)
    seen = set()
    for tid, row in zip(ids.tolist(), np.c_[xy, W].tolist()):
        if tid in seen:
            diag["duplicate_observations"] += 1
            continue
        seen.add(tid)
        obs.setdefault(tid, []).append((clone_id, *row))


def _at_rest(obs: dict, clone_id: int, fx: float, opts: MsckfOptions) -> bool:
    """:func:`~lbdu_gtsam.vision.motion.at_rest` on the tracks seen now and
    ``zupt_frames`` frames ago (since their last update)."""
    past = clone_id - opts.zupt_frames
    then, now = [], []
    for o in obs.values():
        if o[-1][0] != clone_id or o[0][0] > past:
            continue
        x = next(x for x in o if x[0] >= past)
        if x[0] == past:
            then.append(x[1:3])
            now.append(o[-1][1:3])
    return at_rest(np.reshape(then, (-1, 2)), np.reshape(now, (-1, 2)), fx,
                   sigma_px=opts.sigma_px, min_disparity_px=opts.zupt_disparity_px,
                   min_tracks=opts.zupt_min_tracks)


def _zero_velocity_update(state: MsckfState, var: float, diag: dict) -> None:
    state.sync()
    H = np.zeros((3, state.dim))
    H[:, 3:6] = np.eye(3)
    dx, state.P = upd.ekf_update(state.P, H, -state.v_WB, var)
    state.boxplus(dx)
    diag["zero_velocity_updates"] += 1


def _select_tracks(state: MsckfState, obs: dict, clone_id: int, opts: MsckfOptions,
                   diag: dict) -> list[list[tuple]]:
    """Tracks to use now: those that ended (not seen in this frame) and, when the
    window is over-full, those seen by the oldest clone; at most
    ``max_update_features``, the longest. They leave ``obs``."""
    window_full = len(state.clones) > opts.window
    oldest = state.clones[0].id
    selected = []
    for tid in list(obs):
        o = obs[tid]
        lost = o[-1][0] != clone_id
        if lost or (window_full and o[0][0] == oldest):
            if len(o) >= opts.min_track_obs:
                selected.append(o)
                del obs[tid]
            elif lost:
                del obs[tid]
    if len(selected) > opts.max_update_features:
        selected.sort(key=len, reverse=True)
        diag["features_capped"] += len(selected) - opts.max_update_features
        del selected[opts.max_update_features:]
    return selected


def _update(state: MsckfState, selected: list, T_BC: np.ndarray, opts: MsckfOptions,
            diag: dict) -> None:
    """One EKF update from all ``selected`` tracks, in one padded batch."""
    state.sync()
    first = state.clones[0].id
    R_all = np.asarray([c.R_WB for c in state.clones])
    p_all = np.asarray([c.p_WB for c in state.clones])
    F, m = len(selected), max(len(o) for o in selected)
    n_obs = np.array([len(o) for o in selected])
    valid = np.arange(m) < n_obs[:, None]
    a = np.zeros((F, m, 7))
    a[valid] = np.concatenate(selected)
    # Padded slots: the first view's clone and pose, zero whitener (no weight).
    a[..., 0] = np.where(valid, a[..., 0], a[:, :1, 0])
    idx = a[..., 0].astype(int) - first
    xy, W = a[..., 1:3], a[..., 3:].reshape(F, m, 2, 2)
    R_WB, p_WB = R_all[idx], p_all[idx]
    p_W, ok = upd.triangulate(*upd.camera_poses(R_WB, p_WB, T_BC), xy, valid)
    r, H_x, H_f, ok_j = upd.feature_jacobians(R_WB, p_WB, T_BC, p_W, xy, valid)
    ok &= ok_j
    diag["features_untriangulated"] += int((~ok).sum())
    if not np.any(ok):
        return
    r, H_x, H_f = upd.whiten(W[ok], r[ok], H_x[ok], H_f[ok])
    r_o, H_o = upd.nullspace_project(r, H_x, H_f)
    # Each feature's rows over all clone columns (the IMU columns are zero); padded
    # views (zero columns) go to a scratch block so they overwrite nothing.
    n_cl = len(state.clones)
    idx = np.where(valid[ok], idx[ok], n_cl)
    cols = (CLONE_DIM * idx[:, :, None] + np.arange(CLONE_DIM)).reshape(len(r_o), -1)
    Fo, k = r_o.shape
    H = np.zeros((Fo, k, CLONE_DIM * (n_cl + 1)))
    H[np.arange(Fo)[:, None, None], np.arange(k)[None, :, None], cols[:, None, :]] = H_o
    H = H[..., :CLONE_DIM * n_cl]
    dof = 2 * n_obs[ok] - 3
    if opts.chi2_gate:
        passed = upd.chi2_statistic(r_o, H, state.P[NB:, NB:]) <= upd.chi2_95(dof)
        diag["features_gated"] += int((~passed).sum())
        r_o, H, dof = r_o[passed], H[passed], dof[passed]
        if not len(r_o):
            return
    diag["features_used"] += len(r_o)
    # Drop the padding's zero rows; compress once, update once.
    keep = np.arange(k) < dof[:, None]
    r, H_c = upd.compress(r_o[keep], H[keep])
    H = np.zeros((len(r), state.dim))
    H[:, NB:] = H_c
    try:
        dx, P = upd.ekf_update(state.P, H, r)
    except np.linalg.LinAlgError:
        diag["updates_failed"] += 1
        warnings.warn("visual update skipped: innovation covariance not positive definite",
                      stacklevel=3)
        return
    state.P = P
    state.boxplus(dx)
