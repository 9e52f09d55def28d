"""IMU samples between two keyframes, and their GTSAM preintegration.

Bias order: the models use ``b = [b_g, b_a]``; GTSAM's ``imuBias.ConstantBias``
vector (and its tangent space) is ``[b_a, b_g]``. Everything that touches a
GTSAM bias goes through :func:`to_gtsam_order` / :func:`from_gtsam_bias`.

Sampling: step ``k`` covers ``[t_k, t_{k+1})`` clipped to the keyframe interval
``[t_i, t_j)``, with the step input of the model's integration scheme
(:mod:`lbdu_gtsam.integration`: the mean of samples ``k`` and ``k+1``, or sample ``k``
held), which GTSAM is fed as its measurement. The
bias node of a keyframe at ``t_i`` is the model's bias at sample ``k_i``, the
last sample at or before ``t_i`` (at most one IMU period, 5 ms, earlier), so
consecutive intervals chain sample-exactly: ``k_j`` of one is ``k_i`` of the next.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from lbdu_gtsam.choices import Integration
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.integration import interval_inputs
from lbdu_gtsam.types import GRAVITY_MPS2, ImuSamples

_SWAP = np.r_[3:6, 0:3]


def to_gtsam_order(x: np.ndarray) -> np.ndarray:
    """[g, a] <-> [a, g] for a (...,6) vector or, applied to both axes, a 6x6 matrix."""
    x = np.asarray(x, dtype=float)
    return x[np.ix_(_SWAP, _SWAP)] if x.ndim == 2 and x.shape == (6, 6) else x[..., _SWAP]


def to_gtsam_bias(b_ga: np.ndarray) -> gtsam.imuBias.ConstantBias:
    """``[b_g rad/s, b_a m/s^2]`` -> ``ConstantBias(acc, gyro)``."""
    b = np.asarray(b_ga, dtype=float)
    return gtsam.imuBias.ConstantBias(b[3:], b[:3])


def from_gtsam_bias(b: gtsam.imuBias.ConstantBias) -> np.ndarray:
    """``ConstantBias`` -> ``[b_g rad/s, b_a m/s^2]``."""
    return np.r_[b.gyroscope(), b.accelerometer()]


@dataclass(frozen=True)
class ImuSegments:
    """Which samples cover ``[t_i, t_j)``: sample ``k[n]`` held for ``dt_s[n]`` s.

    ``k_i``/``k_j``: the samples carrying the two keyframes' bias nodes.
    """

    k_i: int
    k_j: int
    k: np.ndarray
    dt_s: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.dt_s.sum())

    @property
    def samples(self) -> np.ndarray:
        """The samples at both ends of the steps, ``k[0] .. k[-1] + 1`` (the steps are
        consecutive): the rows of a per-sample array that :func:`preintegrate` reads."""
        return np.arange(self.k[0], self.k[-1] + 2)


def imu_segments(t_ns: np.ndarray, t_i_ns: int, t_j_ns: int) -> ImuSegments:
    """Zero-order-hold segments of the samples ``t_ns`` (N,) int64 over ``[t_i, t_j)``."""
    if not (t_ns[0] <= t_i_ns < t_j_ns <= t_ns[-1]):
        raise DataError("imu", f"keyframe interval [{t_i_ns}, {t_j_ns}] ns is not inside the "
                        f"IMU span [{t_ns[0]}, {t_ns[-1]}] ns (or is empty)")
    k_i = int(np.searchsorted(t_ns, t_i_ns, side="right")) - 1
    k_j = int(np.searchsorted(t_ns, t_j_ns, side="right")) - 1
    k = np.arange(k_i, k_j + 1)
    start = np.maximum(t_ns[k], t_i_ns)
    end = np.minimum(t_ns[np.minimum(k + 1, len(t_ns) - 1)], t_j_ns)
    dt = (end - start).astype(np.float64) * 1e-9
    keep = dt > 0.0
    return ImuSegments(k_i, k_j, k[keep], dt[keep])


def imu_params(gravity_mps2: float = GRAVITY_MPS2) -> gtsam.PreintegrationParams:
    """Z-up params with zero integration covariance: all uncertainty comes from the
    per-sample measurement noise set in :func:`preintegrate`."""
    p = gtsam.PreintegrationParams.MakeSharedU(gravity_mps2)
    p.setIntegrationCovariance(np.zeros((3, 3)))
    return p


def combined_params(bias_walk_psd: np.ndarray,
                    gravity_mps2: float = GRAVITY_MPS2) -> gtsam.PreintegrationCombinedParams:
    """:func:`imu_params` for ``CombinedImuFactor``, with the bias walk ``bias_walk_psd``
    (6,) ([gyro, accel] densities squared) integrated into its 15x15 covariance."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity_mps2)
    p.setIntegrationCovariance(np.zeros((3, 3)))
    p.setBiasOmegaCovariance(np.diag(bias_walk_psd[:3]))
    p.setBiasAccCovariance(np.diag(bias_walk_psd[3:]))
    return p


def preintegrate(imu: ImuSamples, seg: ImuSegments, psd: np.ndarray, *,
                 bias_ga: np.ndarray | None = None, bias_hat_ga: np.ndarray | None = None,
                 params: gtsam.PreintegrationParams | None = None,
                 integration: Integration = Integration.MIDPOINT,
                 hold: np.ndarray | None = None):
    """Preintegrate ``seg`` with per-step noise, in one of two ways:

    - ``bias_ga`` (n+1,6): a per-sample bias (rows: ``seg.samples``) subtracted from
      the measurements; the result's ``biasHat`` is zero (the learned factors' form);
    - ``bias_hat_ga`` (6,): raw measurements about a constant ``biasHat``, GTSAM's own
      first-order bias correction applying (the native factors' form).

    The corrected samples become step inputs by ``integration``; with ``biasHat`` they
    are fed as ``input + biasHat``, so that GTSAM, subtracting it, integrates exactly
    the step inputs of the corrected samples. ``psd`` (n,6) per-step continuous-time
    densities squared ([gyro, accel]; :func:`lbdu_gtsam.integration.interval_psd` of
    the samples') are set on the shared params before each step, which is how GTSAM
    propagates a per-step covariance (its params are continuous-time; it divides by
    dt). With :func:`combined_params` the result is a ``PreintegratedCombinedMeasurements``.
    ``hold`` (n,) bool: steps that hold their start sample whatever the scheme (bridged
    IMU gaps, :mod:`lbdu_gtsam.imu_gaps`).
    """
    p = imu_params() if params is None else params
    combined = isinstance(p, gtsam.PreintegrationCombinedParams)
    cls = gtsam.PreintegratedCombinedMeasurements if combined else gtsam.PreintegratedImuMeasurements
    b_hat = np.zeros(6) if bias_hat_ga is None else np.asarray(bias_hat_ga, dtype=float)
    b = b_hat if bias_ga is None else np.asarray(bias_ga, dtype=float)
    gyro = imu.gyro_radps[seg.samples] - b[..., :3]
    accel = imu.accel_mps2[seg.samples] - b[..., 3:]
    w, a = interval_inputs(gyro, accel, seg.dt_s, integration)
    if hold is not None:
        w, a = np.where(hold[:, None], gyro[:-1], w), np.where(hold[:, None], accel[:-1], a)
    gyro, accel = w, a
    gyro, accel = gyro + b_hat[:3], accel + b_hat[3:]
    pim = cls(p, to_gtsam_bias(b_hat))
    for n in range(len(seg.k)):
        p.setGyroscopeCovariance(np.diag(psd[n, :3]))
        p.setAccelerometerCovariance(np.diag(psd[n, 3:]))
        pim.integrateMeasurement(accel[n], gyro[n], float(seg.dt_s[n]))
    return pim
