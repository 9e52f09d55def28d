"""Fixed-lag VIO smoother: ``gtsam.IncrementalFixedLagSmoother`` (iSAM2, QR).

One update per keyframe: the IMU factors to the previous keyframe, the new
state's initial values (dead-reckoned), the rest factors when the keyframe is at
rest (:func:`~lbdu_gtsam.smoother.graph.rest_factors`), and the smart factors of the tracks this
keyframe observes (:mod:`lbdu_gtsam.smoother.vision`: grown segments are removed
and re-added in the same update; a segment whose oldest keyframe leaves is
marginalized with it). Keyframes, lag and the other settings:
:class:`~lbdu_gtsam.smoother.graph.GraphOptions`.

Failures are caught: iSAM2's ``IndeterminantLinearSystemException`` (#1179/#561)
or any other error GTSAM raises in an update, and a window estimate that is
non-finite or implausible (:func:`~lbdu_gtsam.smoother.graph.implausible_state`).
The latter is how a weak IMU fails, with no exception: at 10x the datasheet noise
(or a learned model's) one Gauss-Newton step on MH_04's first low-parallax smart
factors puts the accelerometer bias at 1e3 m/s^2, and the next ones at 1e100. Nothing of
such a window is kept: it is rebuilt at the current keyframe from the state
dead-reckoned from the last good estimate (or that estimate itself) with priors
(``RESET_PRIOR_SCALE`` times the initial sigmas); ``result.resets``
(:class:`~lbdu_gtsam.estimator.Reset`) records each. While no window can be started, each keyframe
is dead-reckoned from the last good state (bias held when the learned bias
rollout is not usable) and listed in ``diagnostics['dead_reckoned_keyframes']``.
So every emitted state passed the check: the smoother never emits a non-finite pose.
Only the first window has nothing to fall back on: when it fails, the run stops
with a :class:`~lbdu_gtsam.errors.DataError` naming GTSAM's error.

IMU gaps (``problem.imu_gaps``): a keyframe link across a bridged gap is a weak
motion prior (:class:`~lbdu_gtsam.smoother.graph.ImuLink`, :mod:`lbdu_gtsam.imu_gaps`).
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimationProblem, EstimatorResult, Reset
from lbdu_gtsam.factors.preintegration import from_gtsam_bias, to_gtsam_bias
from lbdu_gtsam.progress import progress
from lbdu_gtsam.smoother.graph import (GraphOptions, ImuLink, SmartCamera,
                                       implausible_state, keyframe_schedule, nav_from_state,
                                       prior_factors, resolve_imu_factor, rest_factors,
                                       rest_keyframes)
from lbdu_gtsam.smoother.vision import SmartTracks
from lbdu_gtsam.types import seconds

RESET_PRIOR_SCALE = 10.0


class DivergedEstimate(RuntimeError):
    """A window's estimate failed :func:`implausible_state`; handled like GTSAM's errors."""


def isam2_params(relinearize_threshold: float = 0.01) -> gtsam.ISAM2Params:
    """QR factorization: Cholesky fails on datasheet bias walks (gtsam-notes)."""
    p = gtsam.ISAM2Params()
    p.setFactorization("QR")
    p.setRelinearizeThreshold(relinearize_threshold)
    p.relinearizeSkip = 1
    return p


class FixedLagVio:
    """The smoother's state over one run; :meth:`run` processes every keyframe."""

    def __init__(self, problem: EstimationProblem) -> None:
        self.problem = problem
        self.opts = problem.options.smoother
        self.rest = problem.options.rest
        self.mode = resolve_imu_factor(self.opts, problem.model)
        seq, tracks = problem.seq, problem.tracks
        frames = tracks.frame_t_ns if tracks is not None else seq.cam_t_ns
        # ``problem.end_ns``: stop there, e.g. for ``lbdu run --duration``.
        t_end = problem.stop_ns(int(seq.imu.t_ns[-1]))
        self.kf_t, self.frame_kf = keyframe_schedule(frames, problem.x0.t_ns, t_end, self.opts)
        self.kf_s = seconds(self.kf_t, seq.t0_ns)
        self.gaps = problem.bridged_gaps(t_end)
        self.bridged = frozenset(g.k for g in self.gaps)
        self.vision = None
        K = len(self.kf_t)
        self.at_rest = np.zeros(K, dtype=bool)
        if tracks is not None and tracks.num_obs:
            cam = camera_for(problem, self.opts)
            self.vision = SmartTracks(cam, self.opts)
            self.slices = tracks.frame_slices()
            self.kf_frame = {int(k): f for f, k in enumerate(self.frame_kf) if k >= 0}
            self.at_rest = rest_keyframes(tracks, self.frame_kf, K, cam.camera, self.rest)
        self.pending_factors = gtsam.NonlinearFactorGraph()
        self.pending_values = gtsam.Values()
        self.nav: list[gtsam.NavState | None] = [None] * K      # filtered, as produced
        self.bias: list[gtsam.imuBias.ConstantBias | None] = [None] * K
        self.smoothed_nav: dict[int, gtsam.NavState] = {}
        self.smoothed_bias: dict[int, gtsam.imuBias.ConstantBias] = {}
        self.cov = np.full((K, 15), np.nan)
        self.diag = {"imu_factor": self.mode, "lag_s": self.opts.lag_s, "keyframes": K,
                     "keyframe_every": self.opts.keyframe_every, "dead_reckoned_keyframes": [],
                     "rest_keyframes": int(self.at_rest.sum()), "no_motion_factors": 0}
        self.resets: list[Reset] = []
        self.t_update = 0.0
        self.links: list[ImuLink] = []

    # -- public hooks -------------------------------------------------------------
    def add_factors(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Extra factors (and new variables) to go into the next update."""
        self.pending_factors.push_back(factors)
        self.pending_values.insert(values)

    # -- the run ------------------------------------------------------------------
    def run(self) -> EstimatorResult:
        t_start = time.perf_counter()
        x0 = self.problem.x0
        try:
            self._start(0, nav_from_state(x0.R_WB, x0.p_WB, x0.v_WB), to_gtsam_bias(x0.b),
                        scale=1.0)
        except RuntimeError as e:  # nothing to restart from: the run cannot begin
            raise DataError("smoother", f"the first window (t = {self.kf_s[0]:.2f} s) failed: "
                            f"{_one_line(e)}") from None
        for n in progress(range(1, len(self.kf_t)), "smoother: keyframes", unit="kf"):
            self.step(n)
        self._snapshot_window()
        return self._result(time.perf_counter() - t_start)

    def _start(self, n: int, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias,
               scale: float) -> None:
        """(Re)start the window at keyframe ``n`` with priors."""
        self.smoother = gtsam.IncrementalFixedLagSmoother(
            self.opts.lag_s, isam2_params(self.opts.relinearize_threshold))
        self.window_start = n
        if self.vision is not None:
            self.vision.reset()
        graph = gtsam.NonlinearFactorGraph()
        for f in prior_factors(n, nav, bias, self.opts, scale):
            graph.add(f)
        values = gtsam.Values()
        values.insert(X(n), nav.pose())
        values.insert(V(n), nav.velocity())
        values.insert(B(n), bias)
        self._update(graph, values, {k: float(self.kf_s[n]) for k in (X(n), V(n), B(n))}, [])
        self._read_estimate(n)

    def step(self, n: int) -> None:
        """Add keyframe ``n``: IMU link, dead-reckoned values, vision, update."""
        link = ImuLink(self.problem.model, self.mode, self.opts, int(self.kf_t[n - 1]),
                       int(self.kf_t[n]), n, from_gtsam_bias(self.bias[n - 1]), self.bridged)
        nav, bias = link.predict(self.nav[n - 1], self.bias[n - 1])
        if implausible_state(nav, bias, self.opts):
            nav, bias = link.predict_held_bias(self.nav[n - 1], self.bias[n - 1])
        if self.smoother is None:  # no window since a failed restart
            self._restart(n, nav, bias)
            return
        graph = gtsam.NonlinearFactorGraph()
        for f in link.factors:
            graph.add(f)
        values = gtsam.Values()
        values.insert(X(n), nav.pose())
        values.insert(V(n), nav.velocity())
        values.insert(B(n), bias)
        stamps = {k: float(self.kf_s[n]) for k in (X(n), V(n), B(n))}
        remove = self._vision(n, graph)
        if self.at_rest[n]:
            between = self.at_rest[n - 1] and n - 1 >= self.window_start
            for f in rest_factors(n, between, self.opts, self.rest.sigma_mps):
                graph.add(f)
            self.diag["no_motion_factors"] += int(between and self.opts.zupt_between)
        graph.push_back(self.pending_factors)
        values.insert(self.pending_values)
        self.pending_factors, self.pending_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        try:
            self._update(graph, values, stamps, remove)
            self._read_estimate(n)
        except RuntimeError as e:  # GTSAM's exceptions arrive as RuntimeError
            self._note_reset(n, e)
            # The failed window keeps the estimates of its last good update.
            self._restart(n, nav, bias)

    def _note_reset(self, n: int, e: Exception) -> None:
        self.resets.append(Reset(n, float(self.kf_s[n]), _one_line(e)))

    def _restart(self, n: int, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias) -> None:
        """A new window at keyframe ``n`` from the dead-reckoned state or, should that
        fail too, the last good estimate's; with neither, keyframe ``n`` keeps the
        dead-reckoned state and the next keyframe tries again (the run never stops)."""
        for cand in ((nav, bias), (self.nav[n - 1], self.bias[n - 1])):
            try:
                self._start(n, *cand, scale=RESET_PRIOR_SCALE)
                return
            except RuntimeError as e:
                self._note_reset(n, e)
        self.smoother = None
        self.nav[n], self.bias[n] = nav, bias
        self.diag["dead_reckoned_keyframes"].append(n)

    # -- internals ----------------------------------------------------------------
    def _window_start_after(self, n: int) -> int:
        """First keyframe kept once keyframe ``n`` is in (the smoother marginalizes
        keys stamped before ``t_n - lag``; a microsecond margin drops a smart factor's
        observation a hair early rather than risk one reaching the marginalization)."""
        cut = self.kf_s[n] - self.opts.lag_s + 1e-6
        return max(self.window_start, int(np.searchsorted(self.kf_s[:n + 1], cut, side="left")))

    def _vision(self, n: int, graph: gtsam.NonlinearFactorGraph) -> list[int]:
        """Hand this keyframe's observations to the track strategy; factors to remove."""
        if self.vision is None:
            return []
        frame = self.kf_frame.get(n)
        obs = []
        if frame is not None:
            tr, rows = self.problem.tracks, slice(self.slices[frame], self.slices[frame + 1])
            obs = list(zip(tr.obs_track[rows].tolist(), tr.xy_norm[rows]))
        return self.vision.on_keyframe(n, self._window_start_after(n), obs, graph)

    def _update(self, graph, values, stamps, remove) -> None:
        t = time.perf_counter()
        try:
            self.smoother.update(graph, values, stamps, remove)
            if self.vision is not None:
                self.vision.after_update(
                    list(self.smoother.getISAM2Result().getNewFactorsIndices()))
            # iSAM2 does one Gauss-Newton step per update; more refine the newest states.
            for _ in range(self.opts.extra_iterations):
                self.smoother.update()
        finally:
            self.t_update += time.perf_counter() - t

    def _read_estimate(self, n: int) -> None:
        window = self._checked_window()
        self.nav[n], self.bias[n] = window[n]
        if self.opts.covariance:
            self.cov[n] = marginal_variances(self.smoother, n, self.nav[n].attitude().matrix())
        self._keep_smoothed(window)

    def _checked_window(self) -> dict[int, tuple[gtsam.NavState, gtsam.imuBias.ConstantBias]]:
        """Every keyframe in the window with its estimate; :class:`DivergedEstimate`
        if any is not a plausible state."""
        est = self.smoother.calculateEstimate()
        window = {}
        for key in est.keys():
            s = gtsam.Symbol(key)
            if chr(s.chr()) == "x":
                m = int(s.index())
                window[m] = (gtsam.NavState(est.atPose3(key), est.atVector(V(m))),
                             est.atConstantBias(B(m)))
                why = implausible_state(*window[m], self.opts)
                if why:
                    raise DivergedEstimate(f"estimate of keyframe {m}: {why}")
        return window

    def _keep_smoothed(self, window: dict) -> None:
        """The latest estimate of every keyframe still in the window; what leaves the
        window keeps its last one: the fixed-lag smoothed trajectory."""
        for m, (nav, bias) in window.items():
            self.smoothed_nav[m], self.smoothed_bias[m] = nav, bias

    def _snapshot_window(self) -> None:
        if self.smoother is None:
            return
        try:
            self._keep_smoothed(self._checked_window())
        except RuntimeError as e:  # the window keeps its last good estimates
            self._note_reset(len(self.kf_t) - 1, e)

    def _result(self, total_s: float) -> EstimatorResult:
        ok = [n for n in range(len(self.kf_t)) if self.nav[n] is not None]
        t = self.kf_t[ok]
        R = np.stack([self.nav[n].attitude().matrix() for n in ok])
        p = np.stack([self.nav[n].position() for n in ok])
        v = np.stack([self.nav[n].velocity() for n in ok])
        b = np.stack([from_gtsam_bias(self.bias[n]) for n in ok])
        sm = sorted(self.smoothed_nav)
        smoothed = (self.kf_t[sm], np.stack([self.smoothed_nav[n].position() for n in sm]),
                    so3.quat_from_matrix(np.stack([self.smoothed_nav[n].attitude().matrix()
                                                   for n in sm])))
        duration = float(self.kf_s[-1] - self.kf_s[0])
        if self.vision is not None:
            self.diag.update(self.vision.stats)
        self.diag["real_time_factor"] = duration / total_s if total_s > 0 else float("inf")
        return EstimatorResult(t, p, so3.quat_from_matrix(R), v, b,
                               cov_diag=self.cov[ok] if self.opts.covariance else None,
                               trajectories={"smoothed": smoothed},
                               timing_s={"total": total_s, "smoother_update": self.t_update},
                               diagnostics=dict(self.diag), resets=list(self.resets),
                               bridged_gaps=list(self.gaps))

    def smoothed_states(self) -> tuple[list[int], list[gtsam.NavState], list]:
        """Keyframe indices with their smoothed NavState and bias (for the batch)."""
        sm = sorted(self.smoothed_nav)
        return sm, [self.smoothed_nav[n] for n in sm], [self.smoothed_bias[n] for n in sm]


def _one_line(e: Exception) -> str:
    """GTSAM's multi-line exception text on one line, without its generic advice
    (at most 160 characters)."""
    return " ".join(str(e).split()).split(" Thrown when")[0][:160]


def camera_for(problem: EstimationProblem, opts: GraphOptions) -> SmartCamera:
    """The vision factors' camera (:meth:`EstimationProblem.camera`)."""
    return SmartCamera(problem.camera("the smoother's vision factors"), opts)


def marginal_variances(smoother: gtsam.IncrementalFixedLagSmoother, n: int,
                       R_WB: np.ndarray) -> np.ndarray:
    """(15,) [dtheta, dv, dp, db_g, db_a] marginal variances of keyframe ``n``.

    GTSAM's Pose3 tangent is ``[rotation, translation]`` in the body frame; the
    translation block is rotated to the world frame (``dp_W = R_WB dt_B``) so the
    position variances are per world axis like the filter's. The rotation stays a
    body-frame (right) perturbation, as in the MSCKF's error state.
    """
    P_x = smoother.marginalCovariance(X(n))
    P_p = R_WB @ P_x[3:, 3:] @ R_WB.T
    P_b = np.diag(smoother.marginalCovariance(B(n)))  # GTSAM order [b_a, b_g]
    return np.r_[np.diag(P_x)[:3], np.diag(smoother.marginalCovariance(V(n))), np.diag(P_p),
                 P_b[3:], P_b[:3]]


def run_smoother(problem: EstimationProblem) -> EstimatorResult:
    """``--estimator smoother``: the fixed-lag estimate per keyframe (main fields) and
    the fixed-lag smoothed trajectory (``trajectories['smoothed']``)."""
    return FixedLagVio(problem).run()
