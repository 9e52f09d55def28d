"""The effects catalogue: each ``apply`` against a closed form or independent physics."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam.effects import EFFECTS, Effect, apply_effects, parse_effect
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.sim.presets import PRESETS
from lbdu_gtsam.sim.trajectory import G_W, random_trajectory, sample
from lbdu_gtsam.types import ImuSamples

CATALOGUE = ["gyro_scale", "gyro_misalignment", "gyro_g_sensitivity", "accel_scale",
             "accel_misalignment", "accel_nonlinearity", "imu_time_offset", "gyro_bias_drift",
             "accel_bias_drift", "imu_lever_arm", "gravity_magnitude"]
T0 = 1_403_715_523_912_143_104


def _imu(gyro, accel, rate_hz=200.0):
    t_ns = T0 + np.round(np.arange(len(gyro)) * 1e9 / rate_hz).astype(np.int64)
    return ImuSamples(t_ns, np.asarray(gyro, float), np.asarray(accel, float))


def _random_imu(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return _imu(rng.normal(0, 1, (n, 3)), rng.normal(0, 3, (n, 3)) + [0, 0, 9.81])


def _moving(seconds=6.0, rate=200):
    """Exact signals and attitude of a simulated motion."""
    traj = random_trajectory(PRESETS["euroc-like"].room, seconds + 4, np.random.default_rng(3))
    t = 3.0 + np.arange(int(seconds * rate)) / rate  # after the rest phase
    return traj, t, sample(traj, t)


def test_registry_is_the_diagnosis_catalogue():
    assert list(EFFECTS) == CATALOGUE
    for name, cls in EFFECTS.items():
        assert issubclass(cls, Effect) and cls.name == name and cls.units


def test_scales_are_exact_per_axis():
    imu = _random_imu()
    out = EFFECTS["gyro_scale"]().apply(imu, [0.01, -0.02, 0.03])
    np.testing.assert_array_equal(out.gyro_radps, imu.gyro_radps * [1.01, 0.98, 1.03])
    np.testing.assert_array_equal(out.accel_mps2, imu.accel_mps2)
    out = EFFECTS["accel_scale"]().apply(imu, 0.005)
    np.testing.assert_array_equal(out.accel_mps2, imu.accel_mps2 * 1.005)
    np.testing.assert_array_equal(out.t_ns, imu.t_ns)


@pytest.mark.parametrize("name,field", [("gyro_misalignment", "gyro_radps"),
                                        ("accel_misalignment", "accel_mps2")])
def test_misalignment_couples_lower_axes(name, field):
    m = [1e-3, -2e-3, 3e-3]  # yx, zx, zy
    imu = _imu(np.eye(3), np.eye(3))
    out = getattr(EFFECTS[name]().apply(imu, m), field)
    # Columns of I + L: x leaks into y and z, y into z, z into nothing.
    np.testing.assert_allclose(out, [[1, 1e-3, -2e-3], [0, 1, 3e-3], [0, 0, 1]], atol=0)


def test_g_sensitivity_and_nonlinearity():
    imu = _random_imu()
    out = EFFECTS["gyro_g_sensitivity"]().apply(imu, [1e-3, 2e-3, -1e-3])
    np.testing.assert_allclose(out.gyro_radps - imu.gyro_radps,
                               imu.accel_mps2 * [1e-3, 2e-3, -1e-3], atol=1e-15)
    out = EFFECTS["accel_nonlinearity"]().apply(imu, 1e-3)
    np.testing.assert_allclose(out.accel_mps2, imu.accel_mps2 + 1e-3 * imu.accel_mps2**2,
                               rtol=1e-15)


def test_time_offset_shifts_a_sinusoid():
    rate, f_hz, dt = 200.0, 1.3, 0.0123
    t = np.arange(2000) / rate
    sig = np.stack([np.sin(2 * np.pi * f_hz * t + ph) for ph in (0, 1, 2)], -1)
    imu = _imu(sig, 2 * sig, rate)
    out = EFFECTS["imu_time_offset"]().apply(imu, dt)
    shifted = np.stack([np.sin(2 * np.pi * f_hz * (t - dt) + ph) for ph in (0, 1, 2)], -1)
    inner = slice(10, -10)  # the spline's natural end conditions are cruder at the edges
    np.testing.assert_allclose(out.gyro_radps[inner], shifted[inner], atol=1e-7)
    np.testing.assert_allclose(out.accel_mps2[inner], 2 * shifted[inner], atol=2e-7)
    np.testing.assert_array_equal(out.t_ns, imu.t_ns)


def test_bias_drifts_are_ramps_from_the_first_sample():
    imu = _random_imu(n=201)
    t = np.arange(201)[:, None] / 200.0
    out = EFFECTS["gyro_bias_drift"]().apply(imu, [1e-4, 0, -2e-4])
    np.testing.assert_allclose(out.gyro_radps - imu.gyro_radps, t * [1e-4, 0, -2e-4], atol=1e-15)
    out = EFFECTS["accel_bias_drift"]().apply(imu, 1e-3)
    np.testing.assert_allclose(out.accel_mps2 - imu.accel_mps2, t * np.full(3, 1e-3), atol=1e-14)
    assert out.accel_mps2[0].tolist() == imu.accel_mps2[0].tolist()


def test_lever_arm_constant_rotation_gives_centripetal_term():
    n, r = 200, np.array([0.1, 0.2, 0.0])
    w = np.tile([0.0, 0.0, 2.0], (n, 1))
    imu = _imu(w, np.tile([0.0, 0.0, 9.81], (n, 1)))
    out = EFFECTS["imu_lever_arm"]().apply(imu, r)
    # w x (w x r) = -|w|^2 r for r perpendicular to w.
    np.testing.assert_allclose(out.accel_mps2 - imu.accel_mps2, np.tile(-4.0 * r, (n, 1)),
                               atol=1e-12)
    np.testing.assert_array_equal(out.gyro_radps, imu.gyro_radps)


def test_lever_arm_matches_the_offset_point_kinematics():
    """Specific force at p + R r (finite differences of its path) equals ``apply``'s."""
    traj, t, m = _moving()
    r = np.array([0.08, -0.05, 0.12])
    out = EFFECTS["imu_lever_arm"]().apply(_imu(m.gyro_B, m.force_B), r)
    h = 1e-3
    lo, hi = sample(traj, t - h), sample(traj, t + h)
    point = [s.p_WB + s.R_WB @ r for s in (lo, m, hi)]
    acc_point = (point[2] - 2 * point[1] + point[0]) / h**2
    f_point = np.einsum("nji,nj->ni", m.R_WB, acc_point - G_W)
    # The Savitzky-Golay derivative of the sampled gyro carries the residual (2.3e-4 m/s^2).
    np.testing.assert_allclose(out.accel_mps2, f_point, atol=5e-4)
    assert np.abs(f_point - m.force_B).max() > 0.015  # the arm term is 30x the tolerance


def test_gravity_magnitude_is_the_physics_of_a_stronger_gravity():
    traj, t, m = _moving()
    out = EFFECTS["gravity_magnitude"]().apply(_imu(m.gyro_B, m.force_B), 0.02, m.R_WB)
    g_strong = np.array([0.0, 0.0, -9.83])
    expected = np.einsum("nji,nj->ni", m.R_WB, m.acc_W - g_strong)
    np.testing.assert_allclose(out.accel_mps2, expected, atol=1e-12)
    with pytest.raises(ValueError, match="needs R_WB"):
        EFFECTS["gravity_magnitude"]().apply(_imu(m.gyro_B, m.force_B), 0.02)


def test_parse_effect_forms_and_messages():
    name, v = parse_effect("imu_lever_arm=0.05,0,-0.02")
    assert name == "imu_lever_arm" and v.tolist() == [0.05, 0.0, -0.02]
    assert parse_effect("gyro_scale=1e-3")[1].tolist() == [1e-3]
    with pytest.raises(DataError, match=r"field 'imu_time_offset'.*one number in s"):
        parse_effect("imu_time_offset=0.1,0.2,0.3")
    with pytest.raises(DataError, match="unknown effect 'gyro_scal'.*gyro_scale"):
        parse_effect("gyro_scal=0.1")
    with pytest.raises(DataError, match="not NAME=VALUE"):
        parse_effect("gyro_scale")
    with pytest.raises(DataError, match="got 'nan'"):
        parse_effect("accel_scale=nan")


def test_effects_apply_to_real_imu_data(euroc_root):
    """Every effect runs on a real recording with its GT attitude and keeps the stamps."""
    from lbdu_gtsam.io.asl import load_sequence

    seq = load_sequence(euroc_root / "V1_02_medium")
    i0 = int(np.searchsorted(seq.imu.t_ns, seq.gt.t_ns[0])) + 1
    imu = seq.imu.slice(i0, i0 + 2000)
    R_WB = seq.gt.interpolate(imu.t_ns).R_WB
    values = {"imu_time_offset": 0.004, "gravity_magnitude": 0.01, "imu_lever_arm": [0.02] * 3}
    for name, cls in EFFECTS.items():
        out = cls().apply(imu, values.get(name, 1e-3), R_WB)
        np.testing.assert_array_equal(out.t_ns, imu.t_ns)
        assert np.all(np.isfinite(out.gyro_radps)) and np.all(np.isfinite(out.accel_mps2))
        changed = np.abs(np.c_[out.gyro_radps, out.accel_mps2]
                         - np.c_[imu.gyro_radps, imu.accel_mps2]).max()
        assert changed > 1e-6, name
    both = apply_effects(imu, [("gyro_scale", 0.01), ("gyro_bias_drift", 1e-3)])
    t = (imu.t_ns - imu.t_ns[0])[:, None] * 1e-9
    np.testing.assert_allclose(both.gyro_radps, 1.01 * imu.gyro_radps + 1e-3 * t, atol=1e-15)
