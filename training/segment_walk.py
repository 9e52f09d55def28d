"""The bias-walk densities from segment-to-segment bias steps.

The multi-horizon NLL (:mod:`~lbdu_gtsam.training.horizons`) cannot see the walk:
its windows start from the bias rollout, whose start error (growing as ``T^2``)
takes what the walk (``T^3 / 3``) would within 5 s. Along a sequence that start
error is one slowly changing signal, though, and the walk is how fast it changes.
Per segment of ``segment_s`` the bias error ``db`` is fitted by generalized least
squares to the end residuals of the windows in it, ``e ~ J db + n`` (``J`` the
start-bias error's columns, ``Cov(n)`` the claimed white noise and GT floor);
adjacent segments' estimates differ with variance ``2 T q / 3 + se_i^2 + se_{i+1}^2``
(the mean of a random walk over consecutive segments: the diagnosis's bias-walk
test, :func:`lbdu_gtsam.diagnose.pipeline.residual_statistics`). The moment estimate
per axis ``q = 3 / (2 T) * mean(d^2 - se_i^2 - se_{i+1}^2)``, floored, makes that
test's chi2/dof 1 on the data it is fitted on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

SEGMENT_S = 20.0   # the diagnosis's segment (diagnose Options.segment_s)


@dataclass(frozen=True)
class SegmentBiases:
    """``db`` (S, 6) and its covariance ``cov`` (S, 6, 6) per segment; ``seq`` and
    ``index`` (S,): which sequence and which segment of it."""

    db: np.ndarray
    cov: np.ndarray
    seq: np.ndarray
    index: np.ndarray


def _gls(e: torch.Tensor, J: torch.Tensor, C: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Per-window normal equations ``J^T C^-1 J`` (M, n, n) and ``J^T C^-1 e`` (M, n)."""
    JtCi = J.mT @ torch.linalg.inv(C)
    return (JtCi @ J).numpy(), (JtCi @ e[..., None])[..., 0].numpy()


def segment_biases(e: torch.Tensor, J: torch.Tensor, C: torch.Tensor, valid: torch.Tensor,
                   seq: np.ndarray, t0_s: np.ndarray, segment_s: float = SEGMENT_S,
                   min_windows: int = 5) -> SegmentBiases:
    """GLS ``db`` of each segment from its windows' residuals ``e`` (M, 9), bias columns
    ``J`` (M, 9, 6) and noise covariances ``C`` (M, 9, 9); ``valid`` (M,) windows only,
    segments with at least ``min_windows`` of them. Decoupled as stage 3 is: the gyro
    bias from the rotation rows (which no accel bias enters), then the accel bias from
    velocity/position with the segment's gyro bias removed, so that the accel bias's
    change within a segment does not leak into the gyro estimate."""
    e, J, C = e.double(), J.double(), C.double()
    seg = np.floor(np.asarray(t0_s) / segment_s).astype(int)
    ok = valid.numpy() > 0
    keys = sorted({(int(a), int(b)) for a, b in zip(seq[ok], seg[ok])})
    members = [ok & (seq == q) & (seg == s) for q, s in keys]
    keep = [i for i, m in enumerate(members) if m.sum() >= min_windows]
    db = np.zeros((len(keep), 6))
    cov = np.zeros((len(keep), 6, 6))

    def solve(e_: torch.Tensor, J_: torch.Tensor, C_: torch.Tensor, half: slice) -> None:
        H, g = _gls(e_, J_, C_)
        for j, i in enumerate(keep):
            m = members[i]
            cov[j, half, half] = np.linalg.inv(H[m].sum(0))
            db[j, half] = cov[j, half, half] @ g[m].sum(0)
    solve(e[:, :3], J[:, :3, :3], C[:, :3, :3], slice(0, 3))
    db_g_w = np.zeros((len(e), 3))   # each window's segment gyro bias
    for j, i in enumerate(keep):
        db_g_w[members[i]] = db[j, :3]
    e_a = e[:, 3:] - (J[:, 3:, :3] @ torch.as_tensor(db_g_w)[..., None])[..., 0]
    solve(e_a, J[:, 3:, 3:], C[:, 3:, 3:], slice(3, 6))
    k = np.asarray(keys, dtype=int).reshape(-1, 2)[keep]
    return SegmentBiases(db, cov, k[:, 0], k[:, 1])


def walk_from_steps(sb: SegmentBiases, segment_s: float = SEGMENT_S) -> tuple[np.ndarray, int]:
    """(6,) walk densities squared from adjacent segments' steps (module doc), unfloored
    (0 where the steps are no larger than their estimates' errors), and the number of
    steps used."""
    adjacent = (sb.seq[1:] == sb.seq[:-1]) & (sb.index[1:] == sb.index[:-1] + 1)
    if not adjacent.any():
        return np.zeros(6), 0
    d = (sb.db[1:] - sb.db[:-1])[adjacent]
    se2 = np.diagonal(sb.cov, axis1=1, axis2=2)
    var_est = (se2[1:] + se2[:-1])[adjacent]
    q = 1.5 / segment_s * np.mean(d ** 2 - var_est, axis=0)
    return np.maximum(q, 0.0), int(adjacent.sum())
