"""Training inputs of one sequence: IMU, spline inputs, ground truth at IMU stamps, b0.

Decisions (no bias labels are used; GT bias columns serve evaluation only):

- **Initial bias b0** of a sequence, at its first IMU sample (:func:`initial_bias`):
  EuRoC (and the simulator) start at rest, so ``b0_g`` = mean gyro of the first
  ``REST_S`` = 1 s;
  TUM-VI starts in motion, so ``b0_g = 0``. ``b0_a = 0`` everywhere: the static
  accel estimate needs the attitude at rest, and EuRoC's ground truth starts
  1-2.4 s after the IMU, when MH_03/MH_04 already move. b0 is *not* a learned
  per-sequence parameter: a test sequence has only this rule, so training uses
  it too and the ODE must learn to carry the bias from there. The rule applies to
  the measurements the bias is subtracted from: with a Linear-calibrated model
  (``ode_input='linear'``) the mean *calibrated* gyro at rest. The bias of every
  training window then comes from rolling the ODE along the whole sequence.
- **Velocity** where the ground truth has none (EuRoC MH_03's TUM pose, TUM-VI
  mocap): central differences of the interpolated GT position over +-``VEL_HALF_S``
  (25 ms; mocap position noise ~1 mm gives ~0.02 m/s), NaN near gaps.
- Samples whose GT cannot be interpolated (before the GT starts, in mocap gaps)
  are NaN; windows touching them are dropped from the losses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.imu_model import imu_inputs
from lbdu_gtsam.types import ImuSamples, Sequence, seconds

if TYPE_CHECKING:
    from lbdu_gtsam.fixed_calibration import FixedCalibration

REST_S = 1.0
# Datasets whose sequences start at rest (the simulator's runs stand still for 2-2.5 s).
STARTS_AT_REST = ("euroc", "sim")
VEL_HALF_S = 0.025


@dataclass
class TrainSeq:
    """One sequence ready for training; arrays indexed by IMU sample k (N samples)."""

    name: str
    t_ns: np.ndarray     # (N,) IMU stamps
    u: np.ndarray        # (N, 6) raw [w~ rad/s, a~ m/s^2]
    s: np.ndarray        # (N, 12) [u, spline knot slopes]
    dt: np.ndarray       # (N-1,) s
    R_WB: np.ndarray     # (N, 3, 3) GT at IMU stamps (NaN where not covered)
    v_WB: np.ndarray     # (N, 3) m/s
    p_WB: np.ndarray     # (N, 3) m
    dataset: str         # picks the b0 rule (:func:`initial_bias`)
    velocity_from_gt: bool  # False: differentiated positions

    @property
    def imu(self) -> ImuSamples:
        return ImuSamples(self.t_ns, self.u[:, :3], self.u[:, 3:])


def initial_bias(imu: ImuSamples, dataset: str) -> np.ndarray:
    """b0 (6,) at the first sample of ``imu`` by the rule in the module docstring.

    ``imu`` is what the bias is subtracted from: the raw samples, or a model's
    calibrated measurements (:func:`lbdu_gtsam.imu_model.ode_measurements`).
    """
    b0 = np.zeros(6)
    if dataset in STARTS_AT_REST:
        rest = seconds(imu.t_ns, int(imu.t_ns[0])) < REST_S
        b0[:3] = imu.gyro_radps[rest].mean(0)
    return b0


def gt_at_imu(seq: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """``R_WB`` (N,3,3), ``v_WB``, ``p_WB`` (N,3) at the IMU stamps, NaN where uncovered."""
    if seq.gt is None:
        raise DataError(seq.path, "training needs ground truth poses (none found)")
    t = seq.imu.t_ns
    g = seq.gt.interpolate(t, strict=False)
    R = so3.quat_to_matrix(np.nan_to_num(g.q_WB_wxyz, nan=1.0))
    R[~np.isfinite(g.q_WB_wxyz[:, 0])] = np.nan
    if g.v_WB is not None:
        return R, g.v_WB, g.p_WB, True
    h = int(VEL_HALF_S * 1e9)
    p_plus = seq.gt.interpolate(t + h, strict=False).p_WB
    p_minus = seq.gt.interpolate(t - h, strict=False).p_WB
    return R, (p_plus - p_minus) / (2 * VEL_HALF_S), g.p_WB, False


def prepare(seq: Sequence) -> TrainSeq:
    R, v, p, has_v = gt_at_imu(seq)
    u = np.c_[seq.imu.gyro_radps, seq.imu.accel_mps2]
    return TrainSeq(seq.name, seq.imu.t_ns, u, imu_inputs(seq.imu), np.diff(seconds(seq.imu.t_ns, seq.t0_ns)),
                    R, v, p, seq.dataset, has_v)


def recalibrated(q: TrainSeq, calib: "FixedCalibration") -> TrainSeq:
    """``q`` with a model's fixed calibration removed from its raw samples (``u`` and the
    spline inputs ``s``), as :func:`lbdu_gtsam.imu_model.bind` does for the estimators."""
    imu = calib.apply(q.imu)
    return dataclasses.replace(q, u=np.c_[imu.gyro_radps, imu.accel_mps2], s=imu_inputs(imu))


def input_stats(seqs: list[TrainSeq]) -> tuple[list[float], list[float]]:
    """Mean and std (12,) of ``s`` over the training set (fixed in the model config)."""
    s = np.concatenate([q.s for q in seqs])
    return s.mean(0).tolist(), np.maximum(s.std(0), 1e-6).tolist()
