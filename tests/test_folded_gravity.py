"""A model's folded ``gravity_magnitude`` reaches both estimators: the MSCKF's
propagation and every IMU factor of the smoother integrate with it (closed form: a body
at rest whose accelerometer reads the local gravity does not move)."""

import dataclasses

import gtsam
import numpy as np
import pytest

from lbdu_gtsam.imu_model import bind_raw
from lbdu_gtsam.msckf.propagation import gravity_W, integrate_nav
from lbdu_gtsam.smoother.graph import GraphOptions, ImuLink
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
