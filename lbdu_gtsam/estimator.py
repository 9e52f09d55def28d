"""The contract every estimator (MSCKF, fixed-lag smoother, batch) fulfils.

An estimator is a function ``(problem: EstimationProblem) -> EstimatorResult``.
``lbdu run --estimator NAME`` builds the problem once, so filter and smoother see
identical inputs and any comparison is one flag apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from lbdu_gtsam.imu_gaps import ImuGap, ImuGapOptions, check_gaps
from lbdu_gtsam.imu_model import BoundImuModel
from lbdu_gtsam.types import Sequence
from lbdu_gtsam.vision.tracks import FeatureTracks

if TYPE_CHECKING:
    from lbdu_gtsam.options import EstimatorOptions
    from lbdu_gtsam.vision.rig import EstimatorCamera


@dataclass
class InitialState:
    """State at ``t_ns``: ``R_WB`` (3,3), ``v_WB`` m/s, ``p_WB`` m, ``b`` = [b_g rad/s, b_a m/s^2]."""

    t_ns: int
    R_WB: np.ndarray
    v_WB: np.ndarray
    p_WB: np.ndarray
    b: np.ndarray


def default_options() -> "EstimatorOptions":
    # Imported here: the option structs live beside the estimators, which import this module.
    from lbdu_gtsam.options import EstimatorOptions
    return EstimatorOptions()


@dataclass
class EstimationProblem:
    """What every estimator gets. ``options``: its settings
    (:class:`~lbdu_gtsam.options.EstimatorOptions`); ``end_ns``: stop at this stamp
    (``lbdu run --duration``, or where a track file ends; None: the IMU's end)."""

    seq: Sequence
    model: BoundImuModel
    tracks: FeatureTracks | None
    x0: InitialState
    options: "EstimatorOptions" = field(default_factory=default_options)
    end_ns: int | None = None
    imu_gaps: ImuGapOptions = field(default_factory=ImuGapOptions)

    def camera(self, needed_by: str) -> "EstimatorCamera":
        """The camera of ``options.camera`` and the sequence calibration
        (:func:`lbdu_gtsam.vision.rig.resolve_camera`)."""
        from lbdu_gtsam.vision.rig import resolve_camera
        return resolve_camera(self.seq, self.options.camera, needed_by)

    def stop_ns(self, last_ns: int) -> int:
        """``end_ns`` clipped to ``last_ns`` (the last IMU stamp)."""
        return last_ns if self.end_ns is None else min(last_ns, int(self.end_ns))

    def bridged_gaps(self, end_ns: int) -> list[ImuGap]:
        """The IMU gaps from the start to ``end_ns`` the estimator bridges; a
        :class:`~lbdu_gtsam.errors.DataError` on the first unless ``imu_gaps`` bridges."""
        return check_gaps(self.seq.imu.t_ns, self.seq.t0_ns, self.imu_gaps,
                          (int(self.x0.t_ns), int(end_ns)))


@dataclass
class Innovations:
    """Per-feature chi^2 test of a filter's visual innovations, one entry per tested feature.

    ``chi2`` is ``r^T S^-1 r`` of the feature's whitened residual ``r`` (unit pixel
    noise) with ``S = H P H^T + I`` under the prior ``P`` of the update, ``dof`` its
    rows; for a consistent filter ``chi2 ~ chi^2(dof)``. ``t_ns`` (K,) int64 stamp of
    the update, ``track_id`` (K,) int64, ``chi2`` (K,) float, ``dof`` (K,) int64,
    ``accepted`` (K,) bool: passed the gate (always True with the gate off).
    """

    t_ns: np.ndarray
    track_id: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    accepted: np.ndarray


class DivergenceKind(str, Enum):
    """Why an estimate is not to be trusted (``metrics.json`` ``diverged``)."""

    NON_FINITE = "non_finite"        # NaN/inf in the state or its covariance
    IMPLAUSIBLE = "implausible"      # beyond a physical bound (lbdu_gtsam.health)
    COVARIANCE = "covariance"        # position std beyond a physical bound
    RESET = "reset"                  # the smoother threw its window away and restarted
    BATCH_FAILED = "batch_failed"    # LM failed: the batch returned its initial values
    IMU_ONLY = "imu_only"            # too long without vision (lbdu_gtsam.health)


@dataclass(frozen=True)
class Divergence:
    """One reason a run is diverged: ``kind``, ``t_s`` (s from the sequence start,
    None when it concerns the whole run) and ``what`` in words."""

    kind: DivergenceKind
    t_s: float | None
    what: str

    def __str__(self) -> str:
        at = f" at {self.t_s:.2f} s" if self.t_s is not None else ""
        return f"{self.kind.value}{at}: {self.what}"


@dataclass(frozen=True)
class Reset:
    """A smoother window dropped and restarted at keyframe ``keyframe`` (``t_s`` s
    from the sequence start) because of ``reason``."""

    keyframe: int
    t_s: float
    reason: str


@dataclass
class EstimatorResult:
    """Estimates at camera/keyframe stamps.

    ``cov_diag`` (M,15) is the marginal error-state variance
    [dtheta rad^2, dv (m/s)^2, dp m^2, db_g, db_a] where the estimator provides it.
    ``trajectories`` holds extra named outputs (e.g. the smoother's ``smoothed``)
    as ``(t_ns, p_WB, q_WB_wxyz)``. ``timing_s`` maps a stage name to seconds.
    ``innovations``: the visual innovation tests, where the estimator provides them.
    ``resets``: the smoother's window resets (for the batch: those of the fixed-lag
    run it started from); ``batch_failed``: why the batch returned its initial
    values, or None; ``bridged_gaps``: the IMU gaps gone across (``--imu-gaps
    bridge``); ``stopped``: set when the estimator stopped early because its state
    became unusable (the estimates end there). ``diagnostics``: counters for people.
    """

    t_ns: np.ndarray
    p_WB: np.ndarray
    q_WB_wxyz: np.ndarray
    v_WB: np.ndarray
    b: np.ndarray
    cov_diag: np.ndarray | None = None
    trajectories: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    timing_s: dict[str, float] = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    innovations: Innovations | None = None
    resets: list[Reset] = field(default_factory=list)
    batch_failed: str | None = None
    bridged_gaps: list[ImuGap] = field(default_factory=list)
    stopped: Divergence | None = None

    def span_s(self, t0_ns: int) -> float:
        """Seconds from ``t0_ns`` (the initial state's stamp) to the last estimate; 0 if none."""
        return float(self.t_ns[-1] - t0_ns) * 1e-9 if len(self.t_ns) else 0.0
