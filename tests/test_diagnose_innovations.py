"""Estimator consistency in ``lbdu diagnose --vision``: factor errors after optimization
(:mod:`lbdu_gtsam.smoother.residuals`) and the statistics of
:mod:`lbdu_gtsam.diagnose.innovations`.

Data: ``lbdu simulate``'s trajectory with the IMU its zero-order hold reproduces
exactly plus datasheet white noise (the point samples of the continuous trajectory
lag that by half a sample, a model error of its own), semi-synthetic tracks without
outliers seen by an undistorted camera (the smoother whitens normalized coordinates
isotropically, which a distorted camera's noise is not).
"""

import dataclasses

import numpy as np
import pytest
from scipy import stats as sps

from lbdu_gtsam import so3
from lbdu_gtsam.cli import main
from lbdu_gtsam.diagnose.innovations import gated, pooled, run_estimators
from lbdu_gtsam.estimator import EstimationProblem, InitialState
from lbdu_gtsam.imu_model import bind_raw
from lbdu_gtsam.options import EstimatorOptions, from_mapping
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.smoother.batch import optimize_batch
from lbdu_gtsam.smoother.residuals import factor_residuals
from lbdu_gtsam.types import GRAVITY_MPS2, ImuSamples
from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks

DT = 0.005


def zoh_problem(duration_s: float, seed: int, sigma_px: float) -> EstimationProblem:
    seq = simulate(None, "euroc-like", duration_s=duration_s, seed=seed, noise=False,
                   bias=False, quantize=False)
    seq = dataclasses.replace(seq, calib=dataclasses.replace(seq.calib,
                                                             distortion=np.zeros(4)))
    R, v = seq.gt.R_WB, seq.gt.v_WB
    w = so3.log(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / DT
    a = np.einsum("nji,nj->ni", R[:-1], np.diff(v, axis=0) / DT - [0.0, 0.0, -GRAVITY_MPS2])
    u = np.r_[np.c_[w, a], np.c_[w, a][-1:]]
    sd = np.r_[np.full(3, seq.noise.gyro_noise), np.full(3, seq.noise.accel_noise)]
    u = u + sd / np.sqrt(DT) * np.random.default_rng(seed).standard_normal(u.shape)
    seq = dataclasses.replace(seq, imu=ImuSamples(seq.imu.t_ns, u[:, :3], u[:, 3:]))
    tracks = simulate_tracks(seq, seed=seed, config=SynthConfig(outlier_fraction=0.0))
    x0 = InitialState(int(seq.imu.t_ns[0]), R[0], v[0], seq.gt.p_WB[0], np.zeros(6))
    return EstimationProblem(seq, bind_raw(seq.imu, seq.noise, "zoh"), tracks, x0,
                             from_mapping(EstimatorOptions, {"camera": {"sigma_px": sigma_px}}))


@pytest.fixture(scope="module")
def right():
    return run_estimators(zoh_problem(5.0, 1, 1.0), ("msckf", "batch"))


@pytest.fixture(scope="module")
def planted():
    """Pixel noise 3x what the estimators are told (1 px against 1/3 px)."""
    return run_estimators(zoh_problem(5.0, 1, 1.0 / 3.0), ("msckf", "batch"))


def test_factor_errors_dimensions_and_leverages():
    res, graph, est = optimize_batch(zoh_problem(4.0, 2, 1.0))
    fr = factor_residuals(graph, est)
    assert np.all(np.isfinite(fr.chi2)) and np.all(fr.chi2 >= 0)
    assert set(fr.kind) == {"imu", "bias", "vision", "prior", "rest"}
    assert np.all(fr.dim[fr.kind == "imu"] == 9) and np.all(fr.dim[fr.kind == "bias"] == 6)
    assert sorted(fr.dim[fr.kind == "prior"][:3]) == [3, 6, 6]  # pose, velocity, bias
    smart = [i for i in range(graph.size()) if fr.kind[i] == "vision" and fr.used[i]]
    assert len(smart) > 50
    # A smart factor of m observations keeps 2m - 3 rows (its landmark eliminated).
    assert all(fr.dim[i] == 2 * len(graph.at(i).keys()) - 3 for i in smart)
    # Leverages: within [0, d_i], summing to the number of variables (full rank).
    assert np.all(fr.leverage >= -1e-9) and np.all(fr.leverage <= fr.dim + 1e-9)
    assert fr.leverage.sum() == pytest.approx(est.dim(), abs=1e-6)
    # The same leverages from GTSAM's own joint marginals (Bayes tree, not our inverse).
    np.testing.assert_allclose(factor_residuals(graph, est, dense_max=0).leverage,
                               fr.leverage, atol=1e-6)


def by(entries, name):
    return next(e for e in entries if e["estimator"] == name)


def test_right_noise_claims_hold(right):
    b = by(right, "batch")["factors"]
    assert b["imu"]["verdict"] == "HOLDS" and b["bias"]["verdict"] == "HOLDS"
    # The smart factors' own triangulation leaves a tail (a few tracks far above their
    # quantile, at the true poses too), so the sum fails; the median shows the scale.
    assert 0.8 < b["vision"]["median_ratio"] < 1.25
    m = by(right, "msckf")["msckf"]
    assert m["accepted"]["verdict"] == "HOLDS" and m["all_tested"]["verdict"] == "HOLDS"
    # 5 % rejected by a consistent filter; binomial 99.9 % band for the features tested.
    n = m["all_tested"]["n"]
    lo, hi = sps.binom.ppf([0.0005, 0.9995], n, 0.05) / n
    assert lo <= m["rejected_fraction"] <= hi
    assert m["exceedances"]["verdict"] == "HOLDS"


def test_planted_pixel_noise_reads_overconfident(right, planted):
    v_ok, v = by(right, "batch")["factors"]["vision"], by(planted, "batch")["factors"]["vision"]
    assert v["verdict"] == "FAILS (overconfident)"
    # 3x the pixel noise is 9x the chi2 (the estimate moves a little with the weights).
    assert 6.0 < v["median_ratio"] / v_ok["median_ratio"] < 10.0
    m = by(planted, "msckf")["msckf"]
    # The gate rejects nearly all features, so few accepted ones are left to test.
    assert m["rejected_fraction"] > 0.5
    assert m["exceedances"]["verdict"] == m["all_tested"]["verdict"] == "FAILS (overconfident)"


def test_gated_mean_matches_truncated_chi2_draws():
    rng = np.random.default_rng(0)
    dof = rng.integers(3, 20, 20000)
    x = rng.chisquare(dof)
    keep = x <= sps.chi2.ppf(0.95, dof)
    ok = gated(x[keep], dof[keep])
    assert ok["verdict"] == "HOLDS" and abs(ok["chi2_per_dof"] - 1) < 0.01
    # Noise 20 % larger than claimed, then gated: the kept ones sit higher.
    y = 1.2 ** 2 * x
    keep = y <= sps.chi2.ppf(0.95, dof)
    assert gated(y[keep], dof[keep])["verdict"] == "FAILS (overconfident)"
    assert pooled(x, dof)["verdict"] == "HOLDS"
    assert pooled(0.8 * x, dof)["verdict"] == "FAILS (conservative)"
    assert pooled(x, dof)["frac_above_q95"] == pytest.approx(0.05, abs=0.005)


def test_cli_refuses_an_unknown_estimator_and_a_shared_track_file(tmp_path, capsys):
    data = tmp_path / "seq"
    simulate(data, duration_s=3.0, seed=1)
    args = ["diagnose", "--data", str(data), "--out", str(tmp_path / "o"), "--vision"]
    assert main(args + ["simulate", "--estimators", "msckf,kalman"]) == 2
    assert "kalman" in capsys.readouterr().err
    assert main(args + ["tracks:x.npz", "--data", str(data), str(data)]) == 2
    assert "one --data" in capsys.readouterr().err
