"""IMU error model of the simulator: motion-dependent bias dynamics, noise, quantization.

Measured signal, per sample ``k`` (``dt`` the IMU period, s)::

    meas_k = Q(true_k + b_k + n_k),   n_k ~ N(0, (density / sqrt(dt))^2)

with ``Q`` rounding to the sensor's LSB (EuRoC's ADIS16448: 0.04 deg/s and
0.00817 m/s^2) and the bias following the law, gyro and accel alike::

    b_{k+1} = b_k + dt * (-(b_k - b_on) / tau + A u_k) + walk * sqrt(dt) * xi_k
    u_k     = [ |w_k|, |f_k| - g, d|w|/dt_k, d|f|/dt_k ]

``w``/``f`` are the true angular rate (rad/s) and specific force (m/s^2),
``b_on`` the turn-on bias (drawn per run), ``tau`` a relaxation time (s), ``A``
(3,4) the sensor's fixed gains and ``xi_k ~ N(0, I)``.

The bias is driven by the *true* motion, as a physical law would be: ``u`` comes
from the noise-free signals, its rates are central (non-causal) differences
(``numpy.gradient``). A learner sees only the measured signal (bias, noise and
quantization included), so it can approximate the law but not recompute it
exactly. The recursion is the explicit-Euler form the learned bias ODE
integrates at the IMU rate: rotation and thrust excess pull the bias away from
its turn-on value (vibration and heating under load), and it relaxes back when
the vehicle is calm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from lbdu_gtsam.types import GRAVITY_MPS2, ImuNoise


@dataclass(frozen=True)
class BiasDynamics:
    """The bias law of one sensor (fixed per device, the same in every run).

    ``tau_g_s``/``tau_a_s``: relaxation times, s. ``A_g``/``A_a`` (3,4): gains on
    ``u = [|w| rad/s, |f|-g m/s^2, d|w|/dt rad/s^2, d|f|/dt m/s^3]``, in bias
    units per second per input unit. ``turn_on_g``/``turn_on_a``: (min, max)
    per-axis magnitude of the turn-on bias, rad/s and m/s^2, sign random.
    """

    tau_g_s: float
    tau_a_s: float
    A_g: np.ndarray
    A_a: np.ndarray
    turn_on_g: tuple[float, float]
    turn_on_a: tuple[float, float]


def motion_inputs(gyro_B: np.ndarray, force_B: np.ndarray, dt_s: float) -> np.ndarray:
    """``u_k`` (N,4) of the bias law from the true signals sampled every ``dt_s`` s
    (rates by central differences, one-sided at the ends)."""
    w = np.linalg.norm(gyro_B, axis=-1)
    f = np.linalg.norm(force_B, axis=-1)
    return np.stack([w, f - GRAVITY_MPS2, np.gradient(w, dt_s), np.gradient(f, dt_s)], -1)


def turn_on_bias(dyn: BiasDynamics, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draw the run's turn-on biases ``(b_g rad/s, b_a m/s^2)``, each (3,)."""
    def draw(lo_hi: tuple[float, float]) -> np.ndarray:
        return rng.uniform(*lo_hi, size=3) * rng.choice([-1.0, 1.0], size=3)
    return draw(dyn.turn_on_g), draw(dyn.turn_on_a)


def bias_trajectory(dyn: BiasDynamics, u: np.ndarray, dt_s: float, b_on_g: np.ndarray,
                    b_on_a: np.ndarray, walk: ImuNoise | None,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the bias law (module docstring) from ``b_on``; ``walk=None`` drops the
    random-walk term. Returns ``(b_g (N,3) rad/s, b_a (N,3) m/s^2)``.
    """
    n = len(u)
    sig = np.zeros(6) if walk is None else np.sqrt(walk.walk_psd() * dt_s)
    # Per-step input of the linear recursion d_{k+1} = (1 - dt/tau) d_k + e_k, d = b - b_on.
    e = np.zeros((n, 6))
    e[1:] = (dt_s * np.c_[u[:-1] @ dyn.A_g.T, u[:-1] @ dyn.A_a.T]
             + sig * rng.standard_normal((n - 1, 6)))
    decay = 1.0 - dt_s / np.array([dyn.tau_g_s] * 3 + [dyn.tau_a_s] * 3)
    d = np.stack([lfilter([1.0], [1.0, -decay[i]], e[:, i]) for i in range(6)], -1)
    b_g, b_a = b_on_g + d[:, :3], b_on_a + d[:, 3:]
    return b_g, b_a


def white_noise(n: int, noise: ImuNoise, dt_s: float,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Discrete white noise ``(gyro (n,3) rad/s, accel (n,3) m/s^2)``, std density/sqrt(dt)."""
    n_k = rng.standard_normal((n, 6)) * np.sqrt(noise.white_psd() / dt_s)
    return n_k[:, :3], n_k[:, 3:]


def quantize(x: np.ndarray, step: float | None) -> np.ndarray:
    """Round to multiples of ``step`` (the sensor's LSB); ``None`` leaves ``x`` as is."""
    return x if step is None else np.round(x / step) * step
