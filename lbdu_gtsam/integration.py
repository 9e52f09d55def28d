"""The one place where per-sample IMU measurements become per-step inputs.

Every integrator of the project (training's torch preintegration, the MSCKF, the
GTSAM factors, open-loop integration, the diagnosis) holds one gyro ``w`` (rad/s)
and one accel ``a`` (m/s^2) constant over a step ``[t_k, t_k + dt]``, ``a`` in the
body frame at the step's start. This module says which:

- ``zoh`` (the paper's eq. 11): sample ``k``'s. It acts as a half-sample lag
  (2.5 ms at 200 Hz), which the diagnosis reads as a sensor time offset.
- ``midpoint`` (VINS-Mono's ``midPointIntegration``, OpenVINS): the mean of the
  step's two end samples, ``w = (w_k + w_{k+1}) / 2`` and
  ``a = (a_k + Exp(w dt) a_{k+1}) / 2``, the end sample turned into the start frame,
  so that an integrator holding ``a`` in the start frame applies VINS-Mono's
  ``(R_k a_k + R_{k+1} a_{k+1}) / 2`` (the trapezoid of the world-frame specific
  force: exact for gravity seen by a turning body at rest). The error of a step is
  third order in ``dt`` where the zero-order hold's is second order.

Inputs are bias-corrected per sample (``w~_k - b_g,k``), so a per-sample bias enters
as the mean of the two corrected samples. A step's white-noise density is the mean
of its two samples' densities (:func:`step_psd`): each sample's noise is then
weighted as the step's input weights it, and a constant density is unchanged.
The error-state Jacobians of the estimators keep their zero-order-hold form
(``d w / d b_g = -I``): the midpoint's differ by ``O(|F| dt, |w| dt)`` (1e-4 to
1e-2 relative at 200 Hz), far below the bias' own uncertainty.
A step clipped to a keyframe or camera stamp (a part of ``[t_k, t_{k+1}]``) uses the
whole interval's two samples, with its own (shorter) ``dt``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.choices import Integration

if TYPE_CHECKING:
    import torch

# numpy arrays or torch tensors: the same arithmetic serves both (torch is imported
# only for tensors, so the numpy estimators do not load it).
Array = TypeVar("Array", np.ndarray, "torch.Tensor")


def _rotate(w: Array, a: Array, dt: Array) -> Array:
    """``Exp(w dt) a`` for (..., 3) ``w``, ``a`` and (...) ``dt``."""
    if isinstance(w, np.ndarray):
        return np.einsum("...ij,...j->...i", so3.exp(w * dt[..., None]), a)
    from lbdu_gtsam import torch_so3

    return (torch_so3.exp(w * dt[..., None]) @ a[..., None])[..., 0]


def step_inputs(w0: Array, a0: Array, w1: Array, a1: Array, dt_s: Array,
                scheme: Integration) -> tuple[Array, Array]:
    """Per-step ``(w, a)`` (..., 3) from the corrected samples at each step's start
    (``w0``, ``a0``) and end (``w1``, ``a1``), (..., 3), steps of ``dt_s`` (...) s."""
    if Integration(scheme) is Integration.ZOH:
        return w0, a0
    w = 0.5 * (w0 + w1)
    return w, 0.5 * (a0 + _rotate(w, a1, dt_s))


def interval_inputs(w: Array, a: Array, dt_s: Array, scheme: Integration
                    ) -> tuple[Array, Array]:
    """The N steps of consecutive corrected samples ``w``, ``a`` (..., N+1, 3) at
    stamps ``t_0..t_N``, ``dt_s`` (..., N) s: ``(w, a)`` (..., N, 3)."""
    return step_inputs(w[..., :-1, :], a[..., :-1, :], w[..., 1:, :], a[..., 1:, :], dt_s,
                       scheme)


def step_psd(psd0: Array, psd1: Array, scheme: Integration) -> Array:
    """A step's (..., 6) noise densities from its two samples' (module doc)."""
    return psd0 if Integration(scheme) is Integration.ZOH else 0.5 * (psd0 + psd1)


def interval_psd(psd: Array, scheme: Integration) -> Array:
    """(..., N, 6) step densities of consecutive (..., N+1, 6) sample densities."""
    return step_psd(psd[..., :-1, :], psd[..., 1:, :], scheme)
