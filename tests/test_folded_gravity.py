"""A model's folded ``gravity_magnitude`` reaches both estimators and training: the
MSCKF's propagation, every IMU factor of the smoother and the training losses integrate
with it (closed form: a body at rest whose accelerometer reads the local gravity does not
move; the Linear fit recovers a planted accel offset under the local gravity)."""

import dataclasses

import gtsam
import numpy as np
import pytest
import torch

from lbdu_gtsam.fixed_calibration import GRAVITY_TERM, FixedCalibration, FoldedEffect
from lbdu_gtsam.imu_model import bind_raw
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.msckf.propagation import gravity_W, integrate_nav
from lbdu_gtsam.preintegration import predict, preintegrate
from lbdu_gtsam.smoother.graph import GraphOptions, ImuLink
from lbdu_gtsam.training import losses
from lbdu_gtsam.training.data import TrainSeq
from lbdu_gtsam.training.trainer import fit_linear, make_chunks
from lbdu_gtsam.types import EUROC_NOISE, GRAVITY_MPS2, ImuSamples

G_LOCAL = GRAVITY_MPS2 + 0.5   # m/s^2, as a folded gravity_magnitude of +0.5


def _at_rest(duration_s: float = 2.0) -> ImuSamples:
    n = int(duration_s * 200) + 1
    t_ns = np.arange(n, dtype=np.int64) * 5_000_000
    return ImuSamples(t_ns, np.zeros((n, 3)), np.tile([0.0, 0.0, G_LOCAL], (n, 1)))


def test_msckf_propagation_at_rest_stays_put_with_the_local_gravity():
    imu = _at_rest()
    h = np.diff(imu.t_ns) * 1e-9
    w, a = imu.gyro_radps[:-1], imu.accel_mps2[:-1]
    _, v, p = integrate_nav(np.eye(3), np.zeros(3), np.zeros(3), w, a, h, g_W=gravity_W(G_LOCAL))
    assert np.abs(v).max() < 1e-12 and np.abs(p).max() < 1e-12
    _, v, p = integrate_nav(np.eye(3), np.zeros(3), np.zeros(3), w, a, h)   # 9.81: drifts
    assert p[-1, 2] == pytest.approx(0.5 * 0.5 * 2.0 ** 2, rel=1e-9)


@pytest.mark.parametrize("mode", ["learned", "native", "combined"])
def test_every_smoother_imu_factor_predicts_rest_with_the_local_gravity(mode):
    model = dataclasses.replace(bind_raw(_at_rest(), EUROC_NOISE), gravity_mps2=G_LOCAL)
    link = ImuLink(model, mode, GraphOptions(), 0, 2_000_000_000, 1, np.zeros(6))
    nav, _ = link.predict(gtsam.NavState(gtsam.Rot3(), np.zeros(3), np.zeros(3)),
                          gtsam.imuBias.ConstantBias())
    assert np.abs(nav.position()).max() < 1e-9 and np.abs(nav.velocity()).max() < 1e-9
    held, _ = link.predict_held_bias(gtsam.NavState(gtsam.Rot3(), np.zeros(3), np.zeros(3)),
                                     gtsam.imuBias.ConstantBias())
    assert np.abs(held.position()).max() < 1e-9


def test_training_residuals_at_rest_vanish_with_the_local_gravity():
    """A level body at rest reading the local gravity: zero window residuals with the
    model's gravity; with 9.81 the missing 0.5 m/s^2 integrates to ``e_v = 0.5 t`` and
    ``e_p = 0.25 t^2``."""
    imu = _at_rest(0.2)
    T = torch.float64
    w = torch.as_tensor(imu.gyro_radps[None, :-1])
    a = torch.as_tensor(imu.accel_mps2[None, :-1])
    dt = torch.full((1, 40), 0.005, dtype=T)
    R = torch.eye(3, dtype=T).expand(1, 41, 3, 3)
    zero = torch.zeros(1, 41, 3, dtype=T)
    _, e_v, e_p, _ = losses.window_residuals(w, a, dt, R, zero, zero, 40, gravity_mps2=G_LOCAL)
    assert e_v.abs().max() < 1e-12 and e_p.abs().max() < 1e-12
    _, e_v, e_p, _ = losses.window_residuals(w, a, dt, R, zero, zero, 40)     # 9.81
    assert float(e_v[0, -1, 2]) == pytest.approx(0.5 * 0.2, rel=1e-9)
    assert float(e_p[0, -1, 2]) == pytest.approx(0.5 * 0.5 * 0.2 ** 2, rel=1e-9)


def _local_gravity_seq() -> tuple[TrainSeq, np.ndarray]:
    """A moving IMU under the local gravity whose accelerometer reads the specific force
    plus an offset ``c_a``; GT integrated with that gravity."""
    n, dt = 801, 0.005
    tk = np.arange(n) * dt
    w = np.c_[0.8 * np.sin(1.3 * tk), 0.6 * np.cos(0.7 * tk + 1), 0.5 * np.sin(2.1 * tk + 2)]
    f = np.c_[np.sin(0.9 * tk), np.cos(1.7 * tk), 0.5 * np.sin(0.5 * tk)] + [0, 0, G_LOCAL]
    T = torch.float64
    R, v, p = predict(torch.eye(3, dtype=T), torch.zeros(3, dtype=T), torch.zeros(3, dtype=T),
                      preintegrate(torch.as_tensor(w[:-1]), torch.as_tensor(f[:-1]),
                                   torch.full((n - 1,), dt, dtype=T)), G_LOCAL)
    c_a = np.array([0.1, -0.2, 0.05])
    t_ns = (np.arange(n) * 5_000_000).astype(np.int64)
    return TrainSeq("local-g", t_ns, np.c_[w, f - c_a], np.zeros((n, 12)), np.full(n - 1, dt),
                    R.numpy(), v.numpy(), p.numpy(), "sim", True), c_a


def test_the_linear_fit_integrates_with_a_folded_gravity():
    """``lbdu train --init M2`` with a folded gravity: the accel stage's losses use the
    model's gravity, so the planted offset is recovered (and ``A_a = I``); with 9.81 the
    0.5 m/s^2 of missing gravity is taken as accel scale and offset."""
    q, c_a = _local_gravity_seq()
    folded = FixedCalibration((FoldedEffect(GRAVITY_TERM, (G_LOCAL - GRAVITY_MPS2,), (0.0,),
                                            ("local-g",), "test"),))
    fits = {}
    for name, calib in (("folded", folded), ("9.81", FixedCalibration())):
        model = ImuModel(ModelConfig(integration="zoh"))   # the GT above: zero-order hold
        model.calibration = calib
        fit_linear(model, "accel", make_chunks([q], 160, 16, torch.float64), 16)
        fits[name] = (model.linear.A_a.detach().numpy(), model.linear.c_a.detach().numpy())
    np.testing.assert_allclose(fits["folded"][0], np.eye(3), atol=1e-7)
    np.testing.assert_allclose(fits["folded"][1], c_a, atol=1e-6)
    assert np.abs(fits["9.81"][1] - c_a).max() > 0.4
