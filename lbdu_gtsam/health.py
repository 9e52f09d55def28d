"""Is a run's estimate usable? Divergence checks, resets and vision coverage.

A run is *diverged* (``metrics.json`` ``diverged``, ``lbdu run`` exit
:data:`DIVERGED_EXIT`) when any of these holds:

- ``non_finite``: NaN/inf in a pose, velocity, bias or variance (or the estimator
  stopped on one, ``result.stopped``);
- ``implausible``: a speed above :data:`MAX_SPEED_MPS` (the smoother's own reset
  bound; EuRoC and TUM-VI fly below 3 m/s), or a position more than
  :data:`MAX_OUTSIDE_GT_M` outside the ground truth's bounding box (the datasets'
  rooms and hall are < 30 m across: that far out is no drift but a lost estimate);
- ``covariance``: a position std above :data:`MAX_POSITION_STD_M`, or a negative variance;
- ``reset``: the smoother dropped its window at least once (the estimate after a
  reset restarts from dead reckoning, so the run's error is not the method's);
- ``batch_failed``: LM failed and the batch returned its initial values;
- ``imu_only``: a span longer than :data:`MAX_IMU_ONLY_S` without any feature
  observation while vision was asked for (``--vision none`` is IMU-only by choice
  and is not judged on this). The outage experiment's longest outage is 10 s; 15 s
  keeps those runs judged on their errors, while e.g. ``--vision klt`` on V1_01
  (images for the first 4.7 s of 145 s) is flagged.

Warnings (stderr) without divergence: vision ending more than
:data:`VISION_END_WARN_S` before the estimates do, and bridged IMU gaps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lbdu_gtsam.estimator import (Divergence, DivergenceKind, EstimationProblem,
                                  EstimatorResult)
from lbdu_gtsam.types import seconds

DIVERGED_EXIT = 3
MAX_SPEED_MPS = 50.0
MAX_OUTSIDE_GT_M = 20.0
MAX_POSITION_STD_M = 100.0
MAX_IMU_ONLY_S = 15.0
VISION_END_WARN_S = 5.0


@dataclass
class Health:
    """What :func:`assess` found: ``divergences`` (empty: not diverged), ``warnings``,
    ``vision_end_s`` (s from the sequence start of the last frame with a feature;
    None without vision), ``imu_only_s`` (longest span without vision, s) and
    ``imu_only_tail_s`` (from the last vision frame to the last estimate, s)."""

    divergences: list[Divergence] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    vision_end_s: float | None = None
    imu_only_s: float = 0.0
    imu_only_tail_s: float = 0.0

    @property
    def diverged(self) -> DivergenceKind | None:
        """The earliest divergence's kind (one without a time last), or None."""
        return self.divergences[0].kind if self.divergences else None

    def to_json(self, result: EstimatorResult) -> dict:
        """The ``metrics.json`` fields."""
        return {"diverged": self.diverged.value if self.diverged else None,
                "divergence": [str(d) for d in self.divergences],
                "resets": [{"keyframe": r.keyframe, "t_s": r.t_s, "reason": r.reason}
                           for r in result.resets],
                "bridged_imu_gaps": [g.to_json() for g in result.bridged_gaps],
                "vision_end_s": self.vision_end_s, "imu_only_s": self.imu_only_s,
                "imu_only_tail_s": self.imu_only_tail_s}


def _first(bad: np.ndarray, t_s: np.ndarray) -> float | None:
    return float(t_s[int(np.argmax(bad))]) if bad.any() else None


def state_checks(problem: EstimationProblem, result: EstimatorResult) -> list[Divergence]:
    """Non-finite, implausible and covariance divergences of the estimates."""
    t_s = seconds(result.t_ns, problem.seq.t0_ns)
    out = [result.stopped] if result.stopped is not None else []
    parts = [result.p_WB, result.q_WB_wxyz, result.v_WB, result.b]
    if result.cov_diag is not None:
        parts.append(result.cov_diag)
    bad = ~np.all(np.concatenate([np.isfinite(x).reshape(len(t_s), -1) for x in parts], 1), 1)
    if bad.any():
        out.append(Divergence(DivergenceKind.NON_FINITE, _first(bad, t_s),
                              f"{int(bad.sum())} of {len(t_s)} estimates non-finite"))
    with np.errstate(invalid="ignore"):
        speed = np.linalg.norm(result.v_WB, axis=1)
        fast = speed > MAX_SPEED_MPS
        if fast.any():
            out.append(Divergence(DivergenceKind.IMPLAUSIBLE, _first(fast, t_s),
                                  f"speed {speed[fast][0]:.1f} m/s > {MAX_SPEED_MPS:g} m/s"))
        gt = problem.seq.gt
        if gt is not None and len(gt.p_WB):
            lo, hi = np.nanmin(gt.p_WB, 0), np.nanmax(gt.p_WB, 0)
            outside = np.linalg.norm(np.maximum(lo - result.p_WB, 0)
                                     + np.maximum(result.p_WB - hi, 0), axis=1)
            far = outside > MAX_OUTSIDE_GT_M
            if far.any():
                out.append(Divergence(DivergenceKind.IMPLAUSIBLE, _first(far, t_s),
                                      f"position {outside[far][0]:.3g} m outside the ground "
                                      f"truth's bounding box (> {MAX_OUTSIDE_GT_M:g} m)"))
        if result.cov_diag is not None:
            var = result.cov_diag
            blown = (var.min(1) < 0) | (np.sqrt(np.abs(var[:, 6:9])).max(1) > MAX_POSITION_STD_M)
            if blown.any():
                out.append(Divergence(DivergenceKind.COVARIANCE, _first(blown, t_s),
                                      f"negative variance or position std > "
                                      f"{MAX_POSITION_STD_M:g} m"))
    return out


def vision_coverage(problem: EstimationProblem, result: EstimatorResult
                    ) -> tuple[float | None, float, float]:
    """``(vision_end_s, longest span without vision s, span after vision ended s)``
    over the estimated span; ``(None, span, span)`` without tracks or features."""
    t0, t_end = int(problem.x0.t_ns), int(result.t_ns[-1]) if len(result.t_ns) else 0
    tracks = problem.tracks
    if tracks is None or not tracks.num_obs:
        span = max(t_end - t0, 0) * 1e-9
        return None, span, span
    seen = np.asarray(tracks.frame_t_ns)[np.diff(tracks.frame_slices()) > 0]
    seen = seen[(seen >= t0) & (seen <= t_end)]
    if not len(seen):
        span = max(t_end - t0, 0) * 1e-9
        return None, span, span
    edges = np.r_[t0, seen, t_end].astype(np.int64)
    longest = float(np.diff(edges).max()) * 1e-9
    return (float(seconds(seen[-1], problem.seq.t0_ns)), longest,
            float(t_end - seen[-1]) * 1e-9)


def assess(problem: EstimationProblem, result: EstimatorResult) -> Health:
    """Every check above on one run's result."""
    h = Health(divergences=state_checks(problem, result))
    if result.resets:
        r = result.resets[0]
        h.divergences.append(Divergence(DivergenceKind.RESET, r.t_s,
                                        f"{len(result.resets)} smoother window reset(s), "
                                        f"the first: {r.reason}"))
    if result.batch_failed:
        h.divergences.append(Divergence(DivergenceKind.BATCH_FAILED, None, result.batch_failed))
    h.vision_end_s, h.imu_only_s, h.imu_only_tail_s = vision_coverage(problem, result)
    if problem.tracks is not None:
        if h.imu_only_s > MAX_IMU_ONLY_S:
            h.divergences.append(Divergence(
                DivergenceKind.IMU_ONLY, None, f"{h.imu_only_s:.1f} s without vision "
                f"(> {MAX_IMU_ONLY_S:g} s)"))
        if h.imu_only_tail_s > VISION_END_WARN_S:
            end = "no feature at all" if h.vision_end_s is None else \
                f"the last feature at {h.vision_end_s:.2f} s"
            h.warnings.append(f"vision ends {h.imu_only_tail_s:.1f} s before the estimates "
                              f"({end}): IMU only after it")
    h.divergences.sort(key=lambda d: (d.t_s is None, d.t_s or 0.0))   # earliest first
    for g in result.bridged_gaps:
        h.warnings.append(f"IMU gap bridged at {g.start_s:.3f} s (t_ns {g.t_ns}), "
                          f"{g.length_s:.3f} s long")
    return h
