"""LearnedImuFactor / NeuralBiasFactor with a non-zero bias ODE and per-sample noise.

The ODE is the closed-form linear decay ``f = -b / tau`` (Euler: ``Phi`` is
``(1 - dt/tau)^n``), on real EuRoC V1_02 IMU samples.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from lbdu_gtsam.factors.interval import ImuInterval
from lbdu_gtsam.factors.learned_imu import learned_imu_factor
from lbdu_gtsam.factors.neural_bias import neural_bias_factor
from lbdu_gtsam.factors.preintegration import imu_segments, to_gtsam_bias, to_gtsam_order
from lbdu_gtsam.imu_model import BoundImuModel, fixed_noise_psd
from lbdu_gtsam.io.asl import load_sequence

TAU_S = 0.5


class DecayBias:
    def step(self, k, b, dt):
        return b - dt * b / TAU_S, -np.eye(6) / TAU_S


@pytest.fixture(scope="module")
def seq(euroc_root):
    return load_sequence(euroc_root / "V1_02_medium")


@pytest.fixture(scope="module")
def model(seq):
    walk = np.r_[np.full(3, seq.noise.gyro_walk ** 2), np.full(3, seq.noise.accel_walk ** 2)]
    return BoundImuModel(seq.imu, DecayBias(), fixed_noise_psd(seq.noise, len(seq.imu)), walk)


@pytest.fixture(scope="module")
def stamps(seq):
    t = seq.cam_t_ns[seq.cam_t_ns > seq.gt.t_ns[0] + int(5e9)]
    return int(t[0]), int(t[2])  # 100 ms: 20 samples


B0 = np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.15])  # [b_g rad/s, b_a m/s^2]


def gt_values(seq, t_i, t_j, b_i, b_j):
    gt = seq.gt.interpolate(np.array([t_i, t_j]))
    v = gtsam.Values()
    for n, b in enumerate((b_i, b_j)):
        v.insert(X(n), gtsam.Pose3(gtsam.Rot3(gt.R_WB[n]), gt.p_WB[n]))
        v.insert(V(n), gt.v_WB[n])
        v.insert(B(n), to_gtsam_bias(b))
    return v


def test_segments_cover_interval_with_zero_order_hold(seq):
    t = seq.imu.t_ns
    t_i, t_j = int(t[100]) + 1_000_000, int(t[110]) + 2_000_000  # off-sample stamps
    seg = imu_segments(t, t_i, t_j)
    assert seg.k_i == 100 and seg.k_j == 110
    assert seg.k[0] == 100 and seg.k[-1] == 110
    assert seg.duration_s == pytest.approx((t_j - t_i) * 1e-9, abs=1e-15)
    assert seg.dt_s[0] == pytest.approx((t[101] - t_i) * 1e-9)


def test_bias_factor_closed_form(seq, model, stamps):
    iv = ImuInterval(model, *stamps, B0, reroll_threshold=None)
    n = iv.seg.k_j - iv.seg.k_i
    decay = np.prod(1 - np.diff(seq.imu.t_ns[iv.seg.k_i:iv.seg.k_j + 1]) * 1e-9 / TAU_S)
    assert n == 20
    assert np.allclose(iv.Phi, decay * np.eye(6), atol=1e-15)
    # The ODE is linear, so the first-order rollout is exact for any move of B_i.
    b_i = B0 + 0.05
    f = neural_bias_factor(iv, B(0), B(1))
    v = gt_values(seq, *stamps, b_i, np.zeros(6))
    e = f.unwhitenedError(v)
    assert np.allclose(e, to_gtsam_order(-decay * b_i), atol=1e-12)
    A = np.linalg.solve(f.noiseModel().R(), f.linearize(v).jacobian()[0])
    assert np.allclose(A, np.hstack([-decay * np.eye(6), np.eye(6)]), atol=1e-12)
    walk = to_gtsam_order(model.bias_walk_psd) * (stamps[1] - stamps[0]) * 1e-9
    assert np.allclose(np.diag(np.linalg.inv(f.noiseModel().R()) ** 2), walk, rtol=1e-12)


def test_first_order_bias_correction_tracks_rerollout(seq, model, stamps):
    """For a small move of B_i the chained correction ``J Phi_bar d`` matches a fresh
    rollout from the moved bias to within the stated approximation (``T |F| / 6`` =
    3.3 % of the change here) and much better than GTSAM's unchained ``J d``."""
    d = np.r_[np.full(3, 1e-3), np.full(3, 1e-2)]
    v = gt_values(seq, *stamps, B0 + d, B0)
    fresh = ImuInterval(model, *stamps, B0 + d, reroll_threshold=None)
    e_fresh = learned_imu_factor(fresh, X(0), V(0), X(1), V(1), B(0)).unwhitenedError(v)
    iv = ImuInterval(model, *stamps, B0, reroll_threshold=None)
    f = learned_imu_factor(iv, X(0), V(0), X(1), V(1), B(0))
    change = np.abs(f.unwhitenedError(gt_values(seq, *stamps, B0, B0)) - e_fresh).max()
    chained = np.abs(f.unwhitenedError(v) - e_fresh).max()
    iv.Phi_bar = np.eye(6)  # what a constant-bias factor would do
    unchained = np.abs(f.unwhitenedError(v) - e_fresh).max()
    assert chained < change * 0.033
    assert unchained > 5 * chained


def test_reroll_when_bias_moves_past_threshold(seq, model, stamps):
    iv = ImuInterval(model, *stamps, B0, reroll_threshold=(2e-3, 2e-2))
    f = learned_imu_factor(iv, X(0), V(0), X(1), V(1), B(0))
    small = B0 + 1e-3 * np.r_[1, 1, 1, 0, 0, 0]
    f.unwhitenedError(gt_values(seq, *stamps, small, B0))
    assert iv.n_rolls == 1
    big = B0 + np.r_[0, 0, 0, 0.05, 0, 0]
    v = gt_values(seq, *stamps, big, B0)
    e = f.unwhitenedError(v)
    assert iv.n_rolls == 2 and np.allclose(iv.b_lin, to_gtsam_order(big))
    fresh = ImuInterval(model, *stamps, big, reroll_threshold=None)
    assert np.allclose(e, learned_imu_factor(fresh, X(0), V(0), X(1), V(1), B(0))
                       .unwhitenedError(v), atol=1e-14)


def perturb(values, key, d):
    out = gtsam.Values(values)
    kind = chr(gtsam.Symbol(key).chr())
    if kind == "x":
        out.update(key, values.atPose3(key).retract(d))
    elif kind == "v":
        out.update(key, values.atVector(key) + d)
    else:
        b = values.atConstantBias(key).vector() + d
        out.update(key, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
    return out


def test_jacobians_match_numerical(seq, model, stamps):
    iv = ImuInterval(model, *stamps, B0, reroll_threshold=None)
    v = gt_values(seq, *stamps, B0 + 1e-3, B0)
    for f in (learned_imu_factor(iv, X(0), V(0), X(1), V(1), B(0)),
              neural_bias_factor(iv, B(0), B(1))):
        A = np.linalg.solve(f.noiseModel().R(), f.linearize(v).jacobian()[0])
        cols, h = [], 1e-6
        for key in f.keys():
            dim = 3 if chr(gtsam.Symbol(key).chr()) == "v" else 6
            for d in np.eye(dim) * h:
                cols.append((f.unwhitenedError(perturb(v, key, d))
                             - f.unwhitenedError(perturb(v, key, -d))) / (2 * h))
        # The bias block is Phi_bar-chained: the numerical derivative of the
        # factor's own (first-order) residual, so it agrees to differencing error.
        assert np.allclose(A, np.column_stack(cols), atol=1e-7)


def test_per_sample_noise_reaches_the_factor(seq, stamps):
    """Covariance is linear in the per-sample densities: the factor's covariance with
    densities on the first half plus that with densities on the second half equals the
    full one, and each half alone is different from it (every sample counts)."""
    psd = fixed_noise_psd(seq.noise, len(seq.imu))
    walk = np.ones(6)
    seg = imu_segments(seq.imu.t_ns, *stamps)
    half = seg.k[len(seg.k) // 2]
    first, second = psd.copy(), psd.copy()
    first[half:] = 0.0
    second[:half] = 0.0

    def cov(p):
        return ImuInterval(BoundImuModel(seq.imu, DecayBias(), p, walk), *stamps, B0).imu_cov

    full = cov(psd)
    assert np.allclose(cov(first) + cov(second), full, rtol=1e-9, atol=1e-20)
    assert np.allclose(cov(3.0 * psd), 3.0 * full, rtol=1e-12, atol=1e-20)
    assert not np.allclose(cov(first), full, rtol=0.1)
