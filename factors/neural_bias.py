"""NeuralBiasFactor: the bias at ``t_j`` is the ODE's rollout from the bias at ``t_i``.

Keys ``B_i, B_j``; residual ``b_j - ODE(b_i; u_[i,j])`` (6,) in GTSAM's
``[b_a, b_g]`` tangent order, Jacobians ``[-Phi, I]``, noise the fixed bias
diffusion ``bias_walk_psd * (t_j - t_i)``. With ``f = 0`` it is
``BetweenFactorConstantBias`` with a zero measurement. ``ODE(b_i)`` is the
interval's first-order expansion about its (re-rolled) linearization point.
"""

from __future__ import annotations

import gtsam
import numpy as np

from lbdu_gtsam.factors.interval import ImuInterval


def neural_bias_factor(interval: ImuInterval, b_i: int, b_j: int) -> gtsam.CustomFactor:
    """A ``CustomFactor`` on ``(B_i, B_j)`` for ``interval``."""
    eye = np.eye(6)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        bias_i = values.atConstantBias(b_i).vector()
        interval.track(bias_i)
        if H is not None:
            H[0] = -interval.Phi
            H[1] = eye
        return values.atConstantBias(b_j).vector() - interval.predict_bias(bias_i)

    noise = gtsam.noiseModel.Diagonal.Variances(interval.bias_walk_var())
    return gtsam.CustomFactor(noise, [b_i, b_j], error)
