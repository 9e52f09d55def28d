"""Putting an estimate next to its ground truth: association in time, alignment in space.

Association pairs estimate poses with ground-truth poses by timestamp (int64 ns):

- ``"nearest"`` (default): nearest neighbour within ``max_diff_s``, one-to-one, as
  evo's ``sync.associate_trajectories`` with ``SyncMethod.nearest_time`` (the
  ``evo_ape`` default), so numbers compare with evo's. With a 200 Hz ground truth
  a pair is at most 2.5 ms apart.
- ``"interp"``: the ground truth interpolated at every estimate stamp
  (:meth:`GroundTruth.interpolate` with ``strict=False``: slerp / linear, never
  across a gap or outside the span). No time offset at all, which suits a dense
  (200 Hz) ground truth; stamps it cannot cover are dropped (evo's
  ``SyncMethod.interpolation`` instead clamps stamps within ``max_diff`` of
  either end to the end pose).

Alignment is Umeyama's closed form (PAMI 1991) over the associated positions, in
SE(3) (default, as the paper), Sim(3) (also scale, for monocular estimates) or
none. The result maps the estimate's world frame into the ground truth's:
``p' = s R p + t``, ``R_WB' = R R_WB``.

Conditioning (:func:`align_poses`). Positions fix the rotation only as well as
they spread: for residuals of per-axis std ``sigma`` the least-squares rotation has
covariance ``sigma^2 (tr(S) I - S)^-1``, ``S`` the scatter matrix of the centered
estimate positions times ``s^2`` (the Fisher information of point registration,
``y = s R x + t``). Its worst axis is the path's main direction, with std
``sigma / sqrt(l2 + l3)`` (``l1 >= l2 >= l3`` the eigenvalues of ``S``, i.e. the
squared singular values of the centered, scaled positions). ``sigma^2`` is
estimated from the fit's residuals, ``sum ||r||^2 / (3N - k)`` with ``k`` = 6
(se3) or 7 (sim3) fitted parameters. When that std exceeds
:data:`MAX_ALIGN_ROT_STD_DEG` (or fewer than 3 poses, or all on one line) the
rotation is arbitrary, and so would be the AOE: the estimate is aligned on its
first pose instead (evo's ``--align_origin``: ``R = R_gt0 R_est0^T``, the first
poses coincide, scale 1), for APE and AOE alike, and the result says why.

The residuals are taken as independent: a drifting estimate's are not, and then
the std is optimistic (N correlated errors weigh as fewer), but it is never
blind to a path that does not spread. Measured (std; AOE se3 -> after the
fallback, and in brackets with no alignment, ``--init gt`` runs being in the
ground truth's frame): first 2 s of V1_01, standing, ``lbdu run`` MSCKF: 16 deg,
118 -> 0.39 (0.39) deg; its ground truth with a planted 0.5 deg/s drift: 30 deg
(20 Hz) and 9.6 deg (200 Hz), 34.8 -> 0.58 deg (planted 0.58); 3 poses over 10 s:
13 deg, over 60 s: 98 deg. Kept se3, 30 s runs: MSCKF EuRoC MH_04 0.08 deg, V1_02
0.12, V2_02 0.19 (smoother 0.18), TUM-VI room1 0.69, room5 1.2 (AOE 15.9 deg; 0.89
unaligned: its 0.47 m drift on a path 0.18 m off a line turns the fit); V1_01's
two real ground truths 0.025 deg.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import GroundTruth

ALIGNMENTS = ("se3", "sim3", "none")
ASSOCIATIONS = ("nearest", "interp")
# Largest 1-sigma uncertainty of the aligning rotation, deg, before it counts as arbitrary:
# the size of the orientation errors an AOE is there to measure (a VIO's: 1-5 deg). The
# shared real runs stay below 1.2 deg, the static and 3-pose spans above 15 (module doc).
MAX_ALIGN_ROT_STD_DEG = 5.0


@dataclass(frozen=True)
class AlignmentResult:
    """Similarity ``p_gt ~ s R p_est + t``: ``R`` (3,3), ``t`` (3,) m, ``s`` scale."""

    R: np.ndarray
    t: np.ndarray
    s: float
    method: str
    # The 1-sigma uncertainty of R about its worst axis (module doc), deg; None: not fitted.
    rot_std_deg: float | None = None
    # Why the requested alignment was replaced by the first-pose one ('origin').
    fallback: str | None = None

    @property
    def description(self) -> str:
        """One line: ``se3``, or ``origin (ill-conditioned se3: ...)``."""
        return self.method if self.fallback is None else f"{self.method} ({self.fallback})"

    def apply(self, p: np.ndarray, R_WB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Aligned positions (N,3) m and orientations (N,3,3) of an estimate."""
        return self.s * p @ self.R.T + self.t, self.R @ R_WB

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 similarity ``[[s R, t], [0, 1]]``."""
        T = np.eye(4)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T


def umeyama(p_src: np.ndarray, p_dst: np.ndarray, *, with_scale: bool = False) -> AlignmentResult:
    """Least-squares ``(R, t, s)`` minimising ``sum ||p_dst - (s R p_src + t)||^2``.

    ``p_src``, ``p_dst``: (N,3) corresponding points. Raises :class:`DataError`
    when the points do not fix a rotation (fewer than 3, or all on one line).
    """
    p_src = np.asarray(p_src, dtype=float)
    p_dst = np.asarray(p_dst, dtype=float)
    if p_src.shape != p_dst.shape or p_src.ndim != 2 or p_src.shape[1] != 3:
        raise ValueError(f"need two (N,3) arrays, got {p_src.shape} and {p_dst.shape}")
    n = len(p_src)
    mu_src, mu_dst = p_src.mean(0), p_dst.mean(0)
    x, y = p_src - mu_src, p_dst - mu_dst
    cov = y.T @ x / n  # Umeyama eq. 38
    U, d, Vt = np.linalg.svd(cov)
    # Rank >= 2 fixes the rotation: the third axis follows from the other two.
    if n < 3 or np.count_nonzero(d > 1e-12 * max(d[0], 1e-300)) < 2:
        raise DataError("alignment", f"{n} associated positions do not fix a rotation "
                        "(need at least 3 not on one line); use --align none")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0  # a rotation, not a reflection
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / (np.sum(x * x) / n)) if with_scale else 1.0
    return AlignmentResult(R, mu_dst - s * R @ mu_src, s, "sim3" if with_scale else "se3")


def align(p_est: np.ndarray, p_gt: np.ndarray, method: str = "se3") -> AlignmentResult:
    """Alignment of associated estimate positions to ground truth: 'se3', 'sim3' or 'none'."""
    if method == "none":
        return AlignmentResult(np.eye(3), np.zeros(3), 1.0, "none")
    if method not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {method!r}")
    return umeyama(p_est, p_gt, with_scale=method == "sim3")


def rotation_std_deg(p_src: np.ndarray, p_dst: np.ndarray, al: AlignmentResult) -> float:
    """1-sigma uncertainty, deg, of ``al.R`` about its worst axis (module doc)."""
    n = len(p_dst)
    res = p_dst - (al.s * p_src @ al.R.T + al.t)
    k = 7 if al.method == "sim3" else 6
    sigma2 = float(np.sum(res * res)) / max(3 * n - k, 1)
    # The fit moves s * p_src: its spread is the lever that fixes the rotation.
    lam = (al.s * np.linalg.svd(p_src - p_src.mean(0), compute_uv=False)) ** 2
    perp = float(lam[1] + lam[2])
    if perp <= 0.0:
        return float("inf")
    return float(np.degrees(np.sqrt(sigma2 / perp)))


def origin_alignment(p_est: np.ndarray, R_est: np.ndarray, p_gt: np.ndarray,
                     R_gt: np.ndarray, why: str, rot_std_deg: float | None = None
                     ) -> AlignmentResult:
    """The rigid motion that puts the estimate's first pose on the ground truth's first;
    ``why`` and ``rot_std_deg`` describe the fit it replaces."""
    R = R_gt[0] @ R_est[0].T
    return AlignmentResult(R, p_gt[0] - R @ p_est[0], 1.0, "origin", rot_std_deg, why)


def align_poses(p_est: np.ndarray, R_est: np.ndarray, p_gt: np.ndarray, R_gt: np.ndarray,
                method: str = "se3") -> AlignmentResult:
    """:func:`align`, falling back to :func:`origin_alignment` when ill-conditioned.

    Poses: positions (N,3) m, orientations ``R_WB`` (N,3,3), associated row by row.
    """
    if method == "none":
        return align(p_est, p_gt, method)
    with np.errstate(over="ignore"):
        overflow = not np.isfinite(np.sum(np.square(p_est)))
    if overflow:
        # Positions whose squares overflow: no alignment is meaningful, the first pose's neither.
        raise DataError("estimate", f"positions up to {np.max(np.abs(p_est)):.3g} m cannot be "
                        "aligned: the estimator diverged", field="p_WB")
    try:
        al = align(p_est, p_gt, method)
    except DataError:
        return origin_alignment(p_est, R_est, p_gt, R_gt, f"ill-conditioned {method}: "
                                f"{len(p_est)} poses do not fix a rotation (fewer than 3, or "
                                "all on one line)")
    std = rotation_std_deg(p_est, p_gt, al)
    if std <= MAX_ALIGN_ROT_STD_DEG:
        return AlignmentResult(al.R, al.t, al.s, al.method, rot_std_deg=std)
    lam = np.linalg.svd(p_gt - p_gt.mean(0), compute_uv=False) ** 2 / len(p_gt)
    return origin_alignment(p_est, R_est, p_gt, R_gt, f"ill-conditioned {method}: the rotation "
                            f"is fixed only to +-{std:.3g} deg > {MAX_ALIGN_ROT_STD_DEG:g} deg; "
                            f"the {len(p_gt)} ground-truth positions lie within "
                            f"{np.sqrt(lam[1] + lam[2]):.3g} m (RMS) of a line", std)


def _subset(traj: GroundTruth, idx: np.ndarray) -> GroundTruth:
    def take(x: np.ndarray | None) -> np.ndarray | None:
        return None if x is None else x[idx]

    return GroundTruth(traj.t_ns[idx], traj.p_WB[idx], traj.q_WB_wxyz[idx], take(traj.v_WB),
                       take(traj.b_g), take(traj.b_a), traj.gap_threshold_s)


def nearest_pairs(t_a_ns: np.ndarray, t_b_ns: np.ndarray,
                  max_diff_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` pairing each stamp of ``t_a_ns`` with its nearest in ``t_b_ns``.

    Both sorted, int64 ns. Pairs further apart than ``max_diff_ns`` are dropped;
    when several ``a`` stamps pick the same ``b`` stamp only the closest keeps it,
    so the pairing is one-to-one. On a tie the earlier ``b`` stamp wins, as in evo.
    """
    t_a = np.asarray(t_a_ns, dtype=np.int64)
    t_b = np.asarray(t_b_ns, dtype=np.int64)
    if len(t_a) == 0 or len(t_b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    hi = np.clip(np.searchsorted(t_b, t_a, side="right"), 0, len(t_b) - 1)
    lo = np.clip(hi - 1, 0, None)
    d_hi = np.abs(t_b[hi] - t_a)
    d_lo = np.abs(t_a - t_b[lo])
    ib = np.where(d_lo <= d_hi, lo, hi)
    dt = np.minimum(d_lo, d_hi)
    ok = dt <= max_diff_ns
    ia, ib, dt = np.nonzero(ok)[0], ib[ok], dt[ok]
    # One-to-one: sort by (ib, dt) and keep the first of each ib.
    order = np.lexsort((dt, ib))
    first = np.diff(ib[order], prepend=-1) != 0
    keep = np.sort(order[first])
    return ia[keep], ib[keep]


def associate(est: GroundTruth, gt: GroundTruth, *, method: str = "nearest",
              max_diff_s: float = 0.01) -> tuple[GroundTruth, GroundTruth]:
    """Synchronised copies ``(est, gt)`` of equal length, in time order.

    ``nearest`` starts from the trajectory with fewer poses (the estimate on a
    tie), like evo, so none of the sparser one's poses is lost; the estimate keeps
    its own stamps. ``interp`` keeps the estimate stamps and interpolates the
    ground truth there. Raises :class:`DataError` when nothing associates.
    """
    if method not in ASSOCIATIONS:
        raise ValueError(f"association must be one of {ASSOCIATIONS}, got {method!r}")
    finite = np.all(np.isfinite(est.p_WB), axis=1) & np.all(np.isfinite(est.q_WB_wxyz), axis=1)
    if not np.all(finite):
        # A diverged estimate has no meaningful error; say where it broke, not an SVD failure.
        bad = int(est.t_ns[np.argmin(finite)])
        raise DataError("estimate", f"non-finite pose at t={bad} ns "
                        f"({int((~finite).sum())} of {len(est)} poses): the estimator diverged",
                        field="p_WB/q_WB")
    if method == "interp":
        gt_at = gt.interpolate(est.t_ns, strict=False)
        ok = np.nonzero(np.all(np.isfinite(gt_at.p_WB), axis=1))[0]
        est_s, gt_s = _subset(est, ok), _subset(gt_at, ok)
    else:
        max_diff_ns = int(round(max_diff_s * 1e9))
        if len(est) > len(gt):
            ig, ie = nearest_pairs(gt.t_ns, est.t_ns, max_diff_ns)
        else:
            ie, ig = nearest_pairs(est.t_ns, gt.t_ns, max_diff_ns)
        est_s, gt_s = _subset(est, ie), _subset(gt, ig)
    if len(est_s) == 0:
        how = ("inside the ground-truth coverage" if method == "interp"
               else f"within {max_diff_s} s of a ground-truth stamp")
        raise DataError("association", f"no estimate pose {how}: estimate spans "
                        f"[{est.t_ns[0]}, {est.t_ns[-1]}] ns, ground truth "
                        f"[{gt.t_ns[0]}, {gt.t_ns[-1]}] ns (same clock?)")
    return est_s, gt_s
