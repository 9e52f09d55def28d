"""Torch preintegration against GTSAM 4.3 on real EuRoC windows, and closed forms.

``gtsam.PreintegratedImuMeasurementsManifold`` integrates with the same exact
on-manifold recursion as the paper's eq. 11 (``NavState.update``), so deltas and
the factor covariance must agree to round-off. The default pip class
(``PreintegratedImuMeasurements``) is the tangent scheme
(``theta += J_r^-1(theta) w dt``); against it the tests check that the scheme
difference is small and halves when the step halves.
"""

import numpy as np
import pytest
import torch

from lbdu_gtsam import so3
from lbdu_gtsam.preintegration import Preintegrated, predict, preintegrate

gtsam = pytest.importorskip("gtsam")
torch.set_num_threads(1)
SIG_G, SIG_A = 1.7e-4, 2.0e-3
BIAS_G, BIAS_A = np.array([-0.002, 0.021, 0.077]), np.array([-0.03, 0.14, 0.06])


@pytest.fixture(scope="module")
def imu(euroc_root):
    d = np.loadtxt(euroc_root / "V1_02_medium/mav0/imu0/data.csv", delimiter=",", skiprows=1)
    t = (d[:, 0].astype(np.int64) - np.int64(d[0, 0])).astype(float) * 1e-9
    return np.diff(t), d[:, 1:4], d[:, 4:7]


def _window(imu, k0, n, split=1):
    dt, w, a = imu
    dts, ws, as_ = (np.repeat(x[k0:k0 + n], split, axis=0) for x in (dt, w, a))
    return dts / split, ws - BIAS_G, as_ - BIAS_A


def _gtsam_pim(dt, w, a, cls=gtsam.PreintegratedImuMeasurements):
    p = gtsam.PreintegrationParams.MakeSharedU(9.81)
    p.setIntegrationCovariance(np.zeros((3, 3)))
    p.setGyroscopeCovariance(SIG_G ** 2 * np.eye(3))
    p.setAccelerometerCovariance(SIG_A ** 2 * np.eye(3))
    pim = cls(p, gtsam.imuBias.ConstantBias(BIAS_A, BIAS_G))
    for h, wk, ak in zip(dt, w + BIAS_G, a + BIAS_A):
        pim.integrateMeasurement(ak, wk, h)
    return pim


def _ours(dt, w, a, cov=True):
    T = torch.float64
    psd = torch.tensor([SIG_G ** 2] * 3 + [SIG_A ** 2] * 3, dtype=T).expand(len(dt), 6)
    return preintegrate(torch.as_tensor(w, dtype=T), torch.as_tensor(a, dtype=T),
                        torch.as_tensor(dt, dtype=T), psd if cov else None)


@pytest.mark.parametrize("k0,n", [(3000, 200), (6000, 400), (9000, 300)])
def test_exact_composition_matches_navstate_retract(imu, k0, n):
    dt, w, a = _window(imu, k0, n)
    x = gtsam.NavState()
    for h, wk, ak in zip(dt, w, a):
        # body-frame increment [dR, dP, dV] of one step (NavState.retract: R Exp, p + R dP, v + R dV)
        x = x.retract(np.r_[wk * h, x.velocity() @ x.attitude().matrix() * h + 0.5 * ak * h * h,
                            ak * h])
    pre = _ours(dt, w, a, cov=False)
    np.testing.assert_allclose(pre.dR[-1].numpy(), x.attitude().matrix(), atol=1e-12)
    np.testing.assert_allclose(pre.dv[-1].numpy(), x.velocity(), atol=1e-12)
    np.testing.assert_allclose(pre.dp[-1].numpy(), x.position(), atol=1e-12)


# Sigma is [phi, v, p] in the start frame; GTSAM orders [rot, pos, vel].
PERM = [0, 1, 2, 6, 7, 8, 3, 4, 5]


def _residual_cov(pre):
    """Our Sigma mapped to GTSAM's factor error: pos/vel expressed in the end frame j."""
    dR, Z = pre.dR[-1].numpy(), np.zeros((3, 3))
    T1 = np.block([[np.eye(3), Z, Z], [Z, dR.T, Z], [Z, Z, dR.T]])
    return T1 @ pre.cov[-1].numpy()[np.ix_(PERM, PERM)] @ T1.T


@pytest.mark.parametrize("k0,n", [(3000, 16), (3000, 200), (6000, 400), (9000, 300)])
def test_deltas_and_covariance_match_gtsam_manifold_preintegration(imu, k0, n):
    dt, w, a = _window(imu, k0, n)
    pim = _gtsam_pim(dt, w, a, gtsam.PreintegratedImuMeasurementsManifold)
    pre = _ours(dt, w, a)
    np.testing.assert_allclose(pre.dR[-1].numpy(), pim.deltaRij().matrix(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(pre.dv[-1].numpy(), pim.deltaVij(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(pre.dp[-1].numpy(), pim.deltaPij(), rtol=0, atol=1e-9)
    S, G = _residual_cov(pre), pim.residualCovariance()
    assert np.abs(G - S).max() / np.abs(G).max() < 1e-6
    # the frame change matters: the untransformed Sigma is not GTSAM's matrix
    S_raw = pre.cov[-1].numpy()[np.ix_(PERM, PERM)]
    assert n < 100 or np.abs(G - S_raw).max() / np.abs(G).max() > 1e-3


@pytest.mark.parametrize("k0,n", [(3000, 200), (6000, 400), (9000, 300)])
def test_deltas_and_covariance_against_gtsam_tangent_scheme(imu, k0, n):
    diffs = []
    for split in (1, 2):
        dt, w, a = _window(imu, k0, n, split)
        pim, pre = _gtsam_pim(dt, w, a), _ours(dt, w, a)
        dR = pre.dR[-1].numpy()
        d = [np.abs(pim.deltaRij().matrix() - dR).max(),
             np.abs(pim.deltaVij() - pre.dv[-1].numpy()).max(),
             np.abs(pim.deltaPij() - pre.dp[-1].numpy()).max()]
        assert max(d) < 3e-3, d  # measured up to 1.4e-3 (V1_02, 2 s, fast turns)
        S = pre.cov[-1].numpy()[np.ix_(PERM, PERM)]
        Z = np.zeros((3, 3))
        r1 = np.abs(pim.residualCovariance() - _residual_cov(pre)).max() / np.abs(S).max()
        # preintMeasCov: covariance of the tangent vector theta = J_r(theta)^-1 dphi.
        Jinv = np.linalg.inv(so3.right_jacobian(pim.preintegrated()[:3]))
        T2 = np.block([[Jinv, Z, Z], [Z, np.eye(3), Z], [Z, Z, np.eye(3)]])
        r2 = np.abs(pim.preintMeasCov() - T2 @ S @ T2.T).max() / np.abs(S).max()
        assert r1 < 3e-3 and r2 < 3e-3, (r1, r2)
        # untransformed, neither GTSAM matrix is Sigma: the frame change matters
        assert np.abs(pim.residualCovariance() - S).max() / np.abs(S).max() > 1e-3
        diffs.append((max(d), r1))
    # the remaining differences are the tangent scheme's O(dt) term: halving dt halves them
    for j in range(2):
        assert 0.35 < diffs[1][j] / diffs[0][j] < 0.65, diffs


def test_predict_matches_gtsam_predict_and_closed_forms(imu):
    dt, w, a = _window(imu, 5000, 300)
    pim = _gtsam_pim(dt, w, a)
    R0 = so3.exp(np.array([0.1, -0.4, 2.0]))
    v0, p0 = np.array([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 3.0])
    x = pim.predict(gtsam.NavState(gtsam.Rot3(R0), p0, v0), gtsam.imuBias.ConstantBias(BIAS_A, BIAS_G))
    T = torch.float64
    # the world composition (with gravity) applied to GTSAM's own deltas gives its prediction
    g_pre = Preintegrated(torch.as_tensor(pim.deltaRij().matrix(), dtype=T)[None],
                          torch.as_tensor(pim.deltaVij(), dtype=T)[None],
                          torch.as_tensor(pim.deltaPij(), dtype=T)[None],
                          torch.tensor([pim.deltaTij()], dtype=T))
    R, v, p = predict(torch.as_tensor(R0, dtype=T), torch.as_tensor(v0, dtype=T),
                      torch.as_tensor(p0, dtype=T), g_pre)
    np.testing.assert_allclose(R[-1].numpy(), x.attitude().matrix(), atol=1e-12)
    np.testing.assert_allclose(v[-1].numpy(), x.velocity(), atol=1e-12)
    np.testing.assert_allclose(p[-1].numpy(), x.position(), atol=1e-12)
    # at rest (a = R^T [0,0,g], w = 0) the world state must not move
    n, h = 50, 0.005
    a_rest = np.tile(R0.T @ np.array([0.0, 0.0, 9.81]), (n, 1))
    pre = preintegrate(torch.zeros(n, 3, dtype=T), torch.as_tensor(a_rest, dtype=T),
                       torch.full((n,), h, dtype=T))
    R, v, p = predict(torch.as_tensor(R0, dtype=T), torch.zeros(3, dtype=T),
                      torch.as_tensor(p0, dtype=T), pre)
    np.testing.assert_allclose(v.numpy(), 0.0, atol=1e-13)
    np.testing.assert_allclose(p.numpy(), np.tile(p0, (n + 1, 1)), atol=1e-13)
    # constant rate: dR = Exp(w t) at every sample
    wc = np.array([0.3, -0.5, 1.1])
    pre = preintegrate(torch.as_tensor(np.tile(wc, (n, 1)), dtype=T), torch.zeros(n, 3, dtype=T),
                       torch.full((n,), h, dtype=T))
    np.testing.assert_allclose(pre.dR.numpy(), so3.exp(np.arange(n + 1)[:, None] * h * wc), atol=1e-13)


def test_batched_float32_and_gradients_flow():
    g = torch.Generator().manual_seed(0)
    w = (0.5 * torch.randn(4, 16, 3, generator=g)).requires_grad_(True)
    a = torch.randn(4, 16, 3, generator=g) + torch.tensor([0, 0, 9.81])
    psd = torch.full((4, 16, 6), 1e-6).requires_grad_(True)
    pre = preintegrate(w, a, torch.full((16,), 0.005), psd)
    assert pre.dR.shape == (4, 17, 3, 3) and pre.cov.shape == (4, 17, 9, 9)
    assert pre.dR.dtype == torch.float32
    (pre.dp.sum() + pre.cov.diagonal(dim1=-2, dim2=-1).sum()).backward()
    assert torch.isfinite(w.grad).all() and torch.isfinite(psd.grad).all() and psd.grad.abs().sum() > 0
    # each batch row equals its own unbatched run
    one = preintegrate(w[2].detach(), a[2], torch.full((16,), 0.005), psd[2].detach())
    torch.testing.assert_close(one.cov, pre.cov[2].detach())
