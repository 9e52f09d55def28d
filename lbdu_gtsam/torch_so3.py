"""SO(3) in torch (training side), differentiable and batched; twin of :mod:`lbdu_gtsam.so3`.

Same conventions as the numpy side: rotation vectors in rad, right Jacobian with
``Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)``. Works in float32 and float64.

Stability: every ``sin(t)/t``-type coefficient switches to its Taylor series
(to ``t^6``) below ``_SERIES`` rad, and the non-series branch only ever sees a
safe argument, so gradients stay finite at 0. :func:`log` goes through the
quaternion and ``atan2``, which stays well conditioned up to pi.
"""

from __future__ import annotations

import torch

# Below this angle the closed forms lose digits to cancellation ((t - sin t)/t^3
# most); the series to t^6 is exact to ~1e-17 there.
_SERIES = 0.05


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrices of ``(..., 3)`` vectors, ``(..., 3, 3)``."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack([
        torch.stack([z, -zz, y], -1),
        torch.stack([zz, z, -x], -1),
        torch.stack([-y, x, z], -1),
    ], -2)


def _coeffs(phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``sin t/t``, ``(1-cos t)/t^2``, ``(t-sin t)/t^3`` as ``(..., 1, 1)``, and ``hat(phi)``."""
    t2 = (phi * phi).sum(-1)[..., None, None]
    small = t2 < _SERIES ** 2
    t2s = torch.where(small, torch.ones_like(t2), t2)  # keeps sqrt and 1/t off 0
    t = torch.sqrt(t2s)
    s, c = torch.sin(t), torch.cos(t)
    a = torch.where(small, 1 - t2 / 6 + t2 ** 2 / 120 - t2 ** 3 / 5040, s / t)
    b = torch.where(small, 0.5 - t2 / 24 + t2 ** 2 / 720 - t2 ** 3 / 40320, (1 - c) / t2s)
    d = torch.where(small, 1 / 6 - t2 / 120 + t2 ** 2 / 5040 - t2 ** 3 / 362880,
                    (t - s) / (t2s * t))
    return a, b, d, hat(phi)


def exp(phi: torch.Tensor) -> torch.Tensor:
    """Rodrigues: ``(..., 3)`` rotation vectors to ``(..., 3, 3)`` matrices."""
    a, b, _, K = _coeffs(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + a * K + b * (K @ K)


def right_jacobian(phi: torch.Tensor) -> torch.Tensor:
    """``J_r(phi) = I - (1-cos t)/t^2 K + (t - sin t)/t^3 K^2``, ``(..., 3, 3)``."""
    _, b, d, K = _coeffs(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - b * K + d * (K @ K)


def quat_from_matrix(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices to unit quaternions ``wxyz`` with ``w >= 0`` (Shepperd's method)."""
    r = R
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z; they sum to 4, so the largest is >= 1 and the
    # clamp below only touches branches that are not selected (finite gradients).
    cand = torch.stack([1 + tr, 1 + 2 * r[..., 0, 0] - tr, 1 + 2 * r[..., 1, 1] - tr,
                        1 + 2 * r[..., 2, 2] - tr], -1)
    s = torch.sqrt(cand.clamp_min(0.25))  # 2 |q_i|
    r21, r12, r02, r20, r10, r01 = (r[..., 2, 1], r[..., 1, 2], r[..., 0, 2],
                                    r[..., 2, 0], r[..., 1, 0], r[..., 0, 1])
    rows = [
        torch.stack([s[..., 0], (r21 - r12) / s[..., 0], (r02 - r20) / s[..., 0],
                     (r10 - r01) / s[..., 0]], -1),
        torch.stack([(r21 - r12) / s[..., 1], s[..., 1], (r01 + r10) / s[..., 1],
                     (r02 + r20) / s[..., 1]], -1),
        torch.stack([(r02 - r20) / s[..., 2], (r01 + r10) / s[..., 2], s[..., 2],
                     (r12 + r21) / s[..., 2]], -1),
        torch.stack([(r10 - r01) / s[..., 3], (r02 + r20) / s[..., 3], (r12 + r21) / s[..., 3],
                     s[..., 3]], -1),
    ]
    k = cand.argmax(-1)
    q = rows[3]
    for i in (2, 1, 0):
        q = torch.where((k == i)[..., None], rows[i], q)
    q = 0.5 * q
    q = q / q.norm(dim=-1, keepdim=True)
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0)


def log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vectors in ``[0, pi]`` of ``(..., 3, 3)`` matrices."""
    q = quat_from_matrix(R)
    w, v = q[..., 0], q[..., 1:]  # w >= 0: the short way round
    n2 = (v * v).sum(-1)
    small = n2 < 1e-6
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # theta / n = 2 atan(n/w) / n, by its series for small n (w ~ 1 there).
    ws = torch.where(small, w, torch.ones_like(w))  # w -> 0 near pi: keep 1/w finite
    x2 = n2 / (ws * ws)
    scale = torch.where(small, 2 / ws * (1 - x2 / 3 + x2 ** 2 / 5),
                        2 * torch.atan2(n, w) / n)
    return v * scale[..., None]
