"""``run_msckf``: the error-state MSCKF of the paper's Sec. IV-D over one sequence.

Propagation runs at every IMU sample with the bias mean from ``model.step`` (a
learned Euler step, or constant for the random walk) and the per-sample noise
densities of ``model.noise_psd``, the samples made step inputs by ``model.integration``
(:mod:`lbdu_gtsam.integration`); a camera stamp inside a sample interval splits
it, so clones sit exactly at the camera times (both parts take the interval's inputs). Each frame: clone the pose, update
with the tracks that ended and with those seen by the oldest clone when the
window is full, then marginalize that clone.

Every feature that reaches the chi^2 gate (triangulated, not capped) is recorded
in ``result.innovations`` (:class:`~lbdu_gtsam.estimator.Innovations`): its
null-space-projected, whitened residual's ``r^T S^-1 r`` with ``S = H P H^T + I``
against the clone covariance before the update, ``dof = 2 n_obs - 3``, and whether
it passed the gate.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import (Divergence, DivergenceKind, EstimationProblem,
                                  EstimatorResult, Innovations)
from lbdu_gtsam.imu_gaps import ImuGap, bridge_psd
from lbdu_gtsam.integration import step_inputs, step_psd
from lbdu_gtsam.msckf import update as upd
from lbdu_gtsam.msckf.propagation import NB, V, gravity_W, integrate_nav, process_noise
from lbdu_gtsam.msckf.state import CLONE_DIM, MsckfState
from lbdu_gtsam.progress import progress
from lbdu_gtsam.types import seconds
from lbdu_gtsam.vision.motion import RestOptions, at_rest
from lbdu_gtsam.vision.rig import EstimatorCamera


@dataclass(frozen=True)
class MsckfOptions:
    """Filter settings (``problem.options.msckf``).

    ``window`` clones (the paper's W=10, 0.5 s at 20 Hz). 30 are more accurate and 3x
    slower: on the ablation protocol (3 s outage at 50 s, the shipped models, first
    seeds) they lowered the mean APE of every mode on EuRoC's four test sequences
    (Learned+Learned 0.137 -> 0.107 m, Raw+Tuned 0.156 -> 0.116) and on TUM-VI's three
    (0.189 -> 0.134, 0.285 -> 0.196); 0.5 s gives the features little parallax, and the
    yaw, which the filter cannot observe, drifted on TUM-VI room2 to 0.19 rad while it
    claimed 0.015. But the raw filter then runs at 7x real time on V1_01 with 150
    features per frame (``lbdu bench msckf``), below the 20x this filter is held to, so
    10 stays the default. ``min_track_obs``
    observations needed to use a track; ``max_update_features`` caps the features of
    one update, longest tracks first (as OpenVINS' ``max_msckf_in_update``);
    ``init_sigma`` initial std of ``[theta rad, v m/s, p m, b_g rad/s, b_a m/s^2]``
    (IMU gaps: ``problem.imu_gaps``, :mod:`lbdu_gtsam.imu_gaps`). Zero-velocity update:
    when the camera is at rest by ``problem.options.rest``
    (:class:`~lbdu_gtsam.vision.motion.RestOptions`, shared with the smoother), ``v = 0`` is applied with std
    ``rest.sigma_mps``; at rest the features have no parallax, so without it the
    filter would drift on the IMU alone (EuRoC starts with seconds standing still). ``store_cov`` keeps the
    full 15x15 IMU covariance per output in ``diagnostics['P_imu']`` (for NEES).
    The feature noise ``sigma_px`` is the camera's (``problem.options.camera``).
    ``fej``: first-estimate Jacobians (OpenVINS' FEJ, :mod:`lbdu_gtsam.msckf.state`). Off
    by default: on 60 s of EuRoC V1_03, V2_02 and MH_04 (3 seeds, simulated tracks) it
    halves the mean orientation NEES with datasheet noise (109 -> 56; position 159 -> 162),
    but with the densities x10 it raises the position NEES on all three (mean 6.7 -> 8.5).
    """

    window: int = 10
    min_track_obs: int = 3
    max_update_features: int = 60
    chi2_gate: bool = True
    init_sigma: tuple[float, float, float, float, float] = (0.01, 0.05, 0.01, 0.01, 0.1)
    store_cov: bool = False
    fej: bool = False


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
        self.gap_k: set[int] = set()

    def bridge(self, gaps: list[ImuGap]) -> None:
        """Go across ``gaps`` (:mod:`lbdu_gtsam.imu_gaps`): held sample and bias, the
        bridge's noise densities."""
        self.gap_k = {g.k for g in gaps}

    @property
    def end_ns(self) -> int:
        return int(self.t[-1])

    def _bias_step(self, k: int, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``model.step`` for interval k from the current mean, recomputed after a correction."""
        if k in self.gap_k:   # a bridged gap: the bias is held (no model step over it)
            return b, np.zeros((6, 6))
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
        ks, hs, bs, bs_next, Fs = [], [], [], [], []
        b = st.b
        while self.now < t_ns:
            k = self.k
            b_next, F = self._bias_step(k, b)
            end = min(int(self.t[k + 1]), t_ns)
            ks.append(k)
            hs.append((end - self.now) * 1e-9)
            bs.append(b)
            bs_next.append(b_next)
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
        b0, b1 = np.asarray(bs), np.asarray(bs_next)
        scheme = self.model.integration
        w0, a0 = self.gyro[ks_a] - b0[:, :3], self.acc[ks_a] - b0[:, 3:]
        w, a = step_inputs(w0, a0, self.gyro[ks_a + 1] - b1[:, :3],
                           self.acc[ks_a + 1] - b1[:, 3:], h, scheme)
        psd = step_psd(self.psd[ks_a], self.psd[ks_a + 1], scheme)
        if self.gap_k:   # a bridged gap holds its first sample (lbdu_gtsam.imu_gaps)
            gap = np.isin(ks_a, list(self.gap_k))
            w, a = np.where(gap[:, None], w0, w), np.where(gap[:, None], a0, a)
            psd[gap] = bridge_psd(self.psd[ks_a[gap]])
        dR = so3.exp(w * h[:, None])
        g_W = gravity_W(self.model.gravity_mps2)   # a folded gravity_magnitude, else 9.81
        R, v, p = integrate_nav(st.R_WB, st.v_WB, st.p_WB, w, a, h, dR, g_W)
        Phi = st.transition(R, v, p, w, a, np.asarray(Fs), h, dR, g_W)
        Qd = process_noise(R[:-1], psd, self.walk, h)
        st.propagate_cov(Phi, Qd)
        st.R_WB, st.v_WB, st.p_WB, st.b = R[-1], v[-1], p[-1], np.asarray(b, dtype=float)
        self.timer.add("propagation", t0)


def _check_imu(t_ns: np.ndarray, gyro: np.ndarray, acc: np.ndarray) -> None:
    """Reject non-increasing stamps and non-finite samples (gaps: ``problem.imu_gaps``)."""
    dt = np.diff(t_ns)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise DataError("IMU samples", f"timestamps must increase: sample {i + 1} "
                        f"({t_ns[i + 1]} ns) is not after sample {i} ({t_ns[i]} ns)")
    bad = ~np.all(np.isfinite(gyro), 1) | ~np.all(np.isfinite(acc), 1)
    if np.any(bad):
        raise DataError("IMU samples", f"{int(bad.sum())} samples with NaN/inf values, "
                        f"first at index {int(np.argmax(bad))}")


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


def _new_diagnostics() -> dict:
    return {"nan_observations": 0, "duplicate_observations": 0, "features_used": 0,
            "features_gated": 0, "features_untriangulated": 0, "features_capped": 0,
            "updates_failed": 0, "zero_velocity_updates": 0, "frames": 0}


class _Outputs:
    """The estimates at the processed camera stamps, as they are produced."""

    def __init__(self, store_cov: bool) -> None:
        self.t: list[int] = []
        self.R, self.p, self.v, self.b, self.cov, self.P = [], [], [], [], [], []
        self.store_cov = store_cov

    def add(self, t_c: int, state: MsckfState) -> None:
        self.t.append(t_c)
        self.R.append(state.R_WB.copy())
        self.p.append(state.p_WB.copy())
        self.v.append(state.v_WB.copy())
        self.b.append(state.b.copy())
        self.cov.append(np.diag(state.P)[:NB].copy())
        if self.store_cov:
            self.P.append(state.P[:NB, :NB].copy())

    def result(self, **kw) -> EstimatorResult:
        if not self.t:
            warnings.warn("no camera stamp inside the IMU span: empty trajectory", stacklevel=3)
        R = np.asarray(self.R).reshape(-1, 3, 3)
        if self.store_cov:
            kw["diagnostics"]["P_imu"] = np.asarray(self.P).reshape(-1, NB, NB)
        return EstimatorResult(
            t_ns=np.asarray(self.t, dtype=np.int64), p_WB=np.asarray(self.p).reshape(-1, 3),
            q_WB_wxyz=so3.quat_from_matrix(R) if len(R) else np.zeros((0, 4)),
            v_WB=np.asarray(self.v).reshape(-1, 3), b=np.asarray(self.b).reshape(-1, 6),
            cov_diag=np.asarray(self.cov).reshape(-1, NB), **kw)


def _non_finite(state: MsckfState, t_c: int, t0_ns: int, after: str) -> Divergence | None:
    """A :class:`Divergence` when the mean or covariance holds NaN/inf (the filter stops:
    nothing after it could be trusted, and the linear algebra would raise)."""
    if all(np.isfinite(x).all() for x in (state.R_WB, state.v_WB, state.p_WB, state.b,
                                          state.P, state.clone_p_WB)):
        return None
    return Divergence(DivergenceKind.NON_FINITE, float(seconds(t_c, t0_ns)),
                      f"the MSCKF state became non-finite after {after} (t_ns {t_c})")


class _Run:
    """One pass of the filter over the frames of a problem."""

    def __init__(self, problem: EstimationProblem) -> None:
        self.problem = problem
        self.opts = opts = problem.options.msckf
        self.rest = problem.options.rest
        self.cam = (problem.camera("the MSCKF's feature updates")
                    if problem.tracks is not None else None)
        imu = problem.model.imu
        _check_imu(np.asarray(imu.t_ns, dtype=np.int64), imu.gyro_radps, imu.accel_mps2)
        x0 = problem.x0
        P0 = np.diag(np.repeat(np.square(opts.init_sigma), 3))
        self.state = MsckfState(np.asarray(x0.R_WB, float), np.asarray(x0.v_WB, float),
                                np.asarray(x0.p_WB, float), np.asarray(x0.b, float), P0,
                                fej=opts.fej)
        self.timer = _Timer()
        t_start = time.perf_counter()
        self.prop = _Propagator(problem, self.state, self.timer)
        # ``problem.end_ns``: stop there, e.g. for ``lbdu run --duration``.
        end_ns = problem.stop_ns(self.prop.end_ns)
        self.gaps = problem.bridged_gaps(end_ns)
        self.prop.bridge(self.gaps)
        self.frames = _frames(problem, self.prop.now, end_ns)
        self.obs = (_Observations(problem.tracks, [fi for fi, _ in self.frames if fi >= 0],
                                  _whitener(self.cam), self.rest.frames)
                    if self.cam is not None else None)
        self.timer.add("update", t_start)
        self.tests: list[tuple] = []   # per update: (t_ns, track ids, chi2, dof, accepted)
        self.diag = _new_diagnostics()

    def frame(self, fi: int, t_c: int) -> Divergence | None:
        """Propagate to ``t_c``, clone, update with frame ``fi`` (-1: none), slide."""
        state, opts, t0_ns = self.state, self.opts, self.problem.seq.t0_ns
        self.prop.to(t_c)
        bad = _non_finite(state, t_c, t0_ns, "IMU propagation")
        if bad:
            return bad
        clone_id = state.augment(t_c)
        if fi >= 0:
            self._update(fi, clone_id)
            bad = _non_finite(state, t_c, t0_ns, "the visual update")
            if bad:
                return bad
        if state.n_clones > opts.window:
            if self.obs is not None:
                self.obs.drop_clone(state.clone_ids[0])
            state.marginalize(0)
        self.diag["frames"] += 1
        return None

    def _update(self, fi: int, clone_id: int) -> None:
        state, opts, obs, diag = self.state, self.opts, self.obs, self.diag
        t0 = time.perf_counter()
        obs.add(fi, clone_id, diag)
        if self.rest.enabled and obs.at_rest(clone_id, self.cam, self.rest):
            _zero_velocity_update(state, self.rest.sigma_mps ** 2, diag)
        tids, selected = obs.select(state, clone_id, opts, diag)
        test = (_update(state, tids, obs.gather(selected), self.cam.T_BC, opts, diag)
                if tids else None)
        if test is not None:
            self.tests.append(test)
        self.timer.add("update", t0)

    def run(self) -> EstimatorResult:
        t_start = time.perf_counter()
        out = _Outputs(self.opts.store_cov)
        stopped = None
        for fi, t_c in progress(self.frames, "msckf: frames", unit="frame"):
            stopped = self.frame(fi, t_c)
            if stopped is not None:
                break
            out.add(t_c, self.state)
        timing = dict(self.timer.s, total=time.perf_counter() - t_start)
        return out.result(timing_s=timing, diagnostics=self.diag,
                          innovations=_innovations(self.tests), bridged_gaps=self.gaps,
                          stopped=stopped)


def run_msckf(problem: EstimationProblem) -> EstimatorResult:
    """Run the MSCKF over ``problem``; estimates at each processed camera stamp (up to
    the first non-finite state, where it stops and says so in ``result.stopped``)."""
    return _Run(problem).run()


def _innovations(tests: list[tuple]) -> Innovations:
    n = [len(x[1]) for x in tests]
    cat = (lambda i, dtype: np.concatenate([x[i] for x in tests]).astype(dtype)
           if tests else np.zeros(0, dtype))
    return Innovations(np.repeat(np.asarray([x[0] for x in tests], dtype=np.int64), n),
                       cat(1, np.int64), cat(2, float), cat(3, np.int64), cat(4, bool))


def _whitener(cam: EstimatorCamera):
    """Per-observation 2x2 whitener of normalized-coordinate residuals:
    ``D / sigma_px``, ``D = d uv / d xy`` of the camera model (``fx I`` for a pinhole)."""
    calib, fx, sigma_px = cam.calib, cam.fx, cam.sigma_px
    if calib is None:
        return lambda xy: np.broadcast_to(fx / sigma_px * np.eye(2), (len(xy), 2, 2))
    from lbdu_gtsam.vision.camera import distort_jacobian
    return lambda xy: distort_jacobian(calib, xy) / sigma_px


class _Observations:
    """The feature observations not used yet, per track.

    ``table`` has a row per observation of ``tracks``: ``[clone id, x, y, W (2x2
    row-major)]``, the whitener computed up front for the frames ``fis`` to be
    processed (one vectorized call), the clone when its frame is; ``pending[tid]``
    lists the ``(clone id, row)`` of the track's observations since it was last
    used, in clone order. ``recent`` keeps the ``(track ids, rows)`` of the last
    frames for the rest test.
    """

    def __init__(self, tracks, fis: list[int], whitener, rest_frames: int) -> None:
        self.tracks = tracks
        self.offsets = tracks.frame_slices()
        self.table = np.full((tracks.num_obs, 7), np.nan)
        if fis:
            span = slice(int(self.offsets[min(fis)]), int(self.offsets[max(fis) + 1]))
            xy = np.asarray(tracks.xy_norm[span], dtype=float)
            finite = np.isfinite(xy).all(1)
            rows = span.start + np.flatnonzero(finite)
            self.table[rows, 1:3] = xy[finite]
            self.table[rows, 3:] = whitener(xy[finite]).reshape(-1, 4)
        self.pending: dict[int, list[tuple[int, int]]] = {}
        self.recent: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.rest_frames = rest_frames

    def add(self, fi: int, clone_id: int, diag: dict) -> None:
        """Frame ``fi``'s observations, seen by clone ``clone_id``: NaN/inf ones
        dropped, a track seen twice kept once (its first)."""
        s, e = int(self.offsets[fi]), int(self.offsets[fi + 1])
        ids = np.asarray(self.tracks.obs_track[s:e])
        xy = np.asarray(self.tracks.xy_norm[s:e], dtype=float)
        finite = np.isfinite(xy).all(1)
        if not finite.all():
            n = int((~finite).sum())
            diag["nan_observations"] += n
            warnings.warn(f"frame {fi}: {n} feature observation(s) with NaN/inf coordinates "
                          "dropped", stacklevel=3)
        rows = s + np.flatnonzero(finite)
        ids = ids[finite]
        first = np.unique(ids, return_index=True)[1]
        if len(first) < len(ids):
            diag["duplicate_observations"] += len(ids) - len(first)
            first.sort()   # keep the order of the frame
            ids, rows = ids[first], rows[first]
        self.table[rows, 0] = clone_id
        obs = self.pending
        for tid, row in zip(ids.tolist(), rows.tolist()):
            obs.setdefault(tid, []).append((clone_id, row))
        self.recent[clone_id] = (ids, rows)
        for c in [c for c in self.recent if c < clone_id - self.rest_frames]:
            del self.recent[c]

    def at_rest(self, clone_id: int, cam: EstimatorCamera, rest: RestOptions) -> bool:
        """:func:`~lbdu_gtsam.vision.motion.at_rest` on the tracks seen now and
        ``rest.frames`` frames ago (since their last update)."""
        past = clone_id - rest.frames
        ids, rows = self.recent[clone_id]
        ids_then, rows_then = self.recent.get(past, (ids[:0], rows[:0]))
        _, i, j = np.intersect1d(ids, ids_then, assume_unique=True, return_indices=True)
        # Seen then and now, and not used in between: one list since ``past``.
        same = [n for n, tid in enumerate(ids[i].tolist()) if self.pending[tid][0][0] <= past]
        return at_rest(self.table[rows_then[j[same]], 1:3], self.table[rows[i[same]], 1:3],
                       cam.fx, sigma_px=cam.sigma_px, rest=rest)

    def select(self, state: MsckfState, clone_id: int, opts: MsckfOptions,
               diag: dict) -> tuple[list[int], list[list[tuple[int, int]]]]:
        """Track ids and observations to use now: those that ended (not seen in this
        frame) and, when the window is over-full, those seen by the oldest clone; at
        most ``max_update_features``, the longest. They are removed here."""
        obs = self.pending
        window_full = state.n_clones > opts.window
        oldest = state.clone_ids[0]
        selected = []
        for tid in list(obs):
            o = obs[tid]
            lost = o[-1][0] != clone_id
            if lost or (window_full and o[0][0] == oldest):
                if len(o) >= opts.min_track_obs:
                    selected.append((tid, o))
                    del obs[tid]
                elif lost:
                    del obs[tid]
        if len(selected) > opts.max_update_features:
            selected.sort(key=lambda x: len(x[1]), reverse=True)
            diag["features_capped"] += len(selected) - opts.max_update_features
            del selected[opts.max_update_features:]
        return [x[0] for x in selected], [x[1] for x in selected]

    def gather(self, selected: list[list[tuple[int, int]]]) -> tuple[np.ndarray, np.ndarray]:
        """``(F, m, 7)`` table rows of the selected tracks (``m`` the longest) and
        ``valid`` (F,m); a shorter track is padded with its first view's clone, zero
        ``x, y`` and whitener (no weight)."""
        n = np.array([len(o) for o in selected])
        valid = np.arange(n.max()) < n[:, None]
        a = np.zeros(valid.shape + (7,))
        a[valid] = self.table[[row for o in selected for _, row in o]]
        a[..., 0] = np.where(valid, a[..., 0], a[:, :1, 0])
        return a, valid

    def drop_clone(self, clone_id: int) -> None:
        """Forget the observations of clone ``clone_id``, the oldest."""
        obs = self.pending
        for tid in list(obs):
            o = obs[tid]   # in clone order: only the first can be the oldest
            if o[0][0] == clone_id:
                del o[0]
                if not o:
                    del obs[tid]


def _zero_velocity_update(state: MsckfState, var: float, diag: dict) -> None:
    state.sync()
    dx, state.P = upd.ekf_update(state.P, np.eye(3), -state.v_WB, var, cols=V)
    state.boxplus(dx)
    diag["zero_velocity_updates"] += 1


def _update(state: MsckfState, tids: list[int], views: tuple[np.ndarray, np.ndarray],
            T_BC: np.ndarray, opts: MsckfOptions, diag: dict) -> tuple | None:
    """One EKF update from the selected tracks (ids ``tids``) in one padded batch,
    ``views`` from :meth:`_Observations.gather`; returns its gate tests
    ``(t_ns, track ids, chi2, dof, accepted)`` (None when no feature was triangulated)."""
    state.sync()
    a, valid = views
    F, m = valid.shape
    idx = a[..., 0].astype(int) - state.clone_ids[0]
    xy, W = a[..., 1:3], a[..., 3:].reshape(F, m, 2, 2)
    R_WB, p_WB = state.clone_R_WB[idx], state.clone_p_WB[idx]
    p_W, ok = upd.triangulate(*upd.camera_poses(R_WB, p_WB, T_BC), xy, valid)
    r, H_x, H_f, ok_j = upd.feature_jacobians(R_WB, p_WB, T_BC, p_W, xy, valid,
                                              state.linearization_poses(idx))
    ok &= ok_j
    diag["features_untriangulated"] += int(F - ok.sum())
    if not ok.any():
        return None
    r, H_x, H_f = upd.whiten(W[ok], r[ok], H_x[ok], H_f[ok])
    r_o, H_o = upd.nullspace_project(r, H_x, H_f)
    # Each feature's rows over all clone columns (the IMU columns are zero); padded
    # views (zero blocks) go to a scratch clone so they overwrite nothing.
    n_cl = state.n_clones
    Fo, k = r_o.shape
    H = np.zeros((Fo, k, n_cl + 1, CLONE_DIM))
    H[np.arange(Fo)[:, None], :, np.where(valid[ok], idx[ok], n_cl)] = \
        np.swapaxes(H_o.reshape(Fo, k, m, CLONE_DIM), 1, 2)
    H = H[:, :, :n_cl].reshape(Fo, k, -1)
    dof = 2 * valid[ok].sum(1) - 3
    stat = upd.chi2_statistic(r_o, H, state.P[NB:, NB:])
    passed = stat <= upd.chi2_95(dof) if opts.chi2_gate else np.ones(Fo, bool)
    test = (state.clone_t_ns[-1], np.asarray(tids)[ok], stat, dof, passed)
    n_used = int(passed.sum())
    diag["features_gated"] += Fo - n_used
    if not n_used:
        return test
    diag["features_used"] += n_used
    # The accepted features' rows without the padding's zero rows; compress once,
    # update once.
    keep = passed[:, None] & (np.arange(k) < dof[:, None])
    r, H_c = upd.compress(r_o[keep], H[keep])
    try:
        dx, P = upd.ekf_update(state.P, H_c, r, cols=slice(NB, None))
    except np.linalg.LinAlgError:
        diag["updates_failed"] += 1
        warnings.warn("visual update skipped: innovation covariance not positive definite",
                      stacklevel=3)
        return test
    state.P = P
    state.boxplus(dx)
    return test
