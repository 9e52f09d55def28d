"""What an estimator needs from an IMU model, in numpy: bias dynamics and noise.

One :class:`BoundImuModel` is made per sequence (``ImuModel.bind``); it holds the
per-sample inputs so the estimators' inner loops do no model bookkeeping.

- Bias: ``b`` = [b_g (rad/s), b_a (m/s^2)] (6,). ``step(k, b)`` is the explicit
  Euler step of ``db/dt = f(b, S(t_k), S'(t_k))`` from sample k to k+1 and returns
  ``F_bb = df/db`` at ``(b, t_k)`` for the filter's covariance. The random walk is
  ``f = 0``.
- Noise: ``noise_psd`` (N,6), per-sample continuous-time densities squared,
  gyro (rad/s)^2/Hz then accel (m/s^2)^2/Hz. Discrete covariance is ``psd / dt``.
- ``bias_walk_psd`` (6,): the fixed bias diffusion, (rad/s^2)^2/Hz and (m/s^3)^2/Hz,
  kept in every mode.

The learned implementations (neural ODE, uncertainty network) plug in through
:class:`BiasDynamics` and :class:`NoiseDensities`; see ``lbdu_gtsam.models``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lbdu_gtsam.types import ImuNoise, ImuSamples, seconds


class BiasDynamics(Protocol):
    """A bias vector field bound to one sequence's samples."""

    def step(self, k: int, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(b_{k+1}, df/db at (b, t_k))`` for one Euler step of ``dt`` s."""
        ...


class NoiseDensities(Protocol):
    def psd(self) -> np.ndarray:
        """(N,6) continuous-time noise densities squared, per sample."""
        ...


class RandomWalkBias:
    """``f = 0``: the bias mean stays constant between updates."""

    def step(self, k: int, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return b, np.zeros((6, 6))


def fixed_noise_psd(noise: ImuNoise, n: int) -> np.ndarray:
    """Datasheet densities repeated for ``n`` samples, (n,6)."""
    row = np.r_[np.full(3, noise.gyro_noise ** 2), np.full(3, noise.accel_noise ** 2)]
    return np.tile(row, (n, 1))


@dataclass
class BoundImuModel:
    """An IMU model bound to one sequence. ``dt_s[k] = t_{k+1} - t_k`` (N-1,)."""

    imu: ImuSamples
    bias: BiasDynamics
    noise_psd: np.ndarray
    bias_walk_psd: np.ndarray

    @property
    def dt_s(self) -> np.ndarray:
        return np.diff(seconds(self.imu.t_ns, int(self.imu.t_ns[0])))

    def step(self, k: int, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.bias.step(k, b, float(self.dt_s[k]))

    def rollout(self, k0: int, k1: int, b0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bias at samples k0..k1 (k1-k0+1, 6) from ``b0`` at k0, and the
        sensitivity ``Phi = d b_{k1} / d b_{k0}`` (6,6) of the Euler recursion."""
        b = np.asarray(b0, dtype=float)
        traj = [b]
        Phi = np.eye(6)
        for k in range(k0, k1):
            dt = float(self.dt_s[k])
            b, F = self.bias.step(k, b, dt)
            Phi = (np.eye(6) + F * dt) @ Phi
            traj.append(b)
        return np.asarray(traj), Phi


def bind_raw(imu: ImuSamples, noise: ImuNoise) -> BoundImuModel:
    """The classic model: random-walk bias, datasheet noise."""
    walk = np.r_[np.full(3, noise.gyro_walk ** 2), np.full(3, noise.accel_walk ** 2)]
    return BoundImuModel(imu, RandomWalkBias(), fixed_noise_psd(noise, len(imu)), walk)
