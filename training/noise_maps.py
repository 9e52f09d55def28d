"""Stage 3's NLL from per-window constants: the residuals, and the linear maps from
the densities to the variances.

In stage 3 the bias is frozen and the inputs and ground truth are fixed, so the
window residuals never change, and the covariance recursion
``Sigma_{k+1} = A_k Sigma_k A_k^T + B_k diag(psd_k / dt_k) B_k^T`` from
``Sigma_0`` = the GT floor has ``A_k``, ``B_k`` fixed: every variance is a fixed
linear function of the densities and of the floor's variances. With the
uncertainty net held over blocks of ``noise_stride`` samples
(:class:`~lbdu_gtsam.models.UncertaintyNet`), a chunk's densities are
``n_blocks x 6`` numbers, so each window's variances are ``G theta`` with
``theta = [psd of block 0 .. n_blocks-1 (6 each), GT floor variances (9)]``.

:func:`build_maps` gets ``G`` once per stage, without gradient, from
:mod:`~lbdu_gtsam.preintegration`'s own ``A_k`` and ``B_k Q_k B_k^T`` (the direct
path's propagation; ``tests/test_training_kernels.py`` checks the two NLLs and
their gradients agree); each step then costs the encoder on ``n_blocks`` windows
per chunk and one small product, instead of the covariance recursion with its
backward pass. The gradient is exact: ``var`` is linear in ``theta``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lbdu_gtsam import torch_so3
from lbdu_gtsam.choices import Integration
from lbdu_gtsam.integration import interval_inputs, interval_psd
from lbdu_gtsam.models import UncertaintyNet
from lbdu_gtsam.preintegration import _error_transition, preintegrate
from lbdu_gtsam.training import losses
from lbdu_gtsam.types import GRAVITY_MPS2

N_FLOOR = 9   # GT floor variances [phi, v, p]


@dataclass
class NoiseMaps:
    """Constants of stage 3 for its C chunks, one window each (stage 3's N is its chunk)."""

    e: torch.Tensor         # (C, n, 9) residuals [e_R, e_v, e_p] at samples 1..n
    G: torch.Tensor         # (C, n, 9, S) d var / d theta, S = n_blocks * 6 + 9
    anchors: torch.Tensor   # (C, n_blocks) sample index of each block's encoder window


def block_anchors(net: UncertaintyNet, k0: np.ndarray, L: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchors (C, n_blocks) of the chunks starting at ``k0`` (C,) of ``L`` samples, and
    the block (C, L) of every sample. A chunk with fewer blocks than the most (when the
    stride does not divide its start) repeats its last anchor: those map columns are zero."""
    k = torch.as_tensor(k0)[:, None] + torch.arange(L)
    a = net.anchors(k)
    block = (a - a[:, :1]) // net.stride
    anchors = (a[:, :1] + net.stride * torch.arange(int(block.max()) + 1)).minimum(a[:, -1:])
    return anchors, block


def map_bytes(C: int, L: int, n_blocks: int) -> int:
    """Memory of the float32 maps of C chunks of L samples."""
    return C * L * 9 * (6 * n_blocks + N_FLOOR) * 4


def build_maps(net: UncertaintyNet, k0: np.ndarray, corrected: torch.Tensor, dt: torch.Tensor,
               R: torch.Tensor, v: torch.Tensor, p: torch.Tensor,
               scheme: Integration = Integration.MIDPOINT, dtype: torch.dtype = torch.float32,
               group: int = 64, gravity_mps2: float = GRAVITY_MPS2) -> NoiseMaps:
    """:class:`NoiseMaps` of chunks (one window each) starting at samples ``k0`` (C,) with
    bias-corrected measurements ``corrected`` (C, L+1, 6) integrated by ``scheme`` over
    ``dt`` (C, L), GT ``R``, ``v``, ``p`` (C, L+1, ...); ``G`` stored in ``dtype``
    (float32: the loss within ~1e-7 relative of float64). A step's density is its
    samples' (:func:`~lbdu_gtsam.integration.interval_psd`), so its block weights are
    those of its samples, mixed the same way."""
    C, L = dt.shape
    anchors, block = block_anchors(net, k0, L + 1)
    onehot = interval_psd(torch.nn.functional.one_hot(block, anchors.shape[1])
                          .to(corrected.dtype), scheme)                     # (C, L, n_blocks)
    es, Gs = [], []
    with torch.no_grad():
        for c in torch.arange(C).split(group):
            h = dt[c]
            w, a = interval_inputs(corrected[c, :, :3], corrected[c, :, 3:], h, scheme)
            e_R, e_v, e_p, _ = losses.window_residuals(w, a, h, R[c], v[c], p[c], L,
                                                        gravity_mps2=gravity_mps2)
            es.append(torch.cat([e_R, e_v, e_p], -1))
            Gs.append(_variance_maps(w, a, h, onehot[c]).to(dtype))
    return NoiseMaps(torch.cat(es), torch.cat(Gs), anchors)


def _variance_maps(w: torch.Tensor, a: torch.Tensor, h: torch.Tensor, onehot: torch.Tensor
                   ) -> torch.Tensor:
    """``G`` (m, L, 9, S) of windows ``w``, ``a`` (m, L, 3), ``dt`` ``h`` (m, L), samples in
    blocks ``onehot`` (m, L, n_blocks), from :func:`preintegrate`'s own ``A_k`` and
    ``B_k Q_k B_k^T``.

    ``Sigma_n = sum_{k<n} (Phi_{n,k+1} b_kj)(Phi_{n,k+1} b_kj)^T q_kj + Phi_{n,0} Sigma_0
    Phi_{n,0}^T`` with ``b_kj`` the column of ``B_k`` for noise channel ``j``: the
    factors ``[Phi b_kj, Phi e_c]`` (9 x (6 L + 9)) are propagated by one product per
    sample instead of one 9x9 covariance per column of ``theta``, and only the
    diagonals kept. ``b_kj / sqrt(dt_k)`` comes from the rank-one ``B_k diag(e_j / dt_k)
    B_k^T`` of a unit density (its sign does not matter: only squares enter)."""
    m, L = h.shape
    f = w.dtype
    pre = preintegrate(w, a, h)
    hh = h[..., None]
    phi = w * hh
    unit = torch.eye(6, dtype=f)[:, None, None, :].expand(6, m, L, 6)
    A, Q = _error_transition(pre.dR[..., :-1, :, :], a, phi, torch_so3.exp(phi), hh, unit)
    d = torch.diagonal(Q, dim1=-2, dim2=-1)                                    # (6, m, L, 9)
    top = d.argmax(-1, keepdim=True)
    b = torch.take_along_dim(Q, top[..., None], -1)[..., 0] / torch.take_along_dim(
        d, top, -1).sqrt()                                                     # (6, m, L, 9)
    b = b.permute(1, 2, 3, 0)                                                  # (m, L, 9, 6)
    F = torch.cat([torch.zeros(m, 9, 6 * L, dtype=f), torch.eye(9, dtype=f).expand(m, 9, 9)], -1)
    out = []
    for k in range(L):
        F = A[:, k] @ F
        F[:, :, 6 * k:6 * k + 6] += b[:, k]
        sq = F.square()
        dens = torch.einsum("mckj,mkb->mcbj", sq[..., :6 * L].reshape(m, 9, L, 6), onehot)
        out.append(torch.cat([dens.reshape(m, 9, -1), sq[..., 6 * L:] + torch.eye(9, dtype=f)], -1))
    return torch.stack(out, 1)                                                 # (m, L, 9, S)


def nll(maps: NoiseMaps, idx: torch.Tensor, log_psd: torch.Tensor, gt_log_var: torch.Tensor,
        valid: torch.Tensor) -> torch.Tensor:
    """The decoupled stage-3 NLL (:func:`losses.decoupled_nll_loss`) of chunks ``idx`` (B,)
    from their blocks' ``log psd`` (B, n_blocks, 6), masked by ``valid`` (B,): the
    rotation variances from the densities, those of v and p with the gyro half detached."""
    G, e = maps.G[idx], maps.e[idx]
    floor = torch.exp(gt_log_var).expand(len(idx), N_FLOOR)
    theta = [torch.cat([q.reshape(len(idx), -1), floor], -1).to(G.dtype)
             for q in losses.decoupled_psd(torch.exp(log_psd))]
    var = torch.cat([torch.einsum("mncs,ms->mnc", G[..., :3, :], theta[0]),
                     torch.einsum("mncs,ms->mnc", G[..., 3:, :], theta[1])], -1)
    per_window = losses.nll_loss(e[..., :3], e[..., 3:6], e[..., 6:], var.to(e.dtype))
    return losses.masked_mean(per_window, valid)
