"""Each candidate's direction is the first-order effect of the injection side's ``apply``."""

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.diagnose.calibration import ImuCalibration
from lbdu_gtsam.diagnose.candidates import CANDIDATES, InputData
from lbdu_gtsam.effects import EFFECTS
from lbdu_gtsam.types import ImuSamples


def smooth_imu(n=2000, rate=200.0):
    t = np.arange(n) / rate
    f = np.array([0.3, 0.45, 0.7])
    gyro = np.stack([np.sin(2 * np.pi * fi * t + i) for i, fi in enumerate(f)], 1)
    accel = np.stack([2 * np.cos(2 * np.pi * fi * t + i) for i, fi in enumerate(f)], 1)
    accel[:, 2] += 9.81
    R = so3.exp(np.stack([0.3 * np.sin(0.2 * t), 0.2 * np.cos(0.3 * t), t * 0.1], 1))
    return ImuSamples((t * 1e9).astype(np.int64) + 10**18, gyro, accel), R


def test_catalogue_matches_effects():
    assert set(CANDIDATES) == set(EFFECTS)


@pytest.mark.parametrize("name", sorted(CANDIDATES))
def test_direction_is_derivative_of_apply(name):
    imu, R = smooth_imu()
    cand = CANDIDATES[name]()
    D = cand.directions(InputData.from_imu(imu, R))
    q = len(cand.labels)
    assert D.shape == (len(imu), q, 6)
    h = 1e-6
    inner = slice(20, -20)  # the spline/filters' end effects
    for j in range(q):
        e = np.zeros(q)
        e[j] = h
        plus, minus = (EFFECTS[name]().apply(imu, s * e, R) for s in (1, -1))
        num = np.c_[plus.gyro_radps - minus.gyro_radps, plus.accel_mps2 - minus.accel_mps2] / (2 * h)
        scale = np.abs(num[inner]).max()
        np.testing.assert_allclose(D[inner, j], num[inner], atol=2e-3 * scale + 1e-9)


def test_calibration_undoes_planted_effects(tmp_path):
    imu, R = smooth_imu()
    planted = EFFECTS["imu_time_offset"]().apply(imu, 0.005)
    planted = EFFECTS["gyro_scale"]().apply(planted, np.array([0.01, -0.01, 0.02]))
    cal = ImuCalibration([("gyro_scale", np.array([0.01, -0.01, 0.02])),
                          ("imu_time_offset", np.array([0.005]))])
    cal.save(tmp_path / "c.json")
    back = ImuCalibration.load(tmp_path / "c.json").apply(planted)
    inner = slice(50, -50)
    # Scale is removed to first order: residual O(s^2) of the signal (|w| <= 1 rad/s).
    assert np.abs(back.gyro_radps - imu.gyro_radps)[inner].max() < 5e-4
    assert np.abs(back.accel_mps2 - imu.accel_mps2)[inner].max() < 1e-4
