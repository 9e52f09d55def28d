"""Plausibility of an IMU stream: every sample inside the sensor's range, stamps at its rate.

Both checks catch input that parses but cannot be a real recording: a gyro value
of 1e5 rad/s, an accel value of 1e300 m/s^2, or integer microsecond stamps read as
nanoseconds (a 200 Hz IMU then loads as 200 kHz).

Ranges come from the IMU yaml (``gyroscope_range`` rad/s, ``accelerometer_range``
m/s^2, optional keys) or else the defaults below, which no MEMS IMU's full scale
exceeds: gyro 4000 deg/s (69.8 rad/s; the largest consumer full scale, e.g.
LSM6DSV; the BMI160 of TUM-VI reads +-2000 deg/s, the ADIS16448 of EuRoC +-1000),
accel 40 g (392 m/s^2; the ADIS16448 reads +-18 g, high-g parts +-32..40 g). The
shared EuRoC and TUM-VI sequences peak at 5.08 rad/s (TUM-VI room5) and 42.2 m/s^2
(EuRoC MH_04).

The rate is ``rate_hz`` (ASL) or ``update_rate`` (Kalibr) where the yaml states it;
the stamps' median period must match it within :data:`RATE_TOL`. Without a stated
rate the median rate must lie in :data:`PLAUSIBLE_RATE_HZ`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import ImuSamples, median_rate_hz

DEFAULT_GYRO_RANGE_RADPS = float(np.radians(4000.0))
DEFAULT_ACCEL_RANGE_MPS2 = 40.0 * 9.80665
RATE_TOL = 0.10                          # relative: stated vs median-period rate
PLAUSIBLE_RATE_HZ = (10.0, 10_000.0)     # without a stated rate
# Integer stamps in another unit, read as ns: the factor their rate comes out too high.
_UNITS = (("microseconds", 1e3), ("milliseconds", 1e6))
_COLUMNS = ("w_x", "w_y", "w_z", "a_x", "a_y", "a_z")


@dataclass(frozen=True)
class ImuSpec:
    """What the IMU yaml states about the sensor. ``source``: the yaml's name;
    ``range_source``: where the ranges come from, the yaml or 'default'."""

    gyro_range_radps: float = DEFAULT_GYRO_RANGE_RADPS
    accel_range_mps2: float = DEFAULT_ACCEL_RANGE_MPS2
    range_source: str = "default"
    rate_hz: float | None = None
    sensor: str | None = None
    source: str | None = None


DEFAULT_SPEC = ImuSpec()


def check_range(where: str | Path, imu: ImuSamples, spec: ImuSpec = DEFAULT_SPEC, *,
                lines: np.ndarray | None = None, field: str | None = None,
                item: str = "sample") -> None:
    """Raise :class:`DataError` at the first sample with a component beyond the range.

    ``lines``: the samples' 1-based file lines (CSV: column numbers 2..7 are named);
    otherwise the 0-based index, as ``item`` (e.g. a bag's ``"message"``).
    """
    u = np.c_[imu.gyro_radps, imu.accel_mps2]
    limit = np.r_[np.full(3, spec.gyro_range_radps), np.full(3, spec.accel_range_mps2)]
    bad = np.abs(u) > limit
    if not bad.any():
        return
    i, j = (int(x) for x in np.argwhere(bad)[0])
    kind, unit = ("gyro", "rad/s") if j < 3 else ("accel", "m/s^2")
    how = ("the default range" if spec.range_source == "default"
           else f"the range in {spec.range_source}")
    what = (f"{_COLUMNS[j]} is {float(u[i, j])!r} {unit}, beyond {how} +-{limit[j]:g} {unit} "
            f"(expected a reading within a real {kind}'s full scale; a corrupt row, or another "
            "unit?)")
    if lines is None:
        raise DataError(where, f"{item} {i}: {what}", field=field)
    raise DataError(where, f"column {j + 2}: {what}", line=int(lines[i]), field=field)


def _unit_hint(rate_hz: float, expected_hz: float | None) -> str:
    """Which stamp unit, read as ns, would give ``rate_hz`` for a sensor at ``expected_hz``."""
    lo, hi = PLAUSIBLE_RATE_HZ
    for unit, factor in _UNITS:
        r = rate_hz / factor
        ok = (abs(r / expected_hz - 1.0) <= RATE_TOL if expected_hz
              else lo <= r <= hi)
        if ok:
            return f"; the stamps look like {unit}, not ns ({r:.4g} Hz if so)"
    return ""


def check_rate(where: str | Path, imu: ImuSamples, spec: ImuSpec = DEFAULT_SPEC, *,
               field: str | None = None) -> None:
    """Raise :class:`DataError` when the stamps' median rate contradicts the sensor's."""
    rate = median_rate_hz(imu.t_ns)
    if not np.isfinite(rate):
        return  # fewer than 2 samples: the callers reject that themselves
    if spec.rate_hz is not None:
        if abs(rate / spec.rate_hz - 1.0) <= RATE_TOL:
            return
        raise DataError(where, f"the IMU stamps' median period {1e9 / rate:.6g} ns gives "
                        f"{rate:.6g} Hz, but {spec.source} states rate {spec.rate_hz:g} Hz "
                        f"(expected within {RATE_TOL:.0%}){_unit_hint(rate, spec.rate_hz)}",
                        field=field)
    lo, hi = PLAUSIBLE_RATE_HZ
    if not lo <= rate <= hi:
        raise DataError(where, f"the IMU stamps' median period {1e9 / rate:.6g} ns gives "
                        f"{rate:.6g} Hz, outside the plausible {lo:g}..{hi:g} Hz of an IMU "
                        f"(stamps expected in ns){_unit_hint(rate, None)}", field=field)
