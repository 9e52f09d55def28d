"""Offline batch refinement: the whole run in one graph, Levenberg-Marquardt.

The same keyframes and IMU factors as the fixed-lag smoother
(:mod:`lbdu_gtsam.smoother.graph`) with priors on the first keyframe; vision is
one smart factor per *whole* track (no window cuts it), and the same rest factors
(:func:`~lbdu_gtsam.smoother.graph.rest_factors`). Initial values
(``problem.options.batch.init``): ``"smoother"`` (default) runs the fixed-lag smoother first and
starts from its smoothed trajectory; ``"imu"`` dead-reckons from the initial state.
The IMU factors are preintegrated about the initial bias estimates; the learned
factors re-roll their ODE when LM moves a bias far enough
(:mod:`lbdu_gtsam.factors.interval`), the native ones use GTSAM's first-order
bias correction. Should LM fail (GTSAM raises, or its optimum is not a plausible
state at some keyframe: :func:`~lbdu_gtsam.smoother.graph.implausible_state`),
the result is the initial values and ``result.batch_failed`` says why. IMU gaps
(``problem.imu_gaps``) are bridged as in the smoother.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from lbdu_gtsam import so3
from lbdu_gtsam.choices import BatchInit
from lbdu_gtsam.estimator import EstimationProblem, EstimatorResult
from lbdu_gtsam.factors.preintegration import from_gtsam_bias, to_gtsam_bias
from lbdu_gtsam.progress import progress
from lbdu_gtsam.smoother.fixed_lag import FixedLagVio, camera_for
from lbdu_gtsam.smoother.graph import (GraphOptions, ImuLink, implausible_state,
                                       keyframe_schedule, nav_from_state, prior_factors,
                                       resolve_imu_factor, rest_factors, rest_keyframes)



def _initial_states(problem: EstimationProblem, opts: GraphOptions, mode: str, kf_t: np.ndarray,
                    bridged: frozenset[int]
                    ) -> tuple[list[gtsam.NavState], list[gtsam.imuBias.ConstantBias], dict]:
    """Initial nav states and biases at every keyframe, and what made them."""
    init = problem.options.batch.init
    x0 = problem.x0
    nav = [nav_from_state(x0.R_WB, x0.p_WB, x0.v_WB)]
    bias = [to_gtsam_bias(x0.b)]
    extra: dict = {"batch_init": init}
    if init == BatchInit.SMOOTHER:
        fl = FixedLagVio(problem)
        extra["fixed_lag"] = fl.run()
        done, navs, biases = fl.smoothed_states()
        by_kf = dict(zip(done, zip(navs, biases)))
    for n in range(1, len(kf_t)):
        if init == BatchInit.SMOOTHER and n in by_kf:
            nav.append(by_kf[n][0])
            bias.append(by_kf[n][1])
            continue
        link = ImuLink(problem.model, mode, opts, int(kf_t[n - 1]), int(kf_t[n]), n,
                       from_gtsam_bias(bias[-1]), bridged)
        nv, b = link.predict(nav[-1], bias[-1])
        if implausible_state(nv, b, opts):
            nv, b = link.predict_held_bias(nav[-1], bias[-1])
        nav.append(nv)
        bias.append(b)
    return nav, bias, extra


def build_graph(problem: EstimationProblem, opts: GraphOptions, mode: str, kf_t: np.ndarray,
                frame_kf: np.ndarray, nav: list, bias: list,
                bridged: frozenset[int] = frozenset()
                ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, int, int]:
    """The whole-run graph, its initial values, the number of smart factors and
    of keyframes at rest."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for f in prior_factors(0, nav[0], bias[0], opts):
        graph.add(f)
    for n in progress(range(len(kf_t)), "batch: graph", unit="kf"):
        values.insert(X(n), nav[n].pose())
        values.insert(V(n), nav[n].velocity())
        values.insert(B(n), bias[n])
        if n:
            for f in ImuLink(problem.model, mode, opts, int(kf_t[n - 1]), int(kf_t[n]), n,
                             from_gtsam_bias(bias[n - 1]), bridged).factors:
                graph.add(f)
    tracks, n_smart = problem.tracks, 0
    if tracks is None or not tracks.num_obs:
        return graph, values, n_smart, 0
    cam = camera_for(problem, opts)
    rest = problem.options.rest
    at_rest = rest_keyframes(tracks, frame_kf, len(kf_t), cam.camera, rest)
    for n in np.nonzero(at_rest)[0]:
        for f in rest_factors(int(n), bool(at_rest[n - 1]), opts, rest.sigma_mps):
            graph.add(f)
    kf_of_obs = frame_kf[tracks.obs_frame]
    keep = kf_of_obs >= 0
    uv, usable = cam.measure(tracks.xy_norm[keep])
    keep[keep] = usable
    order = np.lexsort((kf_of_obs[keep], tracks.obs_track[keep]))
    tid = tracks.obs_track[keep][order]
    kf = kf_of_obs[keep][order]
    uv = uv[usable][order]
    starts = np.r_[0, np.nonzero(np.diff(tid))[0] + 1, len(tid)]
    for a, b in zip(starts[:-1], starts[1:]):
        if b - a >= opts.min_track_obs:
            graph.add(cam.smart(list(zip(kf[a:b].tolist(), uv[a:b]))))
            n_smart += 1
    return graph, values, n_smart, int(at_rest.sum())


def _first_implausible(est: gtsam.Values, K: int, opts: GraphOptions) -> str | None:
    for n in range(K):
        why = implausible_state(gtsam.NavState(est.atPose3(X(n)), est.atVector(V(n))),
                                est.atConstantBias(B(n)), opts)
        if why:
            return f"estimate of keyframe {n}: {why}"
    return None


def run_batch(problem: EstimationProblem) -> EstimatorResult:
    """``--estimator batch``: the LM optimum of the whole run at every keyframe.

    ``trajectories``: ``fixed_lag`` (filtered) and ``fixed_lag_smoothed`` when
    initialized from the smoother. ``diagnostics``: LM errors and iterations;
    ``batch_failed``: None, or why the initial values were returned; ``resets``: the
    fixed-lag run's it started from.
    No ``cov_diag`` (whole-run marginals are not cheap).
    """
    return optimize_batch(problem)[0]


def optimize_batch(problem: EstimationProblem
                   ) -> tuple[EstimatorResult, gtsam.NonlinearFactorGraph, gtsam.Values]:
    """:func:`run_batch`'s result, with the whole-run graph and the values it ended at
    (the initial values when LM failed), for the factor errors of
    :mod:`lbdu_gtsam.smoother.residuals`."""
    t_start = time.perf_counter()
    opts = problem.options.smoother
    mode = resolve_imu_factor(opts, problem.model)
    seq, tracks = problem.seq, problem.tracks
    frames = tracks.frame_t_ns if tracks is not None else seq.cam_t_ns
    t_end = problem.stop_ns(int(seq.imu.t_ns[-1]))
    kf_t, frame_kf = keyframe_schedule(frames, problem.x0.t_ns, t_end, opts)
    gaps = problem.bridged_gaps(t_end)
    bridged = frozenset(g.k for g in gaps)
    nav, bias, extra = _initial_states(problem, opts, mode, kf_t, bridged)
    t_init = time.perf_counter() - t_start

    graph, values, n_smart, n_rest = build_graph(problem, opts, mode, kf_t, frame_kf, nav, bias,
                                                 bridged)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(problem.options.batch.iterations)
    t_opt = time.perf_counter()
    lm = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    K = len(kf_t)
    e0 = graph.error(values)
    try:
        est = lm.optimize()
        failed = _first_implausible(est, K, opts)
        if failed is None and lm.iterations() == 0 and K > 1:
            # LM returns its input when no step lowers the error: say so, not "refined"
            failed = f"no LM step lowered the initial error {e0:.3g}"
    except RuntimeError as e:  # GTSAM's exceptions arrive as RuntimeError
        failed = " ".join(str(e).split())[:160]
    if failed is not None:
        est = values
    t_opt = time.perf_counter() - t_opt

    R = np.stack([est.atPose3(X(n)).rotation().matrix() for n in range(K)])
    p = np.stack([est.atPose3(X(n)).translation() for n in range(K)])
    v = np.stack([est.atVector(V(n)) for n in range(K)])
    b = np.stack([from_gtsam_bias(est.atConstantBias(B(n))) for n in range(K)])
    trajectories, diag = {}, {"imu_factor": mode, "keyframes": K, "smart_factors": n_smart,
                              "rest_keyframes": n_rest,
                              "batch_init": extra["batch_init"], "initial_error": e0,
                              "final_error": e0 if failed else lm.error(),
                              "iterations": lm.iterations()}
    fl = extra.get("fixed_lag")
    if fl is not None:
        trajectories["fixed_lag"] = (fl.t_ns, fl.p_WB, fl.q_WB_wxyz)
        trajectories["fixed_lag_smoothed"] = fl.trajectories["smoothed"]
    total = time.perf_counter() - t_start
    return EstimatorResult(kf_t, p, so3.quat_from_matrix(R), v, b, trajectories=trajectories,
                           timing_s={"total": total, "initial_values": t_init,
                                     "optimize": t_opt},
                           diagnostics=diag, resets=fl.resets if fl is not None else [],
                           batch_failed=failed, bridged_gaps=gaps), graph, est
