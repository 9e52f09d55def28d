"""Physically impossible IMU input: samples beyond the sensor's range, stamps in another unit."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.io.imu_checks import DEFAULT_ACCEL_RANGE_MPS2, DEFAULT_GYRO_RANGE_RADPS
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.sim.writer import write_asl

HEADER = "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n"
IMU_YAML = """%YAML:1.0
sensor_type: imu
comment: test IMU
rate_hz: 200
gyroscope_noise_density: 1.6968e-04
gyroscope_random_walk: 1.9393e-05
accelerometer_noise_density: 2.0000e-3
accelerometer_random_walk: 3.0000e-3
"""


def _seq(tmp_path: Path, *, n: int = 20, period_ns: int = 5_000_000, row: int | None = None,
         col: int = 0, value: float = 0.0, yaml: str | None = IMU_YAML) -> Path:
    """An ASL folder of ``n`` samples at rest; sample ``row`` gets ``value`` in column ``col``
    of the data (0: w_x ... 5: a_z)."""
    u = np.tile([0.01, -0.02, 0.03, 0.1, 0.2, 9.8], (n, 1))
    if row is not None:
        u[row, col] = value
    t = 1_403_715_273_262_142_976 // 10**9 * 10**9 + period_ns * np.arange(n, dtype=np.int64)
    seq = tmp_path / "seq"
    (seq / "mav0/imu0").mkdir(parents=True)
    (seq / "mav0/imu0/data.csv").write_text(
        HEADER + "".join(f"{ti}," + ",".join(repr(float(x)) for x in ui) + "\n"
                         for ti, ui in zip(t.tolist(), u)))
    if yaml is not None:
        (seq / "mav0/imu0/sensor.yaml").write_text(yaml)
    return seq


@pytest.mark.parametrize("col, value, pattern", [
    (3, 1e300, r"line 8: column 5: a_x is 1e\+300 m/s\^2, beyond the default range "
     r"\+-392.266 m/s\^2"),
    (0, 1e5, r"line 8: column 2: w_x is 100000.0 rad/s, beyond the default range "
     r"\+-69.8132 rad/s"),
    (2, -80.0, r"line 8: column 4: w_z is -80.0 rad/s, beyond the default range"),
])
def test_sample_beyond_default_range_is_located(tmp_path: Path, col: int, value: float,
                                                pattern: str) -> None:
    seq = _seq(tmp_path, row=6, col=col, value=value)
    with pytest.raises(DataError, match=pattern) as err:
        load_sequence(seq)
    assert str(err.value).startswith(str(seq / "mav0/imu0/data.csv"))
    assert err.value.line == 8  # header, then sample 6 on line 8


def test_defaults_are_a_mems_full_scale() -> None:
    assert DEFAULT_GYRO_RANGE_RADPS == pytest.approx(4000 * np.pi / 180)
    assert DEFAULT_ACCEL_RANGE_MPS2 == pytest.approx(40 * 9.80665)


def test_range_from_sensor_yaml(tmp_path: Path) -> None:
    yaml = IMU_YAML + "gyroscope_range: 8.7\naccelerometer_range: 156.9\n"
    ok = _seq(tmp_path / "a", row=3, col=0, value=8.0, yaml=yaml)
    assert load_sequence(ok).imu.gyro_radps[3, 0] == 8.0
    bad = _seq(tmp_path / "b", row=3, col=4, value=-157.0, yaml=yaml)
    with pytest.raises(DataError, match=r"line 5: column 6: a_y is -157.0 m/s\^2, beyond the "
                       r"range in sensor.yaml \+-156.9 m/s\^2"):
        load_sequence(bad)
    with pytest.raises(DataError, match=r"field 'gyroscope_range': expected a positive gyro "
                       r"range in rad/s"):
        load_sequence(_seq(tmp_path / "c", yaml=IMU_YAML + "gyroscope_range: -1\n"))


def test_microsecond_stamps_contradict_the_stated_rate(tmp_path: Path) -> None:
    seq = _seq(tmp_path, period_ns=5_000)  # 200 Hz in integer microseconds, read as ns
    with pytest.raises(DataError) as err:
        load_sequence(seq)
    msg = str(err.value)
    assert msg.startswith(f"{seq / 'mav0/imu0/data.csv'}: "), msg
    assert "gives 200000 Hz, but sensor.yaml states rate 200 Hz (expected within 10%)" in msg
    assert "the stamps look like microseconds, not ns (200 Hz if so)" in msg


def test_rate_within_ten_percent_loads(tmp_path: Path) -> None:
    assert load_sequence(_seq(tmp_path / "a", period_ns=5_400_000)).imu.rate_hz == \
        pytest.approx(185.185, rel=1e-4)  # 7.4 % slow: accepted
    with pytest.raises(DataError, match=r"gives 175.439 Hz, but sensor.yaml states rate 200 Hz"):
        load_sequence(_seq(tmp_path / "b", period_ns=5_700_000))  # 12.3 % slow: refused


@pytest.mark.parametrize("period_ns, pattern", [
    (5_000, r"gives 200000 Hz, outside the plausible 10..10000 Hz of an IMU \(stamps expected "
     r"in ns\); the stamps look like microseconds, not ns \(200 Hz if so\)"),
    (5, r"gives 2e\+08 Hz, outside .*; the stamps look like milliseconds, not ns \(200 Hz if so\)"),
    (500_000_000, r"gives 2 Hz, outside the plausible 10..10000 Hz of an IMU \(stamps expected "
     r"in ns\)$"),
])
def test_implausible_rate_without_a_stated_one(tmp_path: Path, period_ns: int,
                                               pattern: str) -> None:
    with pytest.raises(DataError, match=pattern):
        load_sequence(_seq(tmp_path, period_ns=period_ns, yaml=None))


def test_kalibr_update_rate_is_checked(tmp_path: Path) -> None:
    seq = _seq(tmp_path, period_ns=2_500_000, yaml=None)  # 400 Hz
    (tmp_path / "kalibr_imu_chain.yaml").write_text(
        "imu0:\n  accelerometer_noise_density: 0.0028\n  accelerometer_random_walk: 0.00086\n"
        "  gyroscope_noise_density: 0.00016\n  gyroscope_random_walk: 2.2e-05\n"
        "  rostopic: /imu0\n  update_rate: 200.0\n")
    with pytest.raises(DataError, match=r"gives 400 Hz, but kalibr_imu_chain.yaml states rate "
                       r"200 Hz"):
        load_sequence(seq)


def test_simulator_refuses_to_write_an_impossible_imu(tmp_path: Path) -> None:
    seq = simulate(None, duration_s=1.0, seed=0)
    seq.imu.accel_mps2[50, 2] = 1e300
    out = tmp_path / "sim"
    with pytest.raises(DataError, match=r"simulated IMU of .*: sample 50: a_z is 1e\+300"):
        write_asl(out, seq, imu_comment="x", cam_comment="y", sim_info={})
    assert not out.exists()  # nothing written


def test_every_shared_sequence_is_inside_the_defaults(euroc_root: Path, tumvi_root: Path) -> None:
    """The real data passes both checks (EuRoC: rate_hz, TUM-VI: Kalibr update_rate)."""
    for path in (euroc_root / "MH_04_difficult", tumvi_root / "dataset-room5_512_16"):
        seq = load_sequence(path)
        peak = np.abs(np.c_[seq.imu.gyro_radps, seq.imu.accel_mps2]).max(axis=0)
        assert np.all(peak[:3] < DEFAULT_GYRO_RANGE_RADPS / 10), peak
        assert np.all(peak[3:] < DEFAULT_ACCEL_RANGE_MPS2 / 5), peak
        assert re.fullmatch(r"VI-Sensor IMU \(ADIS16448\)|/imu0", seq.imu_sensor or "")
