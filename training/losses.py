"""Window residuals and the three stage losses (torch), eqs. of the paper's Sec. IV-C.

A batch is ``B`` chunks of ``L`` samples cut into ``L/N`` windows of ``N`` samples;
each window starts from the ground-truth state at its first sample.
"""

from __future__ import annotations

import torch

from lbdu_gtsam import torch_so3
from lbdu_gtsam.preintegration import predict, preintegrate


def _windows(x: torch.Tensor, n: int, states: bool) -> torch.Tensor:
    """(B, L(+1), ...) -> (B*L/n, n(+1), ...): inputs per window, or its n+1 states."""
    B = x.shape[0]
    L = x.shape[1] - 1 if states else x.shape[1]
    W = L // n
    idx = torch.arange(W)[:, None] * n + torch.arange(n + 1 if states else n)
    return x[:, idx].reshape(B * W, idx.shape[1], *x.shape[2:])


def window_residuals(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor, R: torch.Tensor,
                     v: torch.Tensor, p: torch.Tensor, n: int,
                     noise_psd: torch.Tensor | None = None):
    """Residuals at samples 1..n of every window.

    ``w``, ``a`` (B, L, 3) corrected inputs, ``dt`` (B, L), GT ``R`` (B, L+1, 3, 3),
    ``v``, ``p`` (B, L+1, 3). Returns ``e_R``, ``e_v``, ``e_p`` (M, n, 3) with
    ``e_R = Log(R_k^T R^_k)``, ``e_v = R_i^T (v^_k - v_k)``, ``e_p = R_i^T (p^_k - p_k)``,
    and the propagated covariance diagonal (M, n, 9) [phi, v, p] or None.
    """
    Rw, vw, pw = _windows(R, n, True), _windows(v, n, True), _windows(p, n, True)
    psd = _windows(noise_psd, n, False) if noise_psd is not None else None
    pre = preintegrate(_windows(w, n, False), _windows(a, n, False), _windows(dt, n, False), psd)
    Rh, vh, ph = predict(Rw[:, 0], vw[:, 0], pw[:, 0], pre)
    RiT = Rw[:, :1].transpose(-1, -2)
    e_R = torch_so3.log(Rw[:, 1:].transpose(-1, -2) @ Rh[:, 1:])
    e_v = (RiT @ (vh[:, 1:] - vw[:, 1:])[..., None])[..., 0]
    e_p = (RiT @ (ph[:, 1:] - pw[:, 1:])[..., None])[..., 0]
    var = torch.diagonal(pre.cov[:, 1:], dim1=-2, dim2=-1) if psd is not None else None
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
