"""Fixed-lag iSAM2 smoother (``lbdu_gtsam.smoother.fixed_lag``) on simulated runs.

The simulated platform rests for ~3 s, then moves; the ground truth (pose,
velocity, bias) is exact, so the expectations are the truth itself.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L

from lbdu_gtsam import so3
from lbdu_gtsam.estimator import EstimationProblem, InitialState
from lbdu_gtsam.factors.preintegration import (imu_params, imu_segments, preintegrate,
                                               to_gtsam_bias)
from lbdu_gtsam.imu_model import BoundImuModel, bind_raw, fixed_noise_psd
from lbdu_gtsam.options import CameraOptions, EstimatorOptions
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.smoother import fixed_lag
from lbdu_gtsam.smoother.fixed_lag import FixedLagVio, run_smoother
from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks

SIGMA_005 = EstimatorOptions(camera=CameraOptions(sigma_px=0.05))


def gt_start(seq) -> InitialState:
    g = seq.gt.interpolate(np.array([seq.imu.t_ns[0]]))
    return InitialState(int(seq.imu.t_ns[0]), g.R_WB[0], g.v_WB[0], g.p_WB[0],
                        np.r_[g.b_g[0], g.b_a[0]])


def position_errors(seq, t_ns, p_WB) -> np.ndarray:
    return np.linalg.norm(p_WB - seq.gt.interpolate(t_ns).p_WB, axis=1)


@pytest.fixture(scope="module")
def perfect():
    """Noise-free IMU (no bias, no quantization) and exact pixel tracks."""
    seq = simulate(None, "euroc-like", duration_s=12.0, seed=1, noise=False, bias=False,
                   quantize=False)
    tracks = simulate_tracks(seq, seed=0, config=SynthConfig(pixel_sigma_px=0.0,
                                                             outlier_fraction=0.0))
    return seq, tracks


@pytest.fixture(scope="module")
def noisy():
    """Datasheet IMU noise and bias, 1 px tracks with the default 2 % outliers."""
    seq = simulate(None, "euroc-like", duration_s=20.0, seed=2)
    return seq, simulate_tracks(seq, seed=0)


def test_tracks_the_truth_on_perfect_data(perfect):
    seq, tracks = perfect
    model = bind_raw(seq.imu, seq.noise)
    # The IMU factors' zero-order hold is not exact for the simulator's continuous
    # motion (IMU alone drifts ~1 cm here); a tight 0.05 px lets vision dominate.
    res = run_smoother(EstimationProblem(seq, model, tracks, gt_start(seq), SIGMA_005))
    imu = run_smoother(EstimationProblem(seq, model, None, gt_start(seq)))
    err = position_errors(seq, res.t_ns, res.p_WB)
    t_s, p_s, _ = res.trajectories["smoothed"]
    assert len(res.resets) == 0
    assert err.max() < 5e-3
    assert position_errors(seq, t_s, p_s).max() < 5e-3
    assert position_errors(seq, imu.t_ns, imu.p_WB)[-1] > 2 * err[-1]
    # Keyframes at every 4th camera frame, the initial state first.
    np.testing.assert_array_equal(res.t_ns[1:6], tracks.frame_t_ns[tracks.frame_t_ns
                                                                   > res.t_ns[0]][0:20:4])
    assert res.cov_diag.shape == (len(res.t_ns), 15) and np.all(res.cov_diag > 0)
    # Position variance grows without vision and is bounded with it.
    assert imu.cov_diag[-1, 6:9].sum() > 10 * res.cov_diag[-1, 6:9].sum()


class DecayingBias:
    """Hand-made linear bias ODE ``f = -b / tau``: ``b_{k+1} = b_k (1 - dt/tau)``."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s

    def step(self, k: int, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return b * (1.0 - dt / self.tau_s), -np.eye(6) / self.tau_s


def test_learned_bias_ode_and_learned_noise_run(perfect):
    seq, tracks = perfect
    n = len(seq.imu)
    # Per-sample noise that varies in time, as a learned uncertainty model's does.
    psd = fixed_noise_psd(seq.noise, n) * (1.0 + np.sin(np.arange(n) * 0.01)[:, None] ** 2)
    raw = bind_raw(seq.imu, seq.noise)
    model = BoundImuModel(seq.imu, DecayingBias(100.0), psd, raw.bias_walk_psd)
    # The true bias is zero, a fixed point of the ODE: the estimate must stay at it.
    end_ns = int(seq.imu.t_ns[0] + 8e9)
    res = run_smoother(EstimationProblem(seq, model, tracks, gt_start(seq), SIGMA_005, end_ns))
    assert res.diagnostics["imu_factor"] == "learned" and len(res.resets) == 0
    assert res.t_ns[-1] == end_ns
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 1e-2
    assert np.abs(res.b).max() < 1e-2


def test_outage_error_grows_then_recovers(noisy):
    seq, tracks = noisy
    t_s = (tracks.frame_t_ns - seq.t0_ns) * 1e-9
    out = tracks.keep_frames(~((t_s >= 8.0) & (t_s < 13.0)))
    res = run_smoother(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), out, gt_start(seq)))
    kf_s = (res.t_ns - seq.t0_ns) * 1e-9
    # IMU-only keyframes keep the window moving through the 5 s without features.
    gap = np.diff(kf_s[(kf_s > 8.0) & (kf_s < 13.0)])
    assert len(gap) > 15 and gap.max() <= 0.25 + 1e-9
    err = position_errors(seq, res.t_ns, res.p_WB)
    before = err[(kf_s > 6.0) & (kf_s < 8.0)].max()
    at_end_of_outage = err[np.argmin(np.abs(kf_s - 13.0))]
    after = err[kf_s > 17.0].max()
    assert len(res.resets) == 0
    assert at_end_of_outage > 2 * before
    assert after < 0.5 * at_end_of_outage


REAL_SMOOTHER = gtsam.IncrementalFixedLagSmoother


class FailingSmoother:
    """A real iSAM2 smoother whose ``calculateEstimate`` raises once, on call ``fail_at``."""

    calls = 0

    def __init__(self, lag, params, fail_at=20):
        self.inner = REAL_SMOOTHER(lag, params)
        self.fail_at = fail_at

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def calculateEstimate(self):
        FailingSmoother.calls += 1
        if FailingSmoother.calls == self.fail_at:
            raise RuntimeError("mock: VariableIndex assertion")
        return self.inner.calculateEstimate()


def test_recovers_from_a_raising_estimate(perfect, monkeypatch):
    seq, tracks = perfect
    FailingSmoother.calls = 0
    monkeypatch.setattr(fixed_lag.gtsam, "IncrementalFixedLagSmoother", FailingSmoother)
    res = run_smoother(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), tracks,
                                         gt_start(seq), SIGMA_005))
    assert len(res.resets) == 1
    assert "mock: VariableIndex" in res.resets[0].reason
    assert len(res.t_ns) == res.diagnostics["keyframes"]
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 2e-2


def run_with_injected_factors(perfect, make_factors, at: int = 40):
    """Run the smoother on ``perfect`` with the factors ``make_factors(vio, n)`` (graph,
    values) handed to it just before keyframe ``at``; the result and the truth."""
    seq, tracks = perfect
    vio = FixedLagVio(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), tracks,
                                        gt_start(seq), SIGMA_005))
    step = vio.step

    def injecting_step(n):
        if n == at:
            vio.add_factors(*make_factors(vio, n))
        step(n)

    vio.step = injecting_step
    return vio.run(), seq


def assert_one_reset_and_recovered(res, seq, reason: str) -> None:
    assert len(res.resets) == 1
    assert reason in res.resets[0].reason
    assert len(res.t_ns) == res.diagnostics["keyframes"]
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 2e-2


def test_recovers_from_gtsam_indeterminant_system(perfect):
    """A point variable no measurement determines makes iSAM2 itself throw
    ``Indeterminate linear system`` (the 'landmark seen once' failure)."""
    def bad_landmark(vio, n):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.BetweenFactorPoint3(L(0), L(1), np.zeros(3),
                                        gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
        v.insert(L(0), np.zeros(3))
        v.insert(L(1), np.ones(3))
        return g, v

    assert_one_reset_and_recovered(*run_with_injected_factors(perfect, bad_landmark),
                                   "Indeterminate linear system")


def test_recovers_from_a_smart_factor_on_a_marginalized_key(perfect):
    """GTSAM #1976's family, provoked for real: a smart factor that still holds a pose
    the fixed-lag smoother has marginalized (the pattern the track strategy avoids by
    re-adding factors with in-window keys only) makes the update throw."""
    from gtsam.symbol_shorthand import X

    def stale_smart_factor(vio, n):
        assert not vio.smoother.calculateEstimate().exists(X(0))  # marginalized
        f = gtsam.SmartProjectionPoseFactorCal3DS2(gtsam.noiseModel.Isotropic.Sigma(2, 1.0),
                                                   gtsam.Cal3DS2())
        f.add(np.array([0.01, 0.02]), X(0))
        f.add(np.array([0.03, 0.01]), X(n - 1))
        g = gtsam.NonlinearFactorGraph()
        g.add(f)
        return g, gtsam.Values()

    assert_one_reset_and_recovered(*run_with_injected_factors(perfect, stale_smart_factor),
                                   '"x0", which does not exist')


class PoisonedSmoother(FailingSmoother):
    """A real iSAM2 smoother whose estimate, from call ``fail_at`` on (once, or for
    good with ``forever``), has a non-finite velocity: a diverged window that
    raises nothing, as ill-conditioned IMU factors leave it."""

    forever = False

    def calculateEstimate(self):
        FailingSmoother.calls += 1
        est = self.inner.calculateEstimate()
        if FailingSmoother.calls == self.fail_at or (self.forever
                                                     and FailingSmoother.calls >= self.fail_at):
            key = max(k for k in est.keys() if chr(gtsam.Symbol(k).chr()) == "v")
            est.update(key, np.full(3, np.nan))
        return est


def all_finite(res) -> bool:
    t_s, p_s, q_s = res.trajectories["smoothed"]
    return all(np.isfinite(a).all() for a in (res.p_WB, res.q_WB_wxyz, res.v_WB, res.b, p_s, q_s))


def run_poisoned(perfect, monkeypatch, forever: bool):
    seq, tracks = perfect
    FailingSmoother.calls, PoisonedSmoother.forever = 0, forever
    monkeypatch.setattr(fixed_lag.gtsam, "IncrementalFixedLagSmoother", PoisonedSmoother)
    return run_smoother(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), tracks,
                                          gt_start(seq), SIGMA_005)), seq


def test_resets_on_a_non_finite_estimate(perfect, monkeypatch):
    res, seq = run_poisoned(perfect, monkeypatch, forever=False)
    assert len(res.resets) == 1
    assert "non-finite state" in res.resets[0].reason
    assert res.diagnostics["dead_reckoned_keyframes"] == []
    assert len(res.t_ns) == res.diagnostics["keyframes"] and all_finite(res)
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 2e-2


def test_dead_reckons_when_no_window_can_be_started(perfect, monkeypatch):
    res, seq = run_poisoned(perfect, monkeypatch, forever=True)
    K = res.diagnostics["keyframes"]
    dead = res.diagnostics["dead_reckoned_keyframes"]
    # One estimate per update (no extra iterations), the first keyframe 0's: from
    # the 20th, keyframe 19's, none is good; each keyframe tries both restarts, then coasts.
    assert dead == list(range(19, K))
    assert len(res.resets) == 1 + 2 * len(dead)
    assert len(res.t_ns) == K and all_finite(res)
    assert position_errors(seq, res.t_ns[:19], res.p_WB[:19]).max() < 2e-2
    # Each coasted keyframe is the IMU dead reckoning of the one before, from the
    # last good state (18) on, with its bias held.
    for k in range(19, K):
        prev = gtsam.NavState(gtsam.Rot3(so3.quat_to_matrix(res.q_WB_wxyz[k - 1])),
                              res.p_WB[k - 1], res.v_WB[k - 1])
        seg = imu_segments(seq.imu.t_ns, int(res.t_ns[k - 1]), int(res.t_ns[k]))
        pim = preintegrate(seq.imu, seg, fixed_noise_psd(seq.noise, len(seg.k)),
                           bias_hat_ga=res.b[18], params=imu_params())
        pred = pim.predict(prev, to_gtsam_bias(res.b[18]))
        np.testing.assert_allclose(res.p_WB[k], pred.position(), atol=1e-9)
        np.testing.assert_allclose(res.v_WB[k], pred.velocity(), atol=1e-9)
        np.testing.assert_array_equal(res.b[k], res.b[18])
    # Noise-free IMU: the coasted stretch drifts only by the velocity error it
    # started with (the pose is neither frozen nor lost).
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 0.3


def test_resets_on_an_implausible_estimate(perfect):
    """A factor with absurd information (a 1e3 m/s velocity 'measurement') makes the
    window converge to a finite but impossible state: reset, then track again."""
    seq, tracks = perfect
    vio = FixedLagVio(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), tracks,
                                        gt_start(seq), SIGMA_005))
    step = vio.step

    def step_with_absurd_factor(n):
        if n == 30:
            g = gtsam.NonlinearFactorGraph()
            g.add(gtsam.PriorFactorVector(fixed_lag.V(29), np.array([1e3, 0.0, 0.0]),
                                          gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
            vio.add_factors(g, gtsam.Values())
        step(n)

    vio.step = step_with_absurd_factor
    res = vio.run()
    assert len(res.resets) == 1
    assert "speed" in res.resets[0].reason
    assert np.linalg.norm(res.v_WB, axis=1).max() < 5.0 and all_finite(res)
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 2e-2
