"""LearnedImuFactor: IMU preintegration corrected by the neural-ODE bias trajectory.

Keys ``X_i, V_i, X_j, V_j, B_i``; residual (9,) ``[rot, pos, vel]`` exactly as
GTSAM's ``ImuFactor`` (which it wraps for the residual and analytic Jacobians), with
the bias Jacobian chained through the ODE sensitivity (see
:mod:`lbdu_gtsam.factors.interval`). Noise: the interval's propagated 9x9
covariance from the per-sample noise densities.
"""

from __future__ import annotations

import gtsam
import numpy as np

from lbdu_gtsam.factors.interval import ImuInterval


def learned_imu_factor(interval: ImuInterval, x_i: int, v_i: int, x_j: int, v_j: int,
                       b_i: int) -> gtsam.CustomFactor:
    """A ``CustomFactor`` on ``(X_i, V_i, X_j, V_j, B_i)`` for ``interval``."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        bias = values.atConstantBias(b_i).vector()
        interval.track(bias)
        args = (values.atPose3(x_i), values.atVector(v_i), values.atPose3(x_j),
                values.atVector(v_j), interval.virtual_bias(bias))
        if H is None:
            return interval.native.evaluateError(*args)
        Hs = [np.zeros((9, n), order="F") for n in (6, 3, 6, 3, 6)]
        e = interval.native.evaluateError(*args, *Hs)
        H[0], H[1], H[2], H[3] = Hs[0], Hs[1], Hs[2], Hs[3]
        H[4] = Hs[4] @ interval.Phi_bar
        return e

    noise = gtsam.noiseModel.Gaussian.Covariance(interval.imu_cov)
    return gtsam.CustomFactor(noise, [x_i, v_i, x_j, v_j, b_i], error)
