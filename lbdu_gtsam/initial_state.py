"""Initial states for the estimators: from ground truth, or from a static start.

- ``gt`` (the norm in the learned-IMU literature): pose at the first IMU sample
  the ground truth covers; velocity from the GT ``v_WB`` or, where the GT has
  none, central differences of its positions (``training.data.gt_at_imu``).
- ``static``: at-rest alignment from the first ``REST_S`` s: roll and pitch from
  the mean specific force (which points up at rest), yaw 0, position 0, velocity 0.

Bias in both: the training rule ``training.data.initial_bias`` gives b0 at the
first IMU sample (EuRoC: mean gyro at rest; TUM-VI: 0; accel 0) of the bound
model's measurements (calibrated where the model calibrates), and the bound
model carries it to the start sample (``model.rollout``): constant for the random
walk, the learned ODE otherwise, exactly as the model saw it in training.
"""

from __future__ import annotations

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import InitialState
from lbdu_gtsam.imu_model import BoundImuModel
from lbdu_gtsam.training.data import REST_S, gt_at_imu, initial_bias
from lbdu_gtsam.types import Sequence, seconds


def _bias_at(seq: Sequence, model: BoundImuModel, k: int) -> np.ndarray:
    traj, _ = model.rollout(0, k, initial_bias(model.imu, seq.dataset))
    return traj[-1]


def from_ground_truth(seq: Sequence, model: BoundImuModel,
                      start_ns: int | None = None) -> InitialState:
    """State at the first IMU sample at or after ``start_ns`` with a GT pose and velocity."""
    if seq.gt is None:
        raise DataError(seq.path, "--init gt needs ground truth (none found); use --init static")
    R, v, p, _ = gt_at_imu(seq)
    ok = np.isfinite(R[:, 0, 0]) & np.all(np.isfinite(v), 1) & np.all(np.isfinite(p), 1)
    if start_ns is not None:
        ok &= seq.imu.t_ns >= start_ns
    ok[-1] = False  # at least one step to propagate
    if not np.any(ok):
        raise DataError(seq.path, "no IMU sample with a ground-truth pose and velocity"
                        + (f" at or after {start_ns} ns" if start_ns is not None else ""))
    k = int(np.argmax(ok))
    return InitialState(int(seq.imu.t_ns[k]), R[k], v[k], p[k], _bias_at(seq, model, k))


def static(seq: Sequence, model: BoundImuModel) -> InitialState:
    """Gravity-aligned state at the first IMU sample from the first ``REST_S`` s at rest."""
    rest = seconds(seq.imu.t_ns, seq.t0_ns) < REST_S
    f = seq.imu.accel_mps2[rest].mean(0)
    n = np.linalg.norm(f)
    if not np.isfinite(n) or n < 1.0:
        raise DataError(seq.path, f"static init: mean accel over the first {REST_S:g} s is "
                        f"{n:.3g} m/s^2 (expected about 9.8 at rest)")
    # Rotate the measured up direction (body) onto world +z: the smallest rotation, yaw 0.
    up_B = f / n
    axis = np.cross(up_B, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(up_B[2])
    phi = axis / s * np.arctan2(s, c) if s > 1e-12 else np.zeros(3)
    return InitialState(int(seq.imu.t_ns[0]), so3.exp(phi), np.zeros(3), np.zeros(3),
                        _bias_at(seq, model, 0))
