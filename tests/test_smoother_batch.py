"""Batch refinement (``lbdu_gtsam.smoother.batch``) and ``lbdu run --estimator smoother|batch``."""

from __future__ import annotations

import dataclasses
import json

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import V

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimationProblem, InitialState
from lbdu_gtsam.imu_model import bind_raw
from lbdu_gtsam.io.tum import read_tum
from lbdu_gtsam.options import BatchOptions, EstimatorOptions, from_mapping
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.smoother import batch
from lbdu_gtsam.smoother.batch import run_batch
from lbdu_gtsam.vision.synth import simulate_tracks

IMU_INIT = EstimatorOptions(batch=BatchOptions(init="imu"))


def rms_position_error(seq, t_ns, p_WB) -> float:
    return float(np.sqrt(np.mean(np.sum((p_WB - seq.gt.interpolate(t_ns).p_WB) ** 2, axis=1))))


@pytest.fixture(scope="module")
def problem():
    """15 s with datasheet IMU noise and bias, 1 px tracks, 2 % outliers; GT start.
    Zero-order hold: the thresholds below were measured with it. With the midpoint rule
    the same run gives batch 14.2 mm, fixed-lag 16.9, smoothed 15.3 (the batch still
    best, by 16 % instead of 28 % over the fixed-lag)."""
    seq = simulate(None, "euroc-like", duration_s=15.0, seed=4)
    g = seq.gt.interpolate(np.array([seq.imu.t_ns[0]]))
    x0 = InitialState(int(seq.imu.t_ns[0]), g.R_WB[0], g.v_WB[0], g.p_WB[0],
                      np.r_[g.b_g[0], g.b_a[0]])
    return EstimationProblem(seq, bind_raw(seq.imu, seq.noise, "zoh"), simulate_tracks(seq, seed=0),
                             x0)


def test_batch_improves_on_the_fixed_lag_smoother(problem):
    seq = problem.seq
    res = run_batch(problem)
    t_fl, p_fl, _ = res.trajectories["fixed_lag"]
    t_sm, p_sm, _ = res.trajectories["fixed_lag_smoothed"]
    np.testing.assert_array_equal(res.t_ns, t_fl)
    e_batch = rms_position_error(seq, res.t_ns, res.p_WB)
    e_fl = rms_position_error(seq, t_fl, p_fl)
    e_sm = rms_position_error(seq, t_sm, p_sm)
    # Measured 12.6 mm, fixed-lag 17.6, its smoothed trajectory 13.4 (pixel-space vision
    # with refined landmarks; 12.9 / 24.1 / 19.5 mm with the former normalized-coordinate
    # noise): the smoothed one comes close.
    assert e_batch < 0.8 * e_fl and e_batch < e_sm, (e_batch, e_fl, e_sm)
    assert res.diagnostics["final_error"] < res.diagnostics["initial_error"]
    # The bias estimate approaches the simulator's true (time-varying) bias.
    gt = seq.gt.interpolate(res.t_ns)
    assert np.abs(res.b[-1, :3] - gt.b_g[-1]).max() < 2e-3


def test_batch_from_imu_dead_reckoning_reaches_about_the_same_optimum(problem):
    seq = problem.seq
    short = EstimationProblem(seq, problem.model, problem.tracks, problem.x0,
                              end_ns=int(problem.x0.t_ns + 8e9))
    from_imu = run_batch(dataclasses.replace(short, options=IMU_INIT))
    from_fl = run_batch(short)
    assert from_imu.diagnostics["batch_init"] == "imu" and not from_imu.trajectories
    # Not bit-identical: the native IMU factors are preintegrated about each
    # initialization's biases (GTSAM corrects to first order from there).
    np.testing.assert_allclose(from_imu.p_WB, from_fl.p_WB, atol=1e-2)
    e_imu, e_fl = (rms_position_error(seq, r.t_ns, r.p_WB) for r in (from_imu, from_fl))
    # Measured 10.8 vs 8.2 mm: LM from dead reckoning stops at a higher cost (6.6e3 vs 6.0e3).
    assert abs(e_imu - e_fl) < 3e-3
    with pytest.raises(DataError, match="'batch.init': expected one of smoother, imu"):
        from_mapping(EstimatorOptions, {"batch": {"init": "x"}})


@pytest.mark.parametrize("estimator", ["smoother", "batch"])
def test_lbdu_run_writes_the_msckf_outputs(estimator, tmp_path, capsys):
    data = tmp_path / "seq"
    simulate(data, duration_s=10.0, seed=3)
    out = tmp_path / "run"
    assert main(["run", "--estimator", estimator, "--data", str(data), "--duration", "8",
                 "--out", str(out)]) == 0
    assert "APE" in capsys.readouterr().out
    traj = read_tum(out / "trajectory.tum")
    assert 7.9 <= (traj.t_ns[-1] - traj.t_ns[0]) * 1e-9 <= 8.0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ape_m"] < 0.05
    assert json.loads((out / "run.json").read_text())["diagnostics"]["imu_factor"] == "native"
    assert np.load(out / "bias.npy").shape == (len(traj.t_ns), 6)
    timing = json.loads((out / "timing.json").read_text())
    assert timing["realtime_factor"] > 0.5
    if estimator == "smoother":
        assert np.load(out / "cov_diag.npy").shape == (len(traj.t_ns), 15)
        assert (out / "trajectory_smoothed.tum").is_file()
    else:
        assert (out / "trajectory_fixed_lag.tum").is_file()


REAL_LM = gtsam.LevenbergMarquardtOptimizer


class DivergingLM:
    """GTSAM's LM whose optimum has a non-finite velocity at keyframe 3."""

    def __init__(self, graph, values, params):
        self.inner = REAL_LM(graph, values, params)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def optimize(self):
        est = self.inner.optimize()
        est.update(V(3), np.full(3, np.inf))
        return est


def test_batch_returns_its_initial_values_when_lm_diverges(problem, monkeypatch):
    short = EstimationProblem(problem.seq, problem.model, problem.tracks, problem.x0, IMU_INIT,
                              int(problem.x0.t_ns + 4e9))
    good = run_batch(short)
    monkeypatch.setattr(batch.gtsam, "LevenbergMarquardtOptimizer", DivergingLM)
    res = run_batch(short)
    assert good.batch_failed is None
    assert res.batch_failed == "estimate of keyframe 3: non-finite state"
    assert res.diagnostics["final_error"] == res.diagnostics["initial_error"]
    assert np.isfinite(res.p_WB).all() and np.isfinite(res.v_WB).all()
    # The initial values: the IMU dead reckoning, which LM moved away from.
    e_init, e_good = (rms_position_error(problem.seq, r.t_ns, r.p_WB) for r in (res, good))
    assert e_init > e_good
