"""SO(3) in numpy (estimation side). The torch twin for training is ``lbdu_gtsam.torch_so3``.

Conventions: rotation vectors in rad, ``Exp``/``Log`` are the exponential and
logarithm maps, ``J_r`` the right Jacobian with ``Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)``.
Quaternions are Hamilton, stored ``wxyz``. All functions accept a leading batch axis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError

_SMALL = 1e-8


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``w^x`` of ``(..., 3)`` vectors, shape ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    # Filled in place: nested np.stack costs ~4x as much, and the filters call this per step.
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 2, 1], W[..., 0, 2], W[..., 1, 0] = w[..., 0], w[..., 1], w[..., 2]
    W[..., 1, 2], W[..., 2, 0], W[..., 0, 1] = -w[..., 0], -w[..., 1], -w[..., 2]
    return W


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`."""
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)


def exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula; Taylor series below 1e-8 rad keeps it exact near 0."""
    phi = np.asarray(phi, dtype=float)
    theta2 = np.sum(phi * phi, -1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat(phi)
    return np.eye(3) + a * K + b * (K @ K)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of ``R`` in ``[0, pi]``, stable near 0 and near pi."""
    R = np.asarray(R, dtype=float)
    # Via the quaternion: atan2 is well conditioned over the whole range, unlike acos(trace).
    q = quat_from_matrix(R)
    w = q[..., 0]
    v = q[..., 1:]
    # Pick the short way round (w >= 0) so the angle stays in [0, pi].
    sign = np.where(w < 0, -1.0, 1.0)[..., None]
    w = np.abs(w)
    v = v * sign
    n = np.linalg.norm(v, axis=-1)
    theta = 2.0 * np.arctan2(n, w)
    small = n < _SMALL
    safe_n = np.where(small, 1.0, n)
    # Near 0: theta / n -> 2 / w (first order); exact enough for n < 1e-8.
    scale = np.where(small, 2.0 / np.maximum(w, _SMALL), theta / safe_n)
    return v * scale[..., None]


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """``J_r(phi) = I - (1-cos t)/t^2 K + (t - sin t)/t^3 K^2``, ``K = phi^x``."""
    phi = np.asarray(phi, dtype=float)
    theta2 = np.sum(phi * phi, -1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta < 1e-5
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / (safe ** 3))
    K = hat(phi)
    return np.eye(3) - a * K + b * (K @ K)


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion ``wxyz`` (normalized here) to rotation matrix."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to unit quaternion ``wxyz`` with ``w >= 0`` (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], -1)
    # Candidates 4*{w,x,y,z}^2; take the largest for conditioning.
    cand = np.stack([1 + tr, 1 + 2 * diag[:, 0] - tr, 1 + 2 * diag[:, 1] - tr,
                     1 + 2 * diag[:, 2] - tr], -1)
    k = np.argmax(cand, -1)
    q = np.empty((R.shape[0], 4))
    s = np.sqrt(np.maximum(cand[np.arange(len(k)), k], 1e-300))  # s = 2 |q_k|
    r21, r12 = R[:, 2, 1], R[:, 1, 2]
    r02, r20 = R[:, 0, 2], R[:, 2, 0]
    r10, r01 = R[:, 1, 0], R[:, 0, 1]
    rows = {
        0: lambda s: np.stack([s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s], -1),
        1: lambda s: np.stack([(r21 - r12) / s, s, (r01 + r10) / s, (r02 + r20) / s], -1),
        2: lambda s: np.stack([(r02 - r20) / s, (r01 + r10) / s, s, (r12 + r21) / s], -1),
        3: lambda s: np.stack([(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, s], -1),
    }
    for i in range(4):
        m = k == i
        if np.any(m):
            q[m] = rows[i](s)[m] * 0.5
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(*batch, 4)


def slerp(q0_wxyz: np.ndarray, q1_wxyz: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions, ``alpha`` in [0, 1], batched."""
    q0 = np.asarray(q0_wxyz, dtype=float)
    q1 = np.asarray(q1_wxyz, dtype=float)
    alpha = np.asarray(alpha, dtype=float)[..., None]
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # shortest path
    dot = np.abs(dot)
    close = dot > 1.0 - 1e-12
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.where(close, 1.0, np.sin(theta))
    w0 = np.where(close, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / sin_t)
    w1 = np.where(close, alpha, np.sin(alpha * theta) / sin_t)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def normalize_quat(q_wxyz: np.ndarray, where: str | Path, *, lines: np.ndarray | None = None,
                   field: str | None = None, item: str = "row") -> np.ndarray:
    """``q / |q|`` for (N,4) quaternions read from ``where``; a zero or NaN one is a
    :class:`~lbdu_gtsam.errors.DataError` naming ``lines[i]`` (1-based) or ``item i``."""
    q = np.asarray(q_wxyz, dtype=float)
    n = np.linalg.norm(q, axis=-1)
    bad = ~(n > 1e-6)  # also NaN
    if np.any(bad):
        i = int(np.argmax(bad))
        what = "zero quaternion or NaN (expected a unit quaternion w x y z)"
        raise DataError(where, what if lines is not None else f"{item} {i}: {what}",
                        line=None if lines is None else int(lines[i]), field=field)
    return q / n[..., None]
