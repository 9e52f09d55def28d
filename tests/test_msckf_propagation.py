"""MSCKF propagation against GTSAM's preintegration, scipy's expm and numeric Jacobians."""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.linalg import expm

from lbdu_gtsam import so3
from lbdu_gtsam.msckf.propagation import (error_dynamics, integrate_nav, process_noise,
                                          transition)
from lbdu_gtsam.types import GRAVITY_MPS2


def _inputs(rng, n=200):
    w = rng.normal(0, 0.5, (n, 3))
    a = rng.normal(0, 2.0, (n, 3)) + [0, 0, GRAVITY_MPS2]
    dt = np.full(n, 0.005)
    return w, a, dt


def test_mean_matches_gtsam_preintegration_predict():
    rng = np.random.default_rng(0)
    w, a, dt = _inputs(rng)
    R0, v0, p0 = so3.exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3)
    R, v, p = integrate_nav(R0, v0, p0, w, a, dt)

    params = gtsam.PreintegrationParams.MakeSharedU(GRAVITY_MPS2)
    params.setGyroscopeCovariance(np.eye(3) * 1e-8)
    params.setAccelerometerCovariance(np.eye(3) * 1e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for wk, ak, dk in zip(w, a, dt):
        pim.integrateMeasurement(ak, wk, dk)
    nav = pim.predict(gtsam.NavState(gtsam.Rot3(R0), gtsam.Point3(*p0), v0),
                      gtsam.imuBias.ConstantBias())
    # GTSAM 4.3 preintegrates in the tangent space, which differs from the exact
    # product of Exp at O(dt^2): ~4e-6 after this 1 s of 0.9 rad/s rotation.
    np.testing.assert_allclose(R[-1], nav.attitude().matrix(), atol=2e-5)
    np.testing.assert_allclose(v[-1], nav.velocity(), atol=2e-5)
    np.testing.assert_allclose(p[-1], nav.position(), atol=2e-5)
    # The rotation chain itself is GTSAM's Rot3 composition, to round-off.
    R_g = gtsam.Rot3(R0)
    for wk, dk in zip(w, dt):
        R_g = R_g.compose(gtsam.Rot3.Expmap(wk * dk))
    np.testing.assert_allclose(R[-1], R_g.matrix(), atol=1e-12)


def test_transition_matches_expm_of_the_error_dynamics():
    rng = np.random.default_rng(1)
    w, a, dt = _inputs(rng, 20)
    R = so3.exp(rng.normal(size=(20, 3)))
    F_bb = rng.normal(0, 0.5, (20, 6, 6))   # a learned df/db, cross terms included
    Phi = transition(R, w, a, F_bb, dt)
    F = error_dynamics(R, w, a, F_bb)
    for j in range(20):
        ref = expm(F[j] * dt[j])
        # Third-order remainder, largest in the velocity-bias blocks: |a| dt^3 / 6 ~ 2e-7.
        np.testing.assert_allclose(Phi[j], ref, atol=1e-6)
    # Rotation block exactly Exp(w dt)^T, bias block the 2nd-order series of expm.
    np.testing.assert_allclose(Phi[0, :3, :3], so3.exp(w[0] * dt[0]).T, atol=1e-15)


def test_transition_is_the_jacobian_of_the_discrete_step_to_first_order():
    rng = np.random.default_rng(2)
    R0, v0, p0 = so3.exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3)
    wm, am = rng.normal(size=(1, 3)), rng.normal(size=(1, 3)) * 3
    b = rng.normal(size=6) * 0.1
    dt = np.array([0.005])

    def step(dx):
        Rn, vn, pn = integrate_nav(R0 @ so3.exp(dx[:3]), v0 + dx[3:6], p0 + dx[6:9], wm - (b + dx[9:])[:3],
                                   am - (b + dx[9:])[3:], dt)
        return Rn[-1], vn[-1], pn[-1]

    Rn, vn, pn = step(np.zeros(15))
    J = np.zeros((9, 15))
    for j in range(15):
        d = np.zeros(15)
        d[j] = 1e-7
        R1, v1, p1 = step(d)
        J[:, j] = np.r_[so3.log(Rn.T @ R1), v1 - vn, p1 - pn] / 1e-7
    Phi = transition(R0[None], wm - b[:3], am - b[3:], np.zeros((1, 6, 6)), dt)[0]
    # The two differ by second-order terms (|w||a| dt^2 ~ 1e-4), not first-order ones.
    np.testing.assert_allclose(Phi[:9], J, atol=2e-4)


def test_process_noise_is_G_Qc_Gt_dt():
    rng = np.random.default_rng(3)
    R = so3.exp(rng.normal(size=(4, 3)))
    psd = rng.uniform(1e-8, 1e-4, (4, 6))   # per-axis learned densities
    walk = rng.uniform(1e-10, 1e-6, 6)
    dt = np.full(4, 0.005)
    Q = process_noise(R, psd, walk, dt)
    for j in range(4):
        G = np.zeros((15, 12))
        G[0:3, 0:3] = -np.eye(3)
        G[3:6, 3:6] = -R[j]
        G[9:15, 6:12] = np.eye(6)
        Qc = np.diag(np.r_[psd[j], walk])
        np.testing.assert_allclose(Q[j], G @ Qc @ G.T * dt[j], rtol=1e-12, atol=1e-20)
