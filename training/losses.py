"""Window residuals and the three stage losses (torch), eqs. of the paper's Sec. IV-C.

A batch is ``B`` chunks of ``L`` samples cut into ``L/N`` windows of ``N`` samples;
each window starts from the ground-truth state at its first sample.

Stage 3 deviates from the paper's single NLL (eq. 19) in two ways, both measured
on EuRoC/TUM-VI (the paper's loss inflated gyro y/z densities 700-2000x):

- **Decoupled blocks** (:func:`decoupled_nll_loss`): the gyro densities are fit
  on the rotation residuals only; the velocity/position NLL sees the gyro
  contribution to its covariance (attitude error x gravity, ``-dR a^ dt`` in
  ``A_k``) but does not move it. Otherwise the NLL explains velocity errors it
  cannot attribute (bias error, GT velocity noise) with the cheapest knob, the
  gyro, whose effect on ``v`` is amplified by gravity.
- **Ground-truth floor** ``Sigma_gt`` (:func:`gt_cov`, 9 log-variances in
  [phi, v, p], learned with stage 3 but not part of the IMU model): the GT state
  at the window start and at each sample has its own error (mocap orientation,
  differentiated velocity). The start error enters the preintegration covariance
  as ``Sigma_0`` (the recursion carries it the way the residuals see it), the
  end error is added per sample. Without it the IMU densities absorb GT noise.
"""

from __future__ import annotations

import torch

from lbdu_gtsam import torch_so3
from lbdu_gtsam.preintegration import predict, preintegrate
from lbdu_gtsam.types import GRAVITY_MPS2


def _windows(x: torch.Tensor, n: int, states: bool) -> torch.Tensor:
    """(B, L(+1), ...) -> (B*L/n, n(+1), ...): inputs per window, or its n+1 states."""
    B = x.shape[0]
    L = x.shape[1] - 1 if states else x.shape[1]
    W = L // n
    idx = torch.arange(W)[:, None] * n + torch.arange(n + 1 if states else n)
    return x[:, idx].reshape(B * W, idx.shape[1], *x.shape[2:])


def gt_cov(gt_log_var: torch.Tensor) -> torch.Tensor:
    """(9, 9) diagonal GT state error covariance from its log-variances (9,) [phi, v, p]."""
    return torch.diag(torch.exp(gt_log_var))


def window_residuals(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor, R: torch.Tensor,
                     v: torch.Tensor, p: torch.Tensor, n: int,
                     noise_psd: torch.Tensor | None = None,
                     gt_log_var: torch.Tensor | None = None, scan: bool = True,
                     gravity_mps2: float = GRAVITY_MPS2):
    """Residuals at samples 1..n of every window.

    ``w``, ``a`` (B, L, 3) corrected inputs, ``dt`` (B, L), GT ``R`` (B, L+1, 3, 3),
    ``v``, ``p`` (B, L+1, 3). Returns ``e_R``, ``e_v``, ``e_p`` (M, n, 3) with
    ``e_R = Log(R_k^T R^_k)``, ``e_v = R_i^T (v^_k - v_k)``, ``e_p = R_i^T (p^_k - p_k)``,
    and the covariance diagonal (M, n, 9) [phi, v, p] of the IMU noise ``noise_psd``
    (B, L, 6), or (S, B, L, 6) for S covariances (S, M, n, 9), or None; with
    ``gt_log_var`` (9,) plus the GT floor at the start and at each sample (module doc).
    ``scan``: :func:`~lbdu_gtsam.preintegration.preintegrate`'s evaluation.
    ``gravity_mps2``: the model's gravity magnitude (a folded ``gravity_magnitude``).
    """
    Rw, vw, pw = _windows(R, n, True), _windows(v, n, True), _windows(p, n, True)
    psd = None
    if noise_psd is not None:
        lead = noise_psd.shape[:-3]
        psd = _windows(noise_psd.reshape(-1, *noise_psd.shape[-2:]), n, False)
        psd = psd.reshape(*lead, -1, *psd.shape[1:])
    S_gt = gt_cov(gt_log_var) if gt_log_var is not None and psd is not None else None
    pre = preintegrate(_windows(w, n, False), _windows(a, n, False), _windows(dt, n, False), psd,
                       S_gt, scan)
    Rh, vh, ph = predict(Rw[:, 0], vw[:, 0], pw[:, 0], pre, gravity_mps2)
    RiT = Rw[:, :1].transpose(-1, -2)
    e_R = torch_so3.log(Rw[:, 1:].transpose(-1, -2) @ Rh[:, 1:])
    e_v = (RiT @ (vh[:, 1:] - vw[:, 1:])[..., None])[..., 0]
    e_p = (RiT @ (ph[:, 1:] - pw[:, 1:])[..., None])[..., 0]
    var = None
    if psd is not None:
        var = torch.diagonal(pre.cov[..., 1:, :, :], dim1=-2, dim2=-1)
        if S_gt is not None:
            var = var + torch.diagonal(S_gt)
    return e_R, e_v, e_p, var


def curvature(rates: torch.Tensor) -> torch.Tensor:
    """``mean ||bdot_{k+1} - bdot_k||^2`` over consecutive samples, rates (B, L, 3)."""
    return (rates[:, 1:] - rates[:, :-1]).pow(2).sum(-1).mean()


def masked_mean(per_window: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of (M,) window losses over ``valid`` (M,) windows (0 when none is valid)."""
    return (per_window * valid).sum() / valid.sum().clamp_min(1)


def rotation_loss(e_R: torch.Tensor) -> torch.Tensor:
    """(M,) ``1/N sum_k ||e_R,k||^2`` (stage 1)."""
    return e_R.pow(2).sum(-1).mean(-1)


def velocity_position_loss(e_v: torch.Tensor, e_p: torch.Tensor) -> torch.Tensor:
    """(M,) ``1/N sum_k (||e_v,k||^2 + ||e_p,k||^2)`` (stage 2)."""
    return (e_v.pow(2).sum(-1) + e_p.pow(2).sum(-1)).mean(-1)


def nll_loss(e_R: torch.Tensor, e_v: torch.Tensor, e_p: torch.Tensor,
             var: torch.Tensor) -> torch.Tensor:
    """(M,) Gaussian NLL of the residuals under the diagonal covariance (stage 3),
    ``1/(2N) sum_k sum_c (e^T Sigma^-1 e + ln det Sigma)``."""
    e = torch.cat([e_R, e_v, e_p], -1)
    return 0.5 * (e.pow(2) / var + torch.log(var)).sum(-1).mean(-1)


def decoupled_psd(psd: torch.Tensor) -> torch.Tensor:
    """(2, ..., 6) from ``psd`` (..., 6): as is, and with the gyro half detached, to
    propagate the rotation and the velocity/position covariances of
    :func:`decoupled_nll_loss` in one :func:`window_residuals` call."""
    return torch.stack([psd, torch.cat([psd[..., :3].detach(), psd[..., 3:]], -1)])


def decoupled_nll_loss(e_R: torch.Tensor, e_v: torch.Tensor, e_p: torch.Tensor,
                       var: torch.Tensor) -> torch.Tensor:
    """(M,) stage-3 NLL with decoupled blocks (module doc): ``var`` (2, M, n, 9) from
    :func:`decoupled_psd`; the rotation terms use ``var[0]``, velocity/position ``var[1]``
    (the same values; the gyro densities get no gradient from ``e_v``, ``e_p``)."""
    return nll_loss(e_R, e_v, e_p, torch.cat([var[0, ..., :3], var[1, ..., 3:]], -1))
