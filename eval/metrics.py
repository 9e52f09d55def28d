"""Absolute and relative trajectory errors, as the paper defines them (eqs. abs, rel).

All functions take associated arrays (row k of the estimate and of the ground
truth belong to one stamp, see :func:`lbdu_gtsam.eval.align.associate`) in one
world frame, i.e. after alignment; :func:`evaluate` chains the three steps.

- APE (m) = RMSE of ``||p_est - p_gt||``; AOE (deg) = RMSE of ``||Log(R_est^T R_gt)||``.
  evo's ``APE`` with ``translation_part`` / ``rotation_angle_deg`` computes the
  same quantities (its angle comes from scipy's rotation vector; ours from
  :func:`lbdu_gtsam.so3.log`, which is the same angle).
- RPE (m) / ROE (deg) = *mean* ``||p_e||`` / ``||Log(R_e)||`` of
  ``T_e = dT_gt^-1 dT_est``, ``dT = T_i^-1 T_j``, over ground-truth segments of
  path length ``d``: one segment per start index ``i`` (overlapping), ending at
  the first ``j`` whose ground-truth path length from ``i`` is ``>= d``.

How evo's ``RPE(delta=d, delta_unit=Unit.meters)`` picks pairs
(``filters.filter_pairs_by_path``), and so how it differs:

- ``all_pairs=False`` (default): consecutive, non-overlapping segments
  ``0 -> j_1 -> j_2 ...``, each ending at the first pose whose accumulated path
  is ``>= d``. With ``pairs_from_reference=True`` these are exactly our
  segments started at ``i = 0, j_1, j_2, ...``: a subset of ours, with the same
  error per segment. Without it (evo's default) the path is measured on the
  *estimate*, which lets the estimate's own errors choose the segments.
- ``all_pairs=True``: one segment per start, but ending at the ``j`` whose path
  is *closest* to ``d``, accepted within ``rel_delta_tol * d`` (10 %), so
  segments may be shorter than ``d``; ours never are.

evo reports RMSE, mean, median, ... of the per-segment errors; the paper's RPE
and ROE are the mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.eval.align import AlignmentResult, align_poses, associate
from lbdu_gtsam.types import GroundTruth


def _angle_deg(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.linalg.norm(so3.log(R), axis=-1))


def accumulated_path(p: np.ndarray) -> np.ndarray:
    """Path length from the first position to each position, (N,) m."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]


def path_length(p: np.ndarray) -> float:
    """Total path length of positions (N,3), m."""
    return float(accumulated_path(p)[-1]) if len(p) else 0.0


@dataclass(frozen=True)
class AbsoluteErrors:
    """APE (m) and AOE (deg) over ``n`` associated poses, with the per-pose errors."""

    ape_m: float
    aoe_deg: float
    pos_err_m: np.ndarray
    rot_err_deg: np.ndarray

    @property
    def n(self) -> int:
        return len(self.pos_err_m)


@dataclass(frozen=True)
class RelativeErrors:
    """RPE (m) and ROE (deg), the means over segments ``i[s] -> j[s]`` of path length ``delta_m``.

    NaN when no segment is that long (``n == 0``).
    """

    delta_m: float
    rpe_m: float
    roe_deg: float
    i: np.ndarray
    j: np.ndarray
    trans_err_m: np.ndarray
    rot_err_deg: np.ndarray

    @property
    def n(self) -> int:
        return len(self.i)


def absolute_errors(p_est: np.ndarray, R_est: np.ndarray, p_gt: np.ndarray,
                    R_gt: np.ndarray) -> AbsoluteErrors:
    """APE / AOE of aligned estimate poses (N,3), (N,3,3) against ground truth."""
    pos = np.linalg.norm(p_est - p_gt, axis=1)
    rot = _angle_deg(np.swapaxes(R_est, -1, -2) @ R_gt)
    return AbsoluteErrors(float(np.sqrt(np.mean(pos ** 2))), float(np.sqrt(np.mean(rot ** 2))),
                          pos, rot)


def segment_pairs(p_gt: np.ndarray, delta_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(i, j)``: for every start ``i``, the first ``j`` with path length ``>= delta_m``.

    Starts whose remaining path is shorter than ``delta_m`` have no segment.
    """
    if delta_m <= 0:
        raise ValueError(f"segment length must be > 0 m, got {delta_m}")
    cum = accumulated_path(p_gt)
    j = np.searchsorted(cum, cum + delta_m, side="left")
    i = np.nonzero(j < len(cum))[0]
    return i, j[i]


def relative_errors(p_est: np.ndarray, R_est: np.ndarray, p_gt: np.ndarray, R_gt: np.ndarray,
                    delta_m: float = 1.0,
                    pairs: tuple[np.ndarray, np.ndarray] | None = None) -> RelativeErrors:
    """RPE / ROE over ground-truth segments of ``delta_m`` (default :func:`segment_pairs`)."""
    i, j = segment_pairs(p_gt, delta_m) if pairs is None else pairs

    def increment(p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # dT = T_i^-1 T_j
        Ri_T = np.swapaxes(R[i], -1, -2)
        return Ri_T @ R[j], np.einsum("nab,nb->na", Ri_T, p[j] - p[i])

    dR_gt, dp_gt = increment(p_gt, R_gt)
    dR_est, dp_est = increment(p_est, R_est)
    # T_e = dT_gt^-1 dT_est
    dR_gt_T = np.swapaxes(dR_gt, -1, -2)
    trans = np.linalg.norm(np.einsum("nab,nb->na", dR_gt_T, dp_est - dp_gt), axis=1)
    rot = _angle_deg(dR_gt_T @ dR_est)
    if len(i) == 0:
        return RelativeErrors(float(delta_m), float("nan"), float("nan"), i, j, trans, rot)
    return RelativeErrors(float(delta_m), float(np.mean(trans)), float(np.mean(rot)), i, j,
                          trans, rot)


@dataclass(frozen=True)
class Coverage:
    """How much of an estimate the ground truth scores: ``gt_covered_s`` of its
    ``est_span_s`` s lie inside the ground-truth span; ``n_scored`` of ``n_estimates``
    poses were associated."""

    est_span_s: float
    gt_covered_s: float
    n_estimates: int
    n_scored: int

    @property
    def scored_fraction(self) -> float:
        return self.n_scored / self.n_estimates

    def summary(self) -> str:
        return (f"ground truth covers {self.gt_covered_s:.1f} s of the estimate's "
                f"{self.est_span_s:.1f} s; {self.n_scored} of {self.n_estimates} estimates "
                f"scored ({self.scored_fraction:.1%})")


def coverage(est: GroundTruth, gt: GroundTruth, n_scored: int) -> Coverage:
    """The :class:`Coverage` of ``est`` by ``gt`` when ``n_scored`` poses associated."""
    lo, hi = max(est.t_ns[0], gt.t_ns[0]), min(est.t_ns[-1], gt.t_ns[-1])
    return Coverage(float(est.t_ns[-1] - est.t_ns[0]) * 1e-9, max(float(hi - lo) * 1e-9, 0.0),
                    len(est), n_scored)


@dataclass(frozen=True)
class Evaluation:
    """Everything :func:`evaluate` measured; :meth:`to_dict` gives the JSON form."""

    alignment: AlignmentResult
    absolute: AbsoluteErrors
    relative: RelativeErrors
    association: str
    path_length_m: float
    duration_s: float
    coverage: Coverage

    @property
    def n_associated(self) -> int:
        return self.absolute.n

    def to_dict(self) -> dict:
        def nan_none(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None  # JSON has no NaN

        return {
            "ape_m": nan_none(self.absolute.ape_m), "aoe_deg": nan_none(self.absolute.aoe_deg),
            "rpe_m": nan_none(self.relative.rpe_m), "roe_deg": nan_none(self.relative.roe_deg),
            "delta_m": self.relative.delta_m, "n_segments": self.relative.n,
            "n_associated": self.n_associated, "path_length_m": self.path_length_m,
            "duration_s": self.duration_s, "association": self.association,
            "align": self.alignment.method, "alignment": self.alignment.description,
            "align_rot_std_deg": (None if self.alignment.rot_std_deg is None
                                  else nan_none(self.alignment.rot_std_deg)),
            "align_scale": self.alignment.s,
            "align_R": self.alignment.R.tolist(), "align_t_m": self.alignment.t.tolist(),
            "est_span_s": self.coverage.est_span_s, "gt_covered_s": self.coverage.gt_covered_s,
            "n_estimates": self.coverage.n_estimates,
            "scored_fraction": self.coverage.scored_fraction,
        }


@dataclass(frozen=True)
class AlignedPair:
    """Associated stamps ``t_ns`` (estimate clock) and the aligned estimate and ground-truth
    poses: positions (N,3) m, orientations ``R_WB`` (N,3,3)."""

    t_ns: np.ndarray
    alignment: AlignmentResult
    p_est: np.ndarray
    R_est: np.ndarray
    p_gt: np.ndarray
    R_gt: np.ndarray


def aligned_pair(est: GroundTruth, gt: GroundTruth, *, align_method: str = "se3",
                 association: str = "nearest", max_diff_s: float = 0.01) -> AlignedPair:
    """Associate (see :func:`~lbdu_gtsam.eval.align.associate`), then align."""
    est_s, gt_s = associate(est, gt, method=association, max_diff_s=max_diff_s)
    al = align_poses(est_s.p_WB, est_s.R_WB, gt_s.p_WB, gt_s.R_WB, align_method)
    p_est, R_est = al.apply(est_s.p_WB, est_s.R_WB)
    return AlignedPair(est_s.t_ns, al, p_est, R_est, gt_s.p_WB, gt_s.R_WB)


def evaluate(est: GroundTruth, gt: GroundTruth, *, align_method: str = "se3",
             delta_m: float = 1.0, association: str = "nearest",
             max_diff_s: float = 0.01) -> Evaluation:
    """Associate, align, then APE / AOE / RPE / ROE of an estimate against ground truth.

    RPE / ROE use the aligned estimate: SE(3) alignment leaves them unchanged,
    Sim(3) corrects the scale first. An ill-conditioned alignment falls back to the
    first pose (:func:`~lbdu_gtsam.eval.align.align_poses`), which ``alignment`` says.
    """
    a = aligned_pair(est, gt, align_method=align_method, association=association,
                     max_diff_s=max_diff_s)
    return Evaluation(
        a.alignment, absolute_errors(a.p_est, a.R_est, a.p_gt, a.R_gt),
        relative_errors(a.p_est, a.R_est, a.p_gt, a.R_gt, delta_m), association,
        path_length(a.p_gt), float(a.t_ns[-1] - a.t_ns[0]) * 1e-9,
        coverage(est, gt, len(a.t_ns)))
