"""The motion-dependence measures (:mod:`lbdu_gtsam.eval.motion`) against closed forms,
and the ``motion`` experiment end to end on simulated data."""

import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.eval import motion
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.sim.simulate import simulate


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    for name, seed in (("simA", 1), ("simB", 2)):
        simulate(root / name, duration_s=8.0, seed=seed)
    return root


def test_rank_correlation_of_a_monotone_output_is_one_and_of_noise_near_zero():
    rng = np.random.default_rng(0)
    t_ns = np.arange(20000) * 5_000_000                       # 100 s at 200 Hz
    feat = np.repeat(rng.uniform(0, 3, 100), 200)             # one level per 1 s window
    res = motion.rank_correlations({"log_psd_gyro": np.log1p(feat) * 2 - 5,
                                    "bias_rate_gyro": rng.normal(size=20000)},
                                   {"omega_radps": feat}, t_ns)
    assert res["rho_log_psd_gyro_omega_radps"] == pytest.approx(1.0)
    assert abs(res["rho_bias_rate_gyro_omega_radps"]) < 0.3
    # spread: std of the 1 s means of the log-density, which are 2 log1p(level) - 5.
    assert res["spread_log_psd_gyro"] == pytest.approx(np.std(2 * np.log1p(feat[::200])))


def test_pairwise_bias_change_zero_for_a_common_drift_sqrt2_for_independent_walks():
    rng = np.random.default_rng(1)
    t = np.arange(5000.0)
    drift = np.c_[t, -t, 2 * t, t, t, t] * 1e-6
    same = motion.pairwise_bias_change({"a": (t, drift), "b": (t, drift.copy())}, slice(0, 3))
    assert same[("a", "b")] == pytest.approx(0.0, abs=1e-12)
    walks = {k: (t, np.cumsum(rng.normal(size=(5000, 6)), 0)) for k in "abcdefgh"}
    ratios = list(motion.pairwise_bias_change(walks, slice(3, 6)).values())
    # E|x - y|^2 = 2 E|x|^2 for independent zero-mean walks of equal size: ratio sqrt(2).
    assert 1.0 < np.median(ratios) < 1.8


def test_linear_acceleration_matches_the_ground_truth_velocity_derivative(sim_root):
    seq = load_sequence(sim_root / "simA")
    feats = motion.motion_features(seq)
    t = seq.imu.t_ns
    g = seq.gt.interpolate(t, strict=False)
    a_W = np.gradient(g.v_WB, t * 1e-9, axis=0)               # an independent path
    ref = motion.window_means(np.linalg.norm(a_W, axis=1), t)[1:-1]
    ours = motion.window_means(feats["lin_acc_mps2"], t)[1:-1]
    ok = np.isfinite(ref) & np.isfinite(ours)
    assert ok.sum() >= 5
    # Window means: the accelerometer's bias and noise stay (about 0.1 m/s^2 here).
    assert np.max(np.abs(ours[ok] - ref[ok])) < 0.3
    covered = np.isfinite(g.p_WB).all(1)
    assert all(np.isfinite(v[covered]).all() for v in feats.values())


def test_motion_experiment_writes_the_three_tables(sim_root, tmp_path):
    from lbdu_gtsam.model_dir import save_model
    from lbdu_gtsam.models import ImuModel, ModelConfig

    import torch
    torch.manual_seed(0)
    n = load_sequence(sim_root / "simA").noise
    psd0 = np.log(np.r_[np.full(3, n.gyro_noise ** 2), np.full(3, n.accel_noise ** 2)])
    m = save_model(ImuModel(ModelConfig(dataset="sim", width=8, noise_hidden=4,
                                        noise_log_psd0=psd0.tolist())), tmp_path / "m")
    out = tmp_path / "exp"
    assert main(["experiment", "motion", "--data", str(sim_root), "--model", str(m),
                 "--sequences", "simA,simB", "--out", str(out)]) == 0
    md = (out / "tables.md").read_text()
    assert "rank correlation of the bias ODE's rate" in md and "| simA / simB |" in md
    assert "spread log q_g" in md
