"""Whose error is the residual: the IMU's or the ground truth's?

A noise claim is tested against residuals ``r = e_IMU + x_GT``; where the reference's
own error ``x_GT`` grows with the window (an estimated ground truth, such as EuRoC's,
whose orientation error is correlated over seconds), a chi^2 above 1 can be the
reference's. With a second, independent ground truth of the same sequence (EuRoC
V1_01 has two), the same windows' residuals against both split the variance three
ways (:func:`~lbdu_gtsam.diagnose.stats.three_cornered_hat`): the IMU's share is what
the two residual series have in common (both use the per-segment bias fitted against
the primary, so that fit's error counts as the IMU's), and the model's claim is compared
with that share, per axis and window length, the ground-truth floor left out of the claim.

A constant rotation between the two references' body frames (EuRoC V1_01's original
pose is 1.4 degrees off the re-estimate's) would grow with the rotation in each window
like a gyro misalignment and correlate with the IMU's own scale errors, against the
hat's independence: :func:`body_alignment` fits it from the references alone and the
second is rotated onto the primary's body frame first.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.diagnose import stats
from lbdu_gtsam.diagnose.residuals import (GtAtImu, InputModel, gt_at_imu, window_residuals,
                                           window_starts, window_steps)
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import GRAVITY_MPS2, GroundTruth, Sequence

BLOCKS = ("R", "v", "p")
ALIGN_WINDOW_S = 1.0


def body_alignment(primary: GroundTruth, second: GroundTruth,
                   window_s: float = ALIGN_WINDOW_S) -> np.ndarray:
    """``R_12`` (3,3), the second reference's body frame in the primary's: with
    ``R_WB2 = R_W R_WB1 R_12`` the relative rotations over a window obey
    ``Log(dR_2) = R_12^T Log(dR_1)``, fitted by Kabsch over back-to-back
    ``window_s`` windows on the common span (the world rotation ``R_W`` drops out)."""
    t0, t1 = max(primary.t_ns[0], second.t_ns[0]), min(primary.t_ns[-1], second.t_ns[-1])
    t = np.arange(t0, t1, int(window_s * 1e9), dtype=np.int64)
    R1, R2 = (so3.quat_to_matrix(g.interpolate(t, strict=False).q_WB_wxyz)
              for g in (primary, second))
    d1 = so3.log(np.swapaxes(R1[:-1], 1, 2) @ R1[1:])
    d2 = so3.log(np.swapaxes(R2[:-1], 1, 2) @ R2[1:])
    ok = np.all(np.isfinite(d1) & np.isfinite(d2), axis=1)
    if ok.sum() < 3:
        raise DataError("--second-gt", "the two ground truths overlap by fewer than three "
                        f"{window_s:g} s windows")
    U, _, Vt = np.linalg.svd(d1[ok].T @ d2[ok])
    M = Vt.T @ np.diag([1.0, 1.0, np.linalg.det(Vt.T @ U.T)]) @ U.T   # d2 = M d1
    return M.T


def aligned(primary: GroundTruth, second: GroundTruth) -> tuple[GroundTruth, np.ndarray]:
    """``second`` with its body frame rotated onto the primary's, and ``R_12``."""
    R_12 = body_alignment(primary, second)
    q = so3.quat_from_matrix(so3.quat_to_matrix(second.q_WB_wxyz) @ R_12.T)
    return dataclasses.replace(second, q_WB_wxyz=q), R_12


def _without_floor(m: InputModel) -> InputModel:
    """``m`` claiming the IMU's covariance alone (no ground-truth floor)."""
    if getattr(m, "gt_var", None) is None:
        return m
    bare = copy.copy(m)
    bare.gt_var = None
    return bare


@dataclasses.dataclass(frozen=True)
class _Pair:
    """One sequence against both references: ``seq_b`` is ``seq`` with the (aligned)
    second ground truth, the same samples (so the model's cache holds); ``gt_a``,
    ``gt_b`` each reference at the IMU stamps."""

    seq: Sequence
    seq_b: Sequence
    gt_a: GtAtImu
    gt_b: GtAtImu


def _pair(seq: Sequence, second: GroundTruth) -> _Pair:
    seq_b = dataclasses.replace(seq, gt=second)
    return _Pair(seq, seq_b, gt_at_imu(seq), gt_at_imu(seq_b))


def _paired(pair: _Pair, window_s: float, bias, model, gravity: float):
    """Residual rows (W,9) against the primary and the second reference, the claimed
    variances (W,9), for back-to-back windows both references cover."""
    seq, seq_b, gt_a, gt_b = pair.seq, pair.seq_b, pair.gt_a, pair.gt_b
    L = window_steps(seq, window_s)
    starts = window_starts(gt_a.ok & gt_b.ok, L)
    m = _without_floor(model(seq))
    t0 = (seq.imu.t_ns[starts] - seq.t0_ns) * 1e-9
    b = bias.at(seq.name, t0)
    wa = window_residuals(seq, gt_a, starts, L, m, bias=b, gravity=gravity)
    wb = window_residuals(seq_b, gt_b, starts, L, m, bias=b, with_cov=False, gravity=gravity)
    return wa.r, wb.r, np.diagonal(wa.cov, axis1=1, axis2=2)


def reference_split(seqs: list[Sequence], second_gt: dict[str, GroundTruth],
                    windows_s: tuple[float, ...], bias, model,
                    gravity: float = GRAVITY_MPS2) -> list[dict]:
    """Per window length: for each block ``R``/``v``/``p`` and axis, the rms of the
    residual against each reference, the hat's IMU, primary and second reference
    standard deviations (NaN where a variance came out negative), the claimed standard
    deviation (the model's covariance without the ground-truth floor), and
    ``imu_over_claim`` (and its standard error), the IMU's variance over the claimed one
    summed over axes (the chi^2/dof the claim would have against an error-free
    reference), ``primary_over_claim`` the same of the residual against the primary
    reference alone (diagonal, so not the whitened chi^2 of the statistics); the second
    reference's fitted body rotation (:func:`aligned`), mrad."""
    missing = [s.name for s in seqs if s.name not in second_gt]
    if missing:
        raise DataError("--second-gt", f"no second ground truth for {', '.join(missing)}")
    pairs, R_12 = [], {}
    for s in seqs:
        second, R_12[s.name] = aligned(s.gt, second_gt[s.name])
        pairs.append(_pair(s, second))
    out = []
    for w in windows_s:
        ra, rb, cv, ser = [], [], [], []
        for i, pair in enumerate(pairs):
            a, b, c = _paired(pair, w, bias, model, gravity)
            ra.append(a), rb.append(b), cv.append(c), ser.append(np.full(len(a), i))
        ra, rb, cv, ser = (np.concatenate(x) for x in (ra, rb, cv, ser))
        hat = stats.three_cornered_hat(ra, rb, ser)
        claim = cv.mean(0)
        blocks = {}
        for k, name in enumerate(BLOCKS):
            s = slice(3 * k, 3 * k + 3)
            blocks[name] = {
                "rms_primary": _sd(np.mean(ra[:, s] ** 2, 0)),
                "rms_second": _sd(np.mean(rb[:, s] ** 2, 0)),
                "sigma_imu": _sd(hat.var_sensor[s]), "se_var_imu": hat.se_sensor[s].tolist(),
                "sigma_primary_ref": _sd(hat.var_ref_a[s]),
                "sigma_second_ref": _sd(hat.var_ref_b[s]),
                "sigma_claim": _sd(claim[s]),
                "imu_over_claim": float(hat.var_sensor[s].sum() / claim[s].sum()),
                # Cross-axis covariance of the estimates ignored.
                "imu_over_claim_se": float(np.sqrt(np.sum(hat.se_sensor[s] ** 2))
                                           / claim[s].sum()),
                "primary_over_claim": float(np.mean(ra[:, s] ** 2, 0).sum() / claim[s].sum())}
        out.append({"window_s": w, "n_windows": hat.n, "blocks": blocks,
                    "second_body_rotation_mrad": {k: (1e3 * so3.log(R)).tolist()
                                                  for k, R in R_12.items()}})
    return out


def _sd(var: np.ndarray) -> list[float]:
    v = np.asarray(var, float)
    return np.where(v >= 0, np.sqrt(np.abs(v)), np.nan).tolist()


def claims(split: list[dict]) -> list[str]:
    """One sentence per window: the gyro and accel claims against the IMU's share."""
    lines = []
    for e in split:
        r, v = e["blocks"]["R"], e["blocks"]["v"]
        lines.append(
            f"{e['window_s']:g} s windows, with the reference's error split off (two ground "
            f"truths, {e['n_windows']} windows): gyro IMU/claim variance "
            f"{r['imu_over_claim']:.2f} ± {r['imu_over_claim_se']:.2f} (against the primary "
            f"reference {r['primary_over_claim']:.2f}), accel {v['imu_over_claim']:.2f} ± "
            f"{v['imu_over_claim_se']:.2f} ({v['primary_over_claim']:.2f})")
    return lines
