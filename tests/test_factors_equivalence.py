"""With a zero bias ODE and fixed noise, LearnedImuFactor + NeuralBiasFactor are
GTSAM's native IMU factors, on real EuRoC V1_02 IMU data and ground truth.

What "same" means:
- ``ImuFactor + BetweenFactorConstantBias`` (bias-walk noise ``psd * dt``) is the
  exact native twin of the pair: same residuals, Jacobians and noise models, so
  the same optimum up to round-off (1e-9).
- ``CombinedImuFactor`` has the same residuals and Jacobians (its bias block is
  ``b_i - b_j``, the pair's ``b_j - b_i``: equal up to that sign), but one 15x15
  covariance: the bias walk inside the interval also inflates the nav blocks and
  correlates them with the bias residual. Its optimum therefore differs by the
  effect of that weighting only: about 1e-7 here, bounded at 1e-5 (m, rad, m/s).

Both integration schemes: the native factors are fed each step's input written out
here with GTSAM's own ``Rot3.Expmap`` (zero-order hold: sample ``k``; midpoint: the
mean of samples ``k``, ``k+1`` about the bias, the accel ``k+1`` turned by the step).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from lbdu_gtsam.factors.interval import ImuInterval
from lbdu_gtsam.factors.learned_imu import learned_imu_factor
from lbdu_gtsam.factors.neural_bias import neural_bias_factor
from lbdu_gtsam.factors.preintegration import to_gtsam_bias
from lbdu_gtsam.imu_model import bind_raw
from lbdu_gtsam.io.asl import load_sequence

N_KF = 21  # keyframes: 1 s of V1_02 at the 20 Hz camera stamps


@pytest.fixture(scope="module", params=["zoh", "midpoint"])
def setup(euroc_root, request):
    seq = load_sequence(euroc_root / "V1_02_medium")
    t = seq.cam_t_ns[seq.cam_t_ns > seq.gt.t_ns[0] + int(5e9)][:N_KF]
    gt = seq.gt.interpolate(t)
    b0 = np.r_[gt.b_g[0], gt.b_a[0]]
    model = bind_raw(seq.imu, seq.noise, request.param)
    # No re-roll: GTSAM's native factors never re-preintegrate either.
    ivs = [ImuInterval(model, t[i], t[i + 1], b0, reroll_threshold=None) for i in range(N_KF - 1)]
    return seq, gt, b0, ivs


def native_pim(seq, iv, b0, combined: bool):
    n = seq.noise
    if combined:
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
        p.setBiasOmegaCovariance(np.eye(3) * n.gyro_walk ** 2)
        p.setBiasAccCovariance(np.eye(3) * n.accel_walk ** 2)
    else:
        p = gtsam.PreintegrationParams.MakeSharedU(9.81)
    p.setGyroscopeCovariance(np.eye(3) * n.gyro_noise ** 2)
    p.setAccelerometerCovariance(np.eye(3) * n.accel_noise ** 2)
    p.setIntegrationCovariance(np.zeros((3, 3)))
    cls = gtsam.PreintegratedCombinedMeasurements if combined else gtsam.PreintegratedImuMeasurements
    pim = cls(p, to_gtsam_bias(b0))
    g, a = seq.imu.gyro_radps, seq.imu.accel_mps2
    for k, dt in zip(iv.seg.k, iv.seg.dt_s):
        if iv.model.integration == "zoh":
            pim.integrateMeasurement(a[k], g[k], float(dt))
            continue
        w = 0.5 * (g[k] + g[k + 1]) - b0[:3]
        acc = 0.5 * (a[k] - b0[3:] + gtsam.Rot3.Expmap(w * dt).matrix() @ (a[k + 1] - b0[3:]))
        pim.integrateMeasurement(acc + b0[3:], w + b0[:3], float(dt))
    return pim


def graphs(setup):
    """(learned pair, ImuFactor + Between, CombinedImuFactor) graphs over all intervals."""
    seq, gt, b0, ivs = setup
    ours, twin, comb = (gtsam.NonlinearFactorGraph() for _ in range(3))
    walk = np.r_[np.full(3, seq.noise.accel_walk ** 2), np.full(3, seq.noise.gyro_walk ** 2)]
    for i, iv in enumerate(ivs):
        j = i + 1
        ours.add(learned_imu_factor(iv, X(i), V(i), X(j), V(j), B(i)))
        ours.add(neural_bias_factor(iv, B(i), B(j)))
        twin.add(gtsam.ImuFactor(X(i), V(i), X(j), V(j), B(i), native_pim(seq, iv, b0, False)))
        twin.add(gtsam.BetweenFactorConstantBias(
            B(i), B(j), gtsam.imuBias.ConstantBias(),
            gtsam.noiseModel.Diagonal.Variances(walk * iv.seg.duration_s)))
        comb.add(gtsam.CombinedImuFactor(X(i), V(i), X(j), V(j), B(i), B(j),
                                         native_pim(seq, iv, b0, True)))
    return ours, twin, comb


def perturbed_values(gt, b0, rng):
    """Ground truth moved off the optimum (and the bias off its linearization point)."""
    v = gtsam.Values()
    for i in range(len(gt)):
        R = gtsam.Rot3(gt.R_WB[i]).retract(rng.normal(0, 0.01, 3))
        v.insert(X(i), gtsam.Pose3(R, gt.p_WB[i] + rng.normal(0, 0.02, 3)))
        v.insert(V(i), gt.v_WB[i] + rng.normal(0, 0.02, 3))
        v.insert(B(i), to_gtsam_bias(b0 + np.r_[rng.normal(0, 2e-3, 3), rng.normal(0, 2e-2, 3)]))
    return v


def raw_jacobian(factor, values):
    """Unwhitened Jacobian blocks: whitened ``A = R J``, so ``J = R^-1 A``."""
    A = np.linalg.solve(factor.noiseModel().R(), factor.linearize(values).jacobian()[0])
    dims = [3 if gtsam.Symbol(k).chr() == ord("v") else 6 for k in factor.keys()]
    return np.split(A, np.cumsum(dims)[:-1], axis=1)


def test_residuals_and_jacobians_match_native(setup):
    seq, gt, b0, ivs = setup
    values = perturbed_values(gt, b0, np.random.default_rng(0))
    ours, twin, comb = graphs(setup)
    for n in range(len(ivs)):
        imu, bias = ours.at(2 * n), ours.at(2 * n + 1)
        n_imu, n_bias, c = twin.at(2 * n), twin.at(2 * n + 1), comb.at(n)
        e_imu, e_bias = imu.unwhitenedError(values), bias.unwhitenedError(values)
        assert np.allclose(e_imu, n_imu.unwhitenedError(values), rtol=0, atol=1e-9)
        assert np.allclose(e_bias, n_bias.unwhitenedError(values), rtol=0, atol=1e-12)
        e_c = c.unwhitenedError(values)
        assert np.allclose(e_c[:9], e_imu, rtol=0, atol=1e-9)
        assert np.allclose(e_c[9:], -e_bias, rtol=0, atol=1e-12)  # Combined: b_i - b_j
        assert np.abs(e_imu).max() > 1e-3  # the perturbation is visible

        J, Jn = raw_jacobian(imu, values), raw_jacobian(n_imu, values)
        Jb, Jbn = raw_jacobian(bias, values), raw_jacobian(n_bias, values)
        Jc = raw_jacobian(c, values)  # keys X_i V_i X_j V_j B_i B_j
        for a, b in zip(J, Jn):
            assert np.allclose(a, b, rtol=0, atol=1e-9 * max(1.0, np.abs(b).max()))
        for a, b in zip(Jb, Jbn):
            assert np.allclose(a, b, rtol=0, atol=1e-12)
        for a, b in zip(J, Jc[:5]):
            assert np.allclose(a, b[:9], rtol=0, atol=1e-9 * max(1.0, np.abs(b).max()))
        assert np.allclose(Jb[0], -Jc[4][9:], atol=1e-12)
        assert np.allclose(Jb[1], -Jc[5][9:], atol=1e-12)
        # Same noise as the native twin.
        assert np.allclose(imu.noiseModel().R(), n_imu.noiseModel().R(), rtol=1e-9)
        assert np.allclose(bias.noiseModel().R(), n_bias.noiseModel().R(), rtol=1e-12)


def optimize(factors, gt, b0, values):
    g = gtsam.NonlinearFactorGraph(factors)
    g.add(gtsam.PriorFactorConstantBias(B(0), to_gtsam_bias(b0),
                                        gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.02), np.full(3, 2e-3)])))
    g.add(gtsam.PriorFactorVector(V(0), gt.v_WB[0], gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
    # Pose priors along the way stand in for vision (5 cm, 1 deg).
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.017), np.full(3, 0.05)])
    for i in range(0, len(gt), 4):
        g.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(gtsam.Rot3(gt.R_WB[i]), gt.p_WB[i]),
                                     pose_noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(50)
    return gtsam.LevenbergMarquardtOptimizer(g, values, params).optimize()


def state_diff(a, b, n):
    rot = max(np.linalg.norm(a.atPose3(X(i)).rotation().localCoordinates(b.atPose3(X(i)).rotation()))
              for i in range(n))
    pos = max(np.linalg.norm(a.atPose3(X(i)).translation() - b.atPose3(X(i)).translation())
              for i in range(n))
    vel = max(np.linalg.norm(a.atVector(V(i)) - b.atVector(V(i))) for i in range(n))
    bias = max(np.abs(a.atConstantBias(B(i)).vector() - b.atConstantBias(B(i)).vector()).max()
               for i in range(n))
    return rot, pos, vel, bias


def test_optimized_trajectory_matches_native(setup):
    seq, gt, b0, ivs = setup
    ours, twin, comb = graphs(setup)
    init = perturbed_values(gt, b0, np.random.default_rng(1))
    r_ours = optimize(ours, gt, b0, init)
    r_twin = optimize(twin, gt, b0, init)
    r_comb = optimize(comb, gt, b0, init)
    moved = state_diff(r_ours, init, N_KF)
    assert moved[1] > 1e-2  # the optimizer did work
    assert max(state_diff(r_ours, r_twin, N_KF)) < 1e-9
    rot, pos, vel, bias = state_diff(r_ours, r_comb, N_KF)
    assert max(rot, pos, vel, bias) < 1e-5
