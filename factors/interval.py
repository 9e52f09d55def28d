"""One keyframe interval of a bound IMU model: the bias rollout and the
preintegration it corrects, shared by that interval's two factors.

Linearization. The interval is preintegrated once at a bias ``b_lin`` of ``B_i``:
the ODE is rolled out from ``b_lin`` sample by sample and each sample is corrected
by its own bias. When ``B_i`` moves by ``d``, sample ``k``'s bias moves by
``Phi_k d`` (``Phi_k = d b_k / d b_i``), so the exact first-order change of the
preintegrated deltas is ``sum_k J_k Phi_k d``. GTSAM exposes only the constant-bias
Jacobian ``J = sum_k J_k``; we use ``J Phi_bar d`` with the interval mean
``Phi_bar = (I + Phi_ij) / 2`` (trapezoid of the sensitivity between its end values).
This is exact for the random walk (``Phi = I``) and for any ``Phi_k`` that varies
linearly in time when the ``J_k`` are uniform (rotation, velocity); for position,
whose ``J_k`` weight early samples more, the relative error is about
``T |F| / 6`` (0.8 % of the correction for ``T`` = 50 ms, ``|df/db|`` = 1/s).
When ``B_i`` moves further than ``reroll_threshold`` from ``b_lin`` the interval
re-rolls the ODE and re-preintegrates at the new value, so the approximation only
ever applies to small moves. The noise model is fixed when the factor is made (the
propagated covariance depends on the bias only through the rotation of the
measurement noise, a second-order effect).
"""

from __future__ import annotations

import gtsam
import numpy as np

from lbdu_gtsam.factors.preintegration import (ImuSegments, imu_params, imu_segments,
                                               preintegrate, to_gtsam_order)
from lbdu_gtsam.imu_model import BoundImuModel
from lbdu_gtsam.integration import interval_psd
from lbdu_gtsam.types import GRAVITY_MPS2

# Re-roll when B_i moves this far (max abs, per block) from the linearization:
# gyro rad/s, accel m/s^2. At 50 ms intervals the first-order bias correction is
# then accurate to ~1e-6 rad and ~1e-5 m/s.
DEFAULT_REROLL = (2e-3, 2e-2)


class ImuInterval:
    """The IMU samples between keyframes ``t_i`` and ``t_j`` (int ns) under ``model``.

    GTSAM-order state (``[b_a, b_g]``): ``b_lin`` (6,) where ``B_i`` was linearized,
    ``b_end`` (6,) the rolled-out bias at ``t_j``, ``Phi`` (6,6) ``d b_j / d b_i``,
    ``Phi_bar`` (6,6) the interval-mean sensitivity; ``pim`` the preintegration at
    ``b_lin`` (``biasHat`` zero: the measurements are already corrected).
    """

    def __init__(self, model: BoundImuModel, t_i_ns: int, t_j_ns: int, b_i_ga: np.ndarray,
                 *, reroll_threshold: tuple[float, float] | None = DEFAULT_REROLL,
                 gravity_mps2: float = GRAVITY_MPS2) -> None:
        self.model = model
        self.t_i_ns, self.t_j_ns = int(t_i_ns), int(t_j_ns)
        self.seg: ImuSegments = imu_segments(model.imu.t_ns, self.t_i_ns, self.t_j_ns)
        self.gravity_mps2 = gravity_mps2
        self.reroll_threshold = reroll_threshold
        self.n_rolls = 0
        self.linearize(to_gtsam_order(b_i_ga))
        # Fixed at creation, see the module docstring.
        self.imu_cov = self.pim.residualCovariance()

    def linearize(self, b_lin: np.ndarray) -> None:
        """Roll the ODE out from ``b_lin`` (GTSAM order) and re-preintegrate."""
        seg = self.seg
        m = self.model
        traj, Phi = m.rollout(seg.k_i, seg.k_j, to_gtsam_order(b_lin))
        samples = seg.samples
        if samples[-1] > seg.k_j:   # the last step's end sample, one Euler step on
            traj = np.vstack([traj, m.step(seg.k_j, traj[-1])[0]])
        self.pim = preintegrate(m.imu, seg, interval_psd(m.noise_psd[samples], m.integration),
                                bias_ga=traj[samples - seg.k_i], params=imu_params(self.gravity_mps2),
                                integration=m.integration)
        self.b_lin = np.array(b_lin, dtype=float)
        self.b_end = to_gtsam_order(traj[seg.k_j - seg.k_i])
        self.Phi = to_gtsam_order(Phi)
        self.Phi_bar = 0.5 * (np.eye(6) + self.Phi)
        # Native factor used only for its evaluateError (keys are placeholders).
        self.native = gtsam.ImuFactor(0, 1, 2, 3, 4, self.pim)
        self.n_rolls += 1

    def track(self, b_i: np.ndarray) -> None:
        """Re-roll if ``b_i`` (GTSAM order) left the threshold box around ``b_lin``."""
        if self.reroll_threshold is None:
            return
        d = np.abs(np.asarray(b_i) - self.b_lin)
        thr_g, thr_a = self.reroll_threshold
        if d[3:].max() > thr_g or d[:3].max() > thr_a:
            self.linearize(b_i)

    def virtual_bias(self, b_i: np.ndarray) -> gtsam.imuBias.ConstantBias:
        """The constant bias offset GTSAM's first-order correction must see: ``Phi_bar (b_i - b_lin)``."""
        d = self.Phi_bar @ (np.asarray(b_i) - self.b_lin)
        return gtsam.imuBias.ConstantBias(d[:3], d[3:])

    def predict_bias(self, b_i: np.ndarray) -> np.ndarray:
        """``ODE(b_i)`` at ``t_j`` to first order about ``b_lin`` (GTSAM order)."""
        return self.b_end + self.Phi @ (np.asarray(b_i) - self.b_lin)

    def predict(self, nav_i: gtsam.NavState, b_i_ga: np.ndarray) -> gtsam.NavState:
        """Dead-reckoned navigation state at ``t_j`` from ``nav_i`` and bias ``b_i_ga`` ([g, a])."""
        return self.pim.predict(nav_i, self.virtual_bias(to_gtsam_order(b_i_ga)))

    def bias_walk_var(self) -> np.ndarray:
        """(6,) GTSAM-order variance of the bias diffusion over the interval."""
        return to_gtsam_order(self.model.bias_walk_psd) * self.seg.duration_s

