"""Catalogue of IMU effects a calibration may miss, as transformations of IMU signals.

Each effect is a small class with a ``name`` (the diagnosis catalogue's name), the
units of its value and :meth:`Effect.apply`, which maps clean signals to signals
with the effect present. The simulator applies effects to the true signals before
bias and noise; the same ``apply`` plants an effect in *real* recorded IMU data.

Values come from ``NAME=VALUE`` strings (:func:`parse_effect`): one number, or
three comma-separated per-axis numbers ``x,y,z`` where the effect is per axis
(one number then applies to every axis). Conventions, ``w`` gyro (rad/s), ``f``
specific force (m/s^2), both in the body (IMU) frame, ``t`` in s:

- ``gyro_scale``/``accel_scale`` (fraction): ``w' = (1 + s) w``; 0.01 is +1 %.
- ``gyro_misalignment``/``accel_misalignment`` (rad): axis non-orthogonality
  ``w' = (I + L) w`` with ``L`` strictly lower triangular,
  ``L[y,x], L[z,x], L[z,y] = m``: the y axis leans towards x, z towards x and y.
- ``gyro_g_sensitivity`` (rad/s per m/s^2): ``w' = w + G f``, ``G = diag(g)``.
- ``accel_nonlinearity`` (1/(m/s^2)): ``f' = f + k f^2`` per axis (second-order term).
- ``imu_time_offset`` (s): the sample stamped ``t`` holds the signal of time
  ``t - dt`` (stamps late by ``dt``); signals are resampled with a cubic spline.
- ``gyro_bias_drift``/``accel_bias_drift`` (rad/s per s, m/s^2 per s): a slow
  thermal-like ramp ``b(t) = r (t - t_first)`` added to the signal.
- ``imu_lever_arm`` (m, ``x,y,z``): the accelerometer sits at ``r`` from the body
  origin, ``f' = f + w x (w x r) + dw/dt x r``, ``dw/dt`` a Savitzky-Golay
  derivative (cubic, ~50 ms window) of the gyro signal.
- ``gravity_magnitude`` (m/s^2): the local gravity is ``9.81 + dg`` while the
  estimator assumes 9.81: ``f' = f + R_WB^T [0, 0, dg]``; needs the attitude.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import savgol_filter

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import ImuSamples, median_rate_hz, seconds


class Effect(ABC):
    """One IMU effect. Subclasses set the class attributes and implement :meth:`apply`.

    ``name``: catalogue name; ``units``: the value's units; ``sizes``: accepted
    value lengths, ``(1,)`` scalar, ``(3,)`` a 3-vector, ``(1, 3)`` either (a scalar
    broadcast to the three axes); ``needs_attitude``: ``apply`` requires ``R_WB``.
    """

    name: ClassVar[str]
    units: ClassVar[str]
    sizes: ClassVar[tuple[int, ...]] = (1, 3)
    needs_attitude: ClassVar[bool] = False

    @classmethod
    def expected_form(cls) -> str:
        """The accepted ``NAME=VALUE`` form, for error messages."""
        forms = " or ".join({1: "one number", 3: "3 comma-separated numbers x,y,z"}[s]
                            for s in cls.sizes)
        return f"{cls.name}=VALUE with VALUE {forms} in {cls.units}"

    @classmethod
    def check_value(cls, value: float | np.ndarray) -> np.ndarray:
        """``value`` as a float array of an accepted size (else ``ValueError``)."""
        v = np.atleast_1d(np.asarray(value, dtype=float))
        if v.ndim != 1 or v.size not in cls.sizes or not np.all(np.isfinite(v)):
            raise ValueError(f"{cls.name}: expected {cls.expected_form()}, got {value!r}")
        return v

    @abstractmethod
    def apply(self, imu: ImuSamples, value: float | np.ndarray,
              R_WB: np.ndarray | None = None) -> ImuSamples:
        """``imu`` with the effect of size ``value`` present; stamps unchanged.

        ``R_WB`` (N,3,3): the body attitude at the IMU stamps, for effects whose
        physics needs it (``needs_attitude``); ignored by the others.
        """


def _axes(cls: type[Effect], value: float | np.ndarray) -> np.ndarray:
    return np.broadcast_to(cls.check_value(value), (3,))


def _lower(m: np.ndarray) -> np.ndarray:
    L = np.zeros((3, 3))
    L[1, 0], L[2, 0], L[2, 1] = m
    return L


class GyroScale(Effect):
    """Gyro scale-factor error: ``w' = (1 + s) w`` per axis."""

    name = "gyro_scale"
    units = "fraction (0.01 = +1%)"

    def apply(self, imu, value, R_WB=None):
        return ImuSamples(imu.t_ns, imu.gyro_radps * (1.0 + _axes(type(self), value)),
                          imu.accel_mps2)


class AccelScale(Effect):
    """Accelerometer scale-factor error: ``f' = (1 + s) f`` per axis."""

    name = "accel_scale"
    units = "fraction (0.01 = +1%)"

    def apply(self, imu, value, R_WB=None):
        return ImuSamples(imu.t_ns, imu.gyro_radps,
                          imu.accel_mps2 * (1.0 + _axes(type(self), value)))


class GyroMisalignment(Effect):
    """Gyro axis non-orthogonality: ``w' = (I + L(m)) w``, ``L`` strictly lower triangular."""

    name = "gyro_misalignment"
    units = "rad (yx, zx, zy)"

    def apply(self, imu, value, R_WB=None):
        M = np.eye(3) + _lower(_axes(type(self), value))
        return ImuSamples(imu.t_ns, imu.gyro_radps @ M.T, imu.accel_mps2)


class AccelMisalignment(Effect):
    """Accelerometer axis non-orthogonality: ``f' = (I + L(m)) f``."""

    name = "accel_misalignment"
    units = "rad (yx, zx, zy)"

    def apply(self, imu, value, R_WB=None):
        M = np.eye(3) + _lower(_axes(type(self), value))
        return ImuSamples(imu.t_ns, imu.gyro_radps, imu.accel_mps2 @ M.T)


class GyroGSensitivity(Effect):
    """Gyro sensitivity to specific force: ``w' = w + diag(g) f``."""

    name = "gyro_g_sensitivity"
    units = "rad/s per m/s^2"

    def apply(self, imu, value, R_WB=None):
        return ImuSamples(imu.t_ns, imu.gyro_radps + imu.accel_mps2 * _axes(type(self), value),
                          imu.accel_mps2)


class AccelNonlinearity(Effect):
    """Accelerometer second-order nonlinearity: ``f' = f + k f^2`` per axis."""

    name = "accel_nonlinearity"
    units = "1/(m/s^2)"

    def apply(self, imu, value, R_WB=None):
        f = imu.accel_mps2
        return ImuSamples(imu.t_ns, imu.gyro_radps, f + _axes(type(self), value) * f * f)


class ImuTimeOffset(Effect):
    """Stamps late by ``dt``: the sample at stamp ``t`` is the signal at ``t - dt``.

    Cubic-spline resampling; within ``|dt|`` of either end the spline's end
    cubic extrapolates.
    """

    name = "imu_time_offset"
    units = "s"
    sizes = (1,)

    def apply(self, imu, value, R_WB=None):
        dt = float(type(self).check_value(value)[0])
        t = seconds(imu.t_ns, int(imu.t_ns[0]))
        sig = np.c_[imu.gyro_radps, imu.accel_mps2]
        out = CubicSpline(t, sig, axis=0, extrapolate=True)(t - dt)
        return ImuSamples(imu.t_ns, out[:, :3], out[:, 3:])


class GyroBiasDrift(Effect):
    """Slow gyro bias ramp: ``w' = w + r (t - t_first)``."""

    name = "gyro_bias_drift"
    units = "rad/s per s"

    def apply(self, imu, value, R_WB=None):
        t = seconds(imu.t_ns, int(imu.t_ns[0]))[:, None]
        return ImuSamples(imu.t_ns, imu.gyro_radps + t * _axes(type(self), value),
                          imu.accel_mps2)


class AccelBiasDrift(Effect):
    """Slow accelerometer bias ramp: ``f' = f + r (t - t_first)``."""

    name = "accel_bias_drift"
    units = "m/s^2 per s"

    def apply(self, imu, value, R_WB=None):
        t = seconds(imu.t_ns, int(imu.t_ns[0]))[:, None]
        return ImuSamples(imu.t_ns, imu.gyro_radps,
                          imu.accel_mps2 + t * _axes(type(self), value))


def angular_acceleration(imu: ImuSamples, window_s: float = 0.05) -> np.ndarray:
    """``dw/dt`` (N,3) rad/s^2: local cubic least-squares derivative (Savitzky-Golay).

    The window (about ``window_s``, at least 5 samples) smooths sensor noise; the
    filter is exact for signals that are cubic over a window.
    """
    dt = 1.0 / median_rate_hz(imu.t_ns)
    win = max(5, 2 * int(round(0.5 * window_s / dt)) + 1)
    if len(imu) < win:
        raise DataError("IMU samples", f"{len(imu)} samples; the angular-acceleration "
                        f"derivative needs at least {win}")
    return savgol_filter(imu.gyro_radps, win, 3, deriv=1, delta=dt, axis=0, mode="interp")


class ImuLeverArm(Effect):
    """Accelerometer off the body origin by ``r``: ``f' = f + w x (w x r) + dw/dt x r``."""

    name = "imu_lever_arm"
    units = "m"
    sizes = (3,)

    def apply(self, imu, value, R_WB=None):
        r = type(self).check_value(value)
        w = imu.gyro_radps
        extra = np.cross(w, np.cross(w, r)) + np.cross(angular_acceleration(imu), r)
        return ImuSamples(imu.t_ns, w, imu.accel_mps2 + extra)


class GravityMagnitude(Effect):
    """Local gravity ``9.81 + dg``: ``f' = f + R_WB^T [0, 0, dg]`` (world z up)."""

    name = "gravity_magnitude"
    units = "m/s^2 (delta from 9.81)"
    sizes = (1,)
    needs_attitude = True

    def apply(self, imu, value, R_WB=None):
        dg = float(type(self).check_value(value)[0])
        if R_WB is None or np.shape(R_WB) != (len(imu), 3, 3):
            raise ValueError(f"{self.name}: needs R_WB (N,3,3) at the {len(imu)} IMU stamps, "
                             f"got {None if R_WB is None else np.shape(R_WB)}")
        # Row 2 of R_WB is R_WB^T's z column: the world z axis in body coordinates.
        return ImuSamples(imu.t_ns, imu.gyro_radps, imu.accel_mps2 + dg * R_WB[:, 2, :])


EFFECTS: dict[str, type[Effect]] = {c.name: c for c in (
    GyroScale, GyroMisalignment, GyroGSensitivity, AccelScale, AccelMisalignment,
    AccelNonlinearity, ImuTimeOffset, GyroBiasDrift, AccelBiasDrift, ImuLeverArm,
    GravityMagnitude)}


def parse_effect(text: str, where: str = "--effect") -> tuple[str, np.ndarray]:
    """``"NAME=VALUE"`` -> ``(name, value array)``; :class:`DataError` naming the
    effect and the expected form otherwise.
    """
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or name not in EFFECTS:
        known = ", ".join(EFFECTS)
        what = (f"unknown effect {name!r}" if sep else f"{text!r} is not NAME=VALUE")
        raise DataError(where, f"{what}; expected NAME=VALUE with NAME one of: {known}")
    cls = EFFECTS[name]
    try:
        return name, cls.check_value([float(x) for x in raw.split(",")])
    except ValueError:
        raise DataError(where, f"expected {cls.expected_form()}, got {raw!r}",
                        field=name) from None


def apply_effects(imu: ImuSamples, effects: list[tuple[str, np.ndarray]],
                  R_WB: np.ndarray | None = None) -> ImuSamples:
    """Apply ``(name, value)`` effects in order."""
    for name, value in effects:
        imu = EFFECTS[name]().apply(imu, value, R_WB)
    return imu
