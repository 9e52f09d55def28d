"""Catalogue of candidate effects the residuals are traced onto.

A candidate is a small class: its stable ``name`` (the key of the same effect in
``lbdu_gtsam.effects.EFFECTS``), parameter ``labels`` and ``unit``, and
:meth:`Candidate.directions`, the first-order change of the raw samples per unit
of each parameter, ``d [gyro, accel]_k / d theta_j`` at ``theta = 0``, computed
from the data alone (the raw samples and, for world-frame effects, the
ground-truth attitude). The regressor column is that direction pushed through
the preintegration Jacobian (:func:`lbdu_gtsam.diagnose.residuals.input_jacobian`).

To add a candidate, subclass :class:`Candidate`, set the three class attributes,
implement ``directions`` and decorate it with :func:`register`. The fix removes an
estimated effect with :meth:`Candidate.correct`: by default the injection side run
backwards, ``effects.EFFECTS[name]().apply(imu, -theta, R_WB)``, which is exact for
the effects additive in the samples (time offset, drift, lever arm, g-sensitivity,
gravity); the scales, misalignments and the nonlinearity override it with their
exact inverse, so that a folded fix (:mod:`lbdu_gtsam.fixed_calibration`) undoes a
planted effect to round-off, not to first order.

Every convention (signs, parameter order, the lever arm's derivative filter)
matches ``effects.EFFECTS[name]().apply(imu, value, R_WB)``, so an estimate is
the ``value`` that would have been planted; ``tests/test_diagnose_candidates.py``
checks each ``directions`` against a central difference of ``apply``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.signal import savgol_filter

from lbdu_gtsam import effects
from lbdu_gtsam.types import ImuSamples, seconds

AXES = ("x", "y", "z")
LOWER = ((1, 0), (2, 0), (2, 1))  # effects' misalignment entries: yx, zx, zy
SMOOTH_S = 0.05  # the same span as the injection side's angular-acceleration filter


@dataclass(frozen=True)
class InputData:
    """What a candidate may look at: raw samples and the ground-truth attitude.

    ``imu`` the raw samples, ``t_s`` (N,) s since the first sample, ``gyro`` (N,3)
    rad/s and ``accel`` (N,3) m/s^2 *smoothed* (cubic Savitzky-Golay over
    ``SMOOTH_S``), ``R_WB`` (N,3,3) ground-truth attitude at the IMU stamps (NaN
    where uncovered).

    Why smoothed: a direction built from raw samples carries the sensor's white
    noise, which the residual also carries, so the regression would find "effects"
    proportional to the noise (an axis that only sees noise reads as a 100 % scale
    error). The effects act on the motion signal, which the smoothing keeps.
    """

    imu: ImuSamples
    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    R_WB: np.ndarray

    @classmethod
    def from_imu(cls, imu: ImuSamples, R_WB: np.ndarray) -> "InputData":
        return cls(imu, seconds(imu.t_ns, int(imu.t_ns[0])), _smooth(imu.gyro_radps, imu.t_ns),
                   _smooth(imu.accel_mps2, imu.t_ns), R_WB)

    def smooth(self, x: np.ndarray) -> np.ndarray:
        """``x`` (N,...) sampled at the IMU stamps, smoothed like ``gyro``/``accel``."""
        return _smooth(x, self.imu.t_ns)

    def rate(self, x: np.ndarray) -> np.ndarray:
        """Time derivative of a sampled signal by central differences, per second."""
        return np.gradient(x, self.t_s, axis=0)


def _smooth(x: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Cubic Savitzky-Golay smoothing over ``SMOOTH_S`` along axis 0."""
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    win = max(5, 2 * int(round(0.5 * SMOOTH_S / dt)) + 1)
    return savgol_filter(x, win, 3, axis=0, mode="interp") if len(x) > win else x


class Candidate:
    """One effect the model may lack. Parameters are in physical units (``unit``)."""

    name: ClassVar[str]
    labels: ClassVar[tuple[str, ...]]
    unit: ClassVar[str]
    doc: ClassVar[str] = ""

    def directions(self, d: InputData) -> np.ndarray:
        """``(N, q, 6)``: change of ``[gyro, accel]`` per unit of each parameter."""
        raise NotImplementedError

    def correct(self, imu: ImuSamples, theta: np.ndarray, R_WB: np.ndarray | None = None
                ) -> ImuSamples:
        """Raw samples with the effect of size ``theta`` removed."""
        return effects.EFFECTS[self.name]().apply(imu, -np.asarray(theta, float), R_WB)


CANDIDATES: dict[str, type[Candidate]] = {}


def register(cls: type[Candidate]) -> type[Candidate]:
    CANDIDATES[cls.name] = cls
    return cls


def _per_axis(x: np.ndarray, col: int) -> np.ndarray:
    """Directions of a per-axis gain ``u_i += theta_i x_i`` on sensor block ``col`` (0 gyro, 3 accel)."""
    D = np.zeros((len(x), 3, 6))
    for i in range(3):
        D[:, i, col + i] = x[:, i]
    return D


def _matrix(x: np.ndarray, col: int, entries) -> np.ndarray:
    """Directions of ``u += M x`` for the listed ``(row, col)`` entries of ``M``."""
    D = np.zeros((len(x), len(entries), 6))
    for q, (i, j) in enumerate(entries):
        D[:, q, col + i] = x[:, j]
    return D


def _blocks(imu: ImuSamples, col: int, fn) -> ImuSamples:
    """``imu`` with sensor block ``col`` (0 gyro, 3 accel) mapped by ``fn``."""
    if col == 0:
        return ImuSamples(imu.t_ns, fn(imu.gyro_radps), imu.accel_mps2)
    return ImuSamples(imu.t_ns, imu.gyro_radps, fn(imu.accel_mps2))


class _Scale(Candidate):
    _col: ClassVar[int]

    def correct(self, imu, theta, R_WB=None):
        return _blocks(imu, self._col, lambda x: x / (1.0 + np.asarray(theta, float)))


class _Misalignment(Candidate):
    _col: ClassVar[int]

    def correct(self, imu, theta, R_WB=None):
        M = np.eye(3)
        for (i, j), m in zip(LOWER, np.asarray(theta, float)):
            M[i, j] = m
        return _blocks(imu, self._col, lambda x: np.linalg.solve(M, x.T).T)


@register
class GyroScale(_Scale):
    name, labels, unit, _col = "gyro_scale", AXES, "fraction", 0
    doc = "gyro_i += s_i gyro_i"

    def directions(self, d: InputData) -> np.ndarray:
        return _per_axis(d.gyro, 0)


@register
class AccelScale(_Scale):
    name, labels, unit, _col = "accel_scale", AXES, "fraction", 3
    doc = "accel_i += s_i accel_i"

    def directions(self, d: InputData) -> np.ndarray:
        return _per_axis(d.accel, 3)


@register
class GyroMisalignment(_Misalignment):
    name, labels, unit, _col = "gyro_misalignment", ("yx", "zx", "zy"), "rad", 0
    doc = "gyro += L gyro, L strictly lower triangular (yx, zx, zy)"

    def directions(self, d: InputData) -> np.ndarray:
        return _matrix(d.gyro, 0, LOWER)


@register
class AccelMisalignment(_Misalignment):
    name, labels, unit, _col = "accel_misalignment", ("yx", "zx", "zy"), "rad", 3
    doc = "accel += L accel, L strictly lower triangular (yx, zx, zy)"

    def directions(self, d: InputData) -> np.ndarray:
        return _matrix(d.accel, 3, LOWER)


@register
class GyroGSensitivity(Candidate):
    name, labels, unit = "gyro_g_sensitivity", AXES, "rad/s per m/s^2"
    doc = "gyro_i += g_i accel_i (diagonal G)"

    def directions(self, d: InputData) -> np.ndarray:
        D = np.zeros((len(d.t_s), 3, 6))
        for i in range(3):
            D[:, i, i] = d.accel[:, i]
        return D


@register
class AccelNonlinearity(Candidate):
    name, labels, unit = "accel_nonlinearity", AXES, "1/(m/s^2)"
    doc = "accel_i += k_i accel_i^2 (of the raw samples, vibration included)"

    def directions(self, d: InputData) -> np.ndarray:
        # The smoothed square, not the square of the smoothed signal: the term also
        # rectifies the vibration (a slowly varying bias k <v^2>). On EuRoC MH_05
        # the vibration power (0.2-0.8 (m/s^2)^2) rivals the horizontal motion's.
        return _per_axis(d.smooth(d.imu.accel_mps2 ** 2), 3)

    def correct(self, imu, theta, R_WB=None):
        # The root of k x^2 + x - y = 0 near y, written stably for small k y.
        k = np.asarray(theta, float)
        y = imu.accel_mps2
        return _blocks(imu, 3, lambda _: 2.0 * y / (1.0 + np.sqrt(1.0 + 4.0 * k * y)))


@register
class ImuTimeOffset(Candidate):
    name, labels, unit = "imu_time_offset", ("dt",), "s"
    doc = "samples stamped late by dt: u_meas(t) = u(t - dt), so du = -dt du/dt"

    def directions(self, d: InputData) -> np.ndarray:
        rate = d.rate(np.c_[d.gyro, d.accel])
        return -rate[:, None, :]


class _BiasDrift(Candidate):
    """A bias ramp ``r (t - t_first)`` on one sensor block (``_col``: 0 gyro, 3 accel)."""

    _col: ClassVar[int]

    def directions(self, d: InputData) -> np.ndarray:
        return _per_axis(np.repeat(d.t_s[:, None], 3, axis=1), self._col)


@register
class GyroBiasDrift(_BiasDrift):
    name, labels, unit, _col = "gyro_bias_drift", AXES, "rad/s per s", 0
    doc = "gyro bias ramp r t beyond the per-segment constant bias"


@register
class AccelBiasDrift(_BiasDrift):
    name, labels, unit, _col = "accel_bias_drift", AXES, "m/s^2 per s", 3
    doc = "accel bias ramp r t beyond the per-segment constant bias"


@register
class ImuLeverArm(Candidate):
    name, labels, unit = "imu_lever_arm", AXES, "m"
    doc = ("accel measured at r from the body origin: accel += w' x r + w x (w x r), "
           "w' the injection side's Savitzky-Golay derivative")

    def directions(self, d: InputData) -> np.ndarray:
        w, dw = d.gyro, effects.angular_acceleration(d.imu)
        D = np.zeros((len(w), 3, 6))
        for j in range(3):
            e = np.zeros(3)
            e[j] = 1.0
            D[:, j, 3:] = np.cross(dw, e) + np.cross(w, np.cross(w, e))
        return D


@register
class GravityMagnitude(Candidate):
    name, labels, unit = "gravity_magnitude", ("dg",), "m/s^2"
    doc = ("local gravity is 9.81 + dg: the specific force gains dg R_WB^T e_z. "
           "An estimator applies the fix as its gravity constant, not to the samples.")

    def directions(self, d: InputData) -> np.ndarray:
        D = np.zeros((len(d.t_s), 1, 6))
        D[:, 0, 3:] = d.R_WB[:, 2, :]  # R_WB^T e_z = third row of R_WB
        return D
