"""Differentiable IMU preintegration and its error covariance, in torch (training side).

From a window start ``i`` with corrected inputs ``w_k = w~_k - b_g,k`` (rad/s) and
``a_k = a~_k - b_a,k`` (m/s^2), held constant over ``dt_k`` (s)::

    dR_{k+1} = dR_k Exp(w_k dt_k)
    dv_{k+1} = dv_k + dR_k a_k dt_k
    dp_{k+1} = dp_k + dv_k dt_k + 1/2 dR_k a_k dt_k^2

in the body frame at ``i`` (gravity-free), and the error covariance of
``xi = [dphi, dv, dp]`` (right perturbation of ``dR``, additive on ``dv, dp``)::

    Sigma_{k+1} = A_k Sigma_k A_k^T + B_k Q_k B_k^T,   Q_k = diag(psd_k) / dt_k

with ``psd_k`` (6,) continuous-time densities squared, gyro then accel, from
``Sigma_0`` (zero, or ``cov0``: an error of the start state, which this recursion
carries into every sample exactly as the residuals against it see it).

GTSAM 4.3 (pip) is built with *tangent* preintegration: it integrates
``theta_{k+1} = theta_k + J_r(theta_k)^-1 w_k dt_k`` instead of the exact
composition above, so its deltas agree with these to second order in ``w dt``
(about 5e-6 over 1.5 s of EuRoC), not to round-off; its ``residualCovariance()``
equals ``diag(I, dR^T, dR^T) Sigma diag(I, dR, dR)`` reordered to [rot, pos, vel]
to the same order. ``tests/test_preintegration.py`` checks both, and the exact
recursion against ``gtsam.NavState.retract``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lbdu_gtsam import torch_so3
from lbdu_gtsam.types import GRAVITY_MPS2


@dataclass
class Preintegrated:
    """Increments at every sample of a window, index 0 = the start (identity).

    ``dR`` (..., N+1, 3, 3), ``dv``/``dp`` (..., N+1, 3), ``t`` (..., N+1) s since
    the start, ``cov`` (..., N+1, 9, 9) in [phi, v, p] order or None.
    """

    dR: torch.Tensor
    dv: torch.Tensor
    dp: torch.Tensor
    t: torch.Tensor
    cov: torch.Tensor | None = None


def preintegrate(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor,
                 noise_psd: torch.Tensor | None = None,
                 cov0: torch.Tensor | None = None, scan: bool = True) -> Preintegrated:
    """Preintegrate ``w``, ``a`` (..., N, 3) over ``dt`` (..., N) s (broadcast).

    With ``noise_psd`` (..., N, 6) also propagate the 9x9 covariance from ``cov0``
    (..., 9, 9) (default zero). ``noise_psd`` may carry extra leading dims
    (S, ..., N, 6): S covariances are then propagated along one set of increments.

    The increments are evaluated as prefix products (:func:`prefix_products`) and
    cumulative sums, the covariance from per-sample ``A_k``, ``B_k Q_k B_k^T`` built
    all at once: the same arithmetic up to the order of the matrix products
    (round-off), with ``log2 N`` batched steps for the increments instead of ``N``.
    ``scan=False``: :func:`preintegrate_sequential`, the sample-by-sample reference.
    """
    if not scan:
        return preintegrate_sequential(w, a, dt, noise_psd, cov0)
    batch = w.shape[:-2]
    n = w.shape[-2]
    dt = torch.broadcast_to(dt, (*batch, n))
    h = dt[..., None]
    phi = w * h
    dRk = torch_so3.exp(phi)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(*batch, 1, 3, 3)
    R = torch.cat([eye, prefix_products(dRk)], -3)          # (..., N+1, 3, 3)
    Ra = (R[..., :-1, :, :] @ a[..., None])[..., 0]         # R_k a_k
    v = partial_sums(Ra * h)
    p = partial_sums(v[..., :-1, :] * h + 0.5 * Ra * h * h)
    t = partial_sums(dt[..., None])[..., 0]
    cov = None
    if noise_psd is not None:
        A, Q = _error_transition(R[..., :-1, :, :], a, phi, dRk, h, noise_psd)
        cov = _propagate_cov(A, Q, cov0)
    return Preintegrated(R, v, p, t, cov)


def prefix_products(M: torch.Tensor) -> torch.Tensor:
    """``P_k = M_0 M_1 ... M_k`` along dim -3 of ``M`` (..., N, d, d): Hillis-Steele
    scan, ``ceil(log2 N)`` batched matrix products."""
    P, shift, n = M, 1, M.shape[-3]
    while shift < n:
        P = torch.cat([P[..., :shift, :, :], P[..., :-shift, :, :] @ P[..., shift:, :, :]], -3)
        shift *= 2
    return P


def partial_sums(x: torch.Tensor) -> torch.Tensor:
    """(..., N, d) increments -> (..., N+1, d) partial sums ``sum_{j<k} x_j``, from 0."""
    return torch.cat([torch.zeros_like(x[..., :1, :]), torch.cumsum(x, -2)], -2)


def _error_transition(R: torch.Tensor, a: torch.Tensor, phi: torch.Tensor, dRk: torch.Tensor,
                      h: torch.Tensor, noise_psd: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample ``A_k`` (..., N, 9, 9) and ``B_k Q_k B_k^T`` (S.., N, 9, 9) of the
    covariance recursion (module doc), all samples at once."""
    batch_n = a.shape[:-1]
    hh = h[..., None]
    eye3 = torch.eye(3, dtype=a.dtype, device=a.device)
    RaX = R @ torch_so3.hat(a)
    A = torch.eye(9, dtype=a.dtype, device=a.device).repeat(*batch_n, 1, 1)
    A[..., 0:3, 0:3] = dRk.transpose(-1, -2)
    A[..., 3:6, 0:3] = -RaX * hh
    A[..., 6:9, 0:3] = -0.5 * RaX * hh * hh
    A[..., 6:9, 3:6] = eye3 * hh
    B = torch.zeros(*batch_n, 9, 6, dtype=a.dtype, device=a.device)
    B[..., 0:3, 0:3] = torch_so3.right_jacobian(phi) * hh
    B[..., 3:6, 3:6] = R * hh
    B[..., 6:9, 3:6] = 0.5 * R * hh * hh
    q = noise_psd / h  # discrete covariance, diagonal
    return A, (B * q[..., None, :]) @ B.transpose(-1, -2)


def _propagate_cov(A: torch.Tensor, Q: torch.Tensor, cov0: torch.Tensor | None) -> torch.Tensor:
    """``S_{k+1} = A_k S_k A_k^T + Q_k`` from ``S_0 = cov0`` (or 0): (S.., N+1, 9, 9)."""
    S = torch.zeros(*torch.broadcast_shapes(A.shape[:-3], Q.shape[:-3]), 9, 9,
                    dtype=A.dtype, device=A.device)
    if cov0 is not None:
        S = S + cov0
    covs = [S]
    for k in range(A.shape[-3]):
        Ak = A[..., k, :, :]
        S = Ak @ S @ Ak.transpose(-1, -2) + Q[..., k, :, :]
        covs.append(S)
    return torch.stack(covs, -3)


def preintegrate_sequential(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor,
                 noise_psd: torch.Tensor | None = None,
                 cov0: torch.Tensor | None = None) -> Preintegrated:
    """Preintegrate ``w``, ``a`` (..., N, 3) over ``dt`` (..., N) s (broadcast).

    With ``noise_psd`` (..., N, 6) also propagate the 9x9 covariance from ``cov0``
    (..., 9, 9) (default zero). ``noise_psd`` may carry extra leading dims
    (S, ..., N, 6): S covariances are then propagated along one set of increments.

    Sample by sample, as the module doc writes the recursion: the reference that
    :func:`preintegrate` is tested and benchmarked against.
    """
    batch = w.shape[:-2]
    n = w.shape[-2]
    dt = torch.broadcast_to(dt, (*batch, n))
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    R = eye.expand(*batch, 3, 3)
    v = torch.zeros(*batch, 3, dtype=w.dtype, device=w.device)
    p = torch.zeros_like(v)
    t = torch.zeros(batch, dtype=w.dtype, device=w.device)
    Rs, vs, ps, ts = [R], [v], [p], [t]
    phi = w * dt[..., None]
    dRk = torch_so3.exp(phi)  # all steps at once; the recursion below is sequential
    if noise_psd is not None:
        Jr = torch_so3.right_jacobian(phi)
        S = torch.zeros(*torch.broadcast_shapes(batch, noise_psd.shape[:-2]), 9, 9,
                        dtype=w.dtype, device=w.device)
        if cov0 is not None:
            S = S + cov0
        covs = [S]
    for k in range(n):
        h = dt[..., k, None]
        Ra = (R @ a[..., k, :, None])[..., 0]
        if noise_psd is not None:
            hh = h[..., None]
            RaX = R @ torch_so3.hat(a[..., k, :])
            A = torch.eye(9, dtype=w.dtype, device=w.device).repeat(*batch, 1, 1)
            A[..., 0:3, 0:3] = dRk[..., k, :, :].transpose(-1, -2)
            A[..., 3:6, 0:3] = -RaX * hh
            A[..., 6:9, 0:3] = -0.5 * RaX * hh * hh
            A[..., 6:9, 3:6] = eye * hh
            B = torch.zeros(*batch, 9, 6, dtype=w.dtype, device=w.device)
            B[..., 0:3, 0:3] = Jr[..., k, :, :] * hh
            B[..., 3:6, 3:6] = R * hh
            B[..., 6:9, 3:6] = 0.5 * R * hh * hh
            q = noise_psd[..., k, :] / h  # discrete covariance, diagonal
            S = A @ S @ A.transpose(-1, -2) + (B * q[..., None, :]) @ B.transpose(-1, -2)
            covs.append(S)
        p = p + v * h + 0.5 * Ra * h * h
        v = v + Ra * h
        R = R @ dRk[..., k, :, :]
        t = t + h[..., 0]
        Rs.append(R), vs.append(v), ps.append(p), ts.append(t)
    cov = torch.stack(covs, -3) if noise_psd is not None else None
    return Preintegrated(torch.stack(Rs, -3), torch.stack(vs, -2), torch.stack(ps, -2),
                         torch.stack(ts, -1), cov)


def predict(R_WBi: torch.Tensor, v_WBi: torch.Tensor, p_WBi: torch.Tensor,
            pre: Preintegrated, gravity: float = GRAVITY_MPS2
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World-frame states at every window sample from the start state (world z up)::

        R_k = R_i dR_k,  v_k = v_i + g t + R_i dv_k,  p_k = p_i + v_i t + 1/2 g t^2 + R_i dp_k

    ``R_WBi`` (..., 3, 3), ``v_WBi``/``p_WBi`` (..., 3); returns (..., N+1, ...) tensors.
    """
    g = torch.tensor([0.0, 0.0, -gravity], dtype=pre.dv.dtype, device=pre.dv.device)
    t = pre.t[..., None]
    Ri = R_WBi[..., None, :, :]
    R = Ri @ pre.dR
    v = v_WBi[..., None, :] + g * t + (Ri @ pre.dv[..., None])[..., 0]
    p = (p_WBi[..., None, :] + v_WBi[..., None, :] * t + 0.5 * g * t * t
         + (Ri @ pre.dp[..., None])[..., 0])
    return R, v, p
