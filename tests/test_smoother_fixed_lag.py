"""Fixed-lag iSAM2 smoother (``lbdu_gtsam.smoother.fixed_lag``) on simulated runs.

The simulated platform rests for ~3 s, then moves; the ground truth (pose,
velocity, bias) is exact, so the expectations are the truth itself.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L

from lbdu_gtsam.estimator import EstimationProblem, InitialState
from lbdu_gtsam.imu_model import BoundImuModel, bind_raw, fixed_noise_psd
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.smoother import fixed_lag
from lbdu_gtsam.smoother.fixed_lag import FixedLagVio, run_smoother
from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks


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
    res = run_smoother(EstimationProblem(seq, model, tracks, gt_start(seq), {"sigma_px": 0.05}))
    imu = run_smoother(EstimationProblem(seq, model, None, gt_start(seq), {}))
    err = position_errors(seq, res.t_ns, res.p_WB)
    t_s, p_s, _ = res.trajectories["smoothed"]
    assert res.diagnostics["resets"] == 0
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
    opts = {"sigma_px": 0.05, "end_ns": int(seq.imu.t_ns[0] + 8e9)}
    res = run_smoother(EstimationProblem(seq, model, tracks, gt_start(seq), opts))
    assert res.diagnostics["imu_factor"] == "learned" and res.diagnostics["resets"] == 0
    assert res.t_ns[-1] == opts["end_ns"]
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 1e-2
    assert np.abs(res.b).max() < 1e-2


def test_outage_error_grows_then_recovers(noisy):
    seq, tracks = noisy
    t_s = (tracks.frame_t_ns - seq.t0_ns) * 1e-9
    out = tracks.keep_frames(~((t_s >= 8.0) & (t_s < 13.0)))
    res = run_smoother(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), out, gt_start(seq),
                                         {}))
    kf_s = (res.t_ns - seq.t0_ns) * 1e-9
    # IMU-only keyframes keep the window moving through the 5 s without features.
    gap = np.diff(kf_s[(kf_s > 8.0) & (kf_s < 13.0)])
    assert len(gap) > 15 and gap.max() <= 0.25 + 1e-9
    err = position_errors(seq, res.t_ns, res.p_WB)
    before = err[(kf_s > 6.0) & (kf_s < 8.0)].max()
    at_end_of_outage = err[np.argmin(np.abs(kf_s - 13.0))]
    after = err[kf_s > 17.0].max()
    assert res.diagnostics["resets"] == 0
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
                                         gt_start(seq), {"sigma_px": 0.05}))
    assert res.diagnostics["resets"] == 1
    assert "mock: VariableIndex" in res.diagnostics["reset_reasons"][0]
    assert len(res.t_ns) == res.diagnostics["keyframes"]
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 2e-2


def test_recovers_from_gtsam_indeterminant_system(perfect):
    """A point variable no measurement determines makes iSAM2 itself throw
    ``Indeterminate linear system`` (the 'landmark seen once' failure)."""
    seq, tracks = perfect
    vio = FixedLagVio(EstimationProblem(seq, bind_raw(seq.imu, seq.noise), tracks,
                                        gt_start(seq), {"sigma_px": 0.05}))
    step = vio.step

    def step_with_bad_landmark(n):
        if n == 40:
            g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
            g.add(gtsam.BetweenFactorPoint3(L(0), L(1), np.zeros(3),
                                            gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
            v.insert(L(0), np.zeros(3))
            v.insert(L(1), np.ones(3))
            vio.add_factors(g, v)
        step(n)

    vio.step = step_with_bad_landmark
    res = vio.run()
    assert res.diagnostics["resets"] == 1
    assert "Indeterminate linear system" in res.diagnostics["reset_reasons"][0]
    assert len(res.t_ns) == res.diagnostics["keyframes"]
    assert position_errors(seq, res.t_ns, res.p_WB).max() < 2e-2
