"""MSCKF visual update, batched over the features of one update: triangulation,
feature Jacobians, whitening, the left-null-space projection that eliminates the
landmark, chi^2 gating, QR compression and the EKF correction.

Measurements are undistorted normalized coordinates ``(X/Z, Y/Z)`` of the point
in the camera frame. Their noise is the pixel noise mapped through the
undistortion, so each observation's residual rows are whitened by ``W = D /
sigma_px`` with ``D = d uv / d xy`` (``lbdu_gtsam.vision.camera.distort_jacobian``):
after it the noise is unit and isotropic, also at a fisheye's edge. Clone poses
are body poses; the camera is ``T_BC`` on the body.

Batched arrays carry a leading feature axis ``F`` and, per feature, ``m`` view
slots; a feature seen fewer times is padded, ``valid`` (F,m) marking its real
views (the first always is one). Padded views carry no weight anywhere: their
whitener is zero, so their rows vanish and stay zero through the projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular
from scipy.stats import chi2

from lbdu_gtsam import so3

_CHI2_95 = chi2.ppf(0.95, np.arange(1, 501))


def chi2_95(dof: int | np.ndarray) -> float | np.ndarray:
    """95 % quantile of chi^2 with ``dof`` degrees of freedom (table up to 500)."""
    d = np.asarray(dof)
    if np.all(d <= len(_CHI2_95)):
        q = _CHI2_95[d - 1]
    else:
        q = chi2.ppf(0.95, d)
    return float(q) if q.ndim == 0 else q


@dataclass(frozen=True)
class TriangulationLimits:
    """``min_depth_m``/``max_depth_m`` bound every observation's depth; ``min_parallax_rad``
    rejects points whose bearings barely differ (depth unobservable)."""

    min_depth_m: float = 0.1
    max_depth_m: float = 60.0
    min_parallax_rad: float = 0.5 * np.pi / 180.0
    max_condition: float = 1e8
    iterations: int = 5   # Gauss-Newton from the linear solution: ~1e-8 m by then


def camera_poses(R_WB: np.ndarray, p_WB: np.ndarray,
                 T_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses ``R_WC (...,3,3)``, ``p_WC (...,3)`` from body poses."""
    return R_WB @ T_BC[:3, :3], p_WB + np.einsum("...ij,j->...i", R_WB, T_BC[:3, 3])


def _solve3(A: np.ndarray, b: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched 3x3 solves; rows not ``ok`` or numerically singular come back 0, not ok."""
    ok = ok & (np.abs(np.linalg.det(A)) > 1e-300)
    A = np.where(ok[:, None, None], A, np.eye(3))
    x = np.linalg.solve(A, b[..., None])[..., 0]
    ok = ok & np.all(np.isfinite(x), axis=1)
    return np.where(ok[:, None], x, 0.0), ok


def triangulate(R_WC: np.ndarray, p_WC: np.ndarray, xy: np.ndarray,
                valid: np.ndarray | None = None,
                limits: TriangulationLimits = TriangulationLimits()
                ) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks ``p_W`` (F,3) m from ``m >= 2`` views each, and ``ok`` (F,) bool.

    ``R_WC`` (F,m,3,3), ``p_WC`` (F,m,3), ``xy`` (F,m,2), ``valid`` (F,m). Linear least squares on
    the bearing rays, refined by Gauss-Newton on the inverse-depth point
    ``(alpha, beta, rho)`` in the first camera. Not ok: too little parallax, an
    ill-conditioned system, or a depth outside the limits.
    """
    F, m = xy.shape[:2]
    valid = np.ones((F, m), bool) if valid is None else valid
    wgt = valid.astype(float)
    R_AW = np.swapaxes(R_WC[:, 0], -1, -2)
    R_AC = R_AW[:, None] @ R_WC                                   # camera i -> anchor
    p_AC = np.einsum("fij,fmj->fmi", R_AW, p_WC - p_WC[:, :1])    # camera origins in anchor
    bear = np.einsum("fmij,fmj->fmi", R_AC, np.concatenate([xy, np.ones((F, m, 1))], -1))
    bear /= np.linalg.norm(bear, axis=-1, keepdims=True)
    cos = np.einsum("fai,fbi->fab", bear, bear)
    cos = np.where(valid[:, :, None] & valid[:, None, :], cos, 1.0).reshape(F, -1)
    ok = cos.min(axis=1) < np.cos(limits.min_parallax_rad)
    proj = (np.eye(3) - bear[..., :, None] * bear[..., None, :]) * wgt[..., None, None]
    A = proj.sum(axis=1)
    c = np.einsum("fmij,fmj->fi", proj, p_AC)
    ev = np.linalg.eigvalsh(np.where(ok[:, None, None], A, np.eye(3)))   # A is symmetric PSD
    ok &= ev[:, 0] * limits.max_condition > ev[:, 2]
    p_A, ok = _solve3(A, c, ok)
    ok &= p_A[:, 2] > limits.min_depth_m
    # Inverse depth in the anchor: p_Ci = R_CA (alpha, beta, 1) / rho + p_CiA.
    R_CA = np.swapaxes(R_AC, -1, -2)
    p_CA = -np.einsum("fmij,fmj->fmi", R_CA, p_AC)
    z_A = np.where(ok, p_A[:, 2], 1.0)
    x = np.c_[p_A[:, 0] / z_A, p_A[:, 1] / z_A, 1.0 / z_A]
    J = np.concatenate([R_CA[..., :2], p_CA[..., None]], axis=-1)   # dh/dx (F,m,3,3)
    active = ok.copy()
    for _ in range(limits.iterations):
        h = np.einsum("fmij,fj->fmi", R_CA[..., :2], x[:, :2]) + R_CA[..., 2] \
            + x[:, 2, None, None] * p_CA
        ok &= np.all((h[..., 2] > 0) | ~valid, axis=1) | ~active
        active &= ok
        hz = np.where(active[:, None] & valid, h[..., 2], 1.0)
        z = h[..., :2] / hz[..., None]
        r = ((xy - z) * wgt[..., None]).reshape(F, -1)
        dz_dh = np.zeros((F, m, 2, 3))
        dz_dh[..., 0, 0] = dz_dh[..., 1, 1] = wgt / hz
        dz_dh[..., :, 2] = -z * (wgt / hz)[..., None]
        H = (dz_dh @ J).reshape(F, -1, 3)
        Ht = np.swapaxes(H, -1, -2)
        dx, solved = _solve3(Ht @ H, np.einsum("fij,fj->fi", Ht, r), active)
        ok &= solved | ~active
        x = x + dx
        active &= ~((np.abs(dx[:, 0]) + np.abs(dx[:, 1]) < 1e-9)
                    & (np.abs(dx[:, 2]) < 1e-9 * (1.0 + np.abs(x[:, 2]))))
        if not np.any(active):
            break
    ok &= x[:, 2] > 0
    rho = np.where(ok, x[:, 2], 1.0)
    p_A = np.c_[x[:, :2], np.ones(F)] / rho[:, None]
    depth = np.einsum("fmj,fj->fm", R_CA[..., 2, :], p_A) + p_CA[..., 2]
    ok &= np.all((depth >= limits.min_depth_m) & (depth <= limits.max_depth_m) | ~valid, axis=1)
    p_W = np.einsum("fij,fj->fi", R_WC[:, 0], p_A) + p_WC[:, 0]
    return p_W, ok


def feature_jacobians(R_WB: np.ndarray, p_WB: np.ndarray, T_BC: np.ndarray, p_W: np.ndarray,
                      xy: np.ndarray, valid: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``r`` (F,2m), clone Jacobians ``H_x`` (F,2m,6m) on each observing
    clone's ``[dtheta, dp]``, landmark Jacobians ``H_f`` (F,2m,3) and ``ok`` (F,):
    False where the landmark is behind one of the (valid) cameras.

    ``R_WB`` (F,m,3,3), ``p_WB`` (F,m,3), ``p_W`` (F,3), ``xy`` (F,m,2), ``valid`` (F,m).
    """
    F, m = xy.shape[:2]
    valid = np.ones((F, m), bool) if valid is None else valid
    R_BC, p_BC = T_BC[:3, :3], T_BC[:3, 3]
    R_BW = np.swapaxes(R_WB, -1, -2)
    p_B = np.einsum("fmij,fmj->fmi", R_BW, p_W[:, None] - p_WB)
    p_C = (p_B - p_BC) @ R_BC
    front = (p_C[..., 2] > 0) & valid
    ok = np.all(front | ~valid, axis=1)
    inv = 1.0 / np.where(front, p_C[..., 2], 1.0)
    z = p_C[..., :2] * inv[..., None]
    J_pi = np.zeros((F, m, 2, 3))
    J_pi[..., 0, 0] = J_pi[..., 1, 1] = inv
    J_pi[..., :, 2] = -z * inv[..., None]
    J_pi_CB = J_pi @ R_BC.T                     # d z / d p_B
    H_f = J_pi_CB @ R_BW                        # d z / d p_W
    H_th = J_pi_CB @ so3.hat(p_B)               # R = R^ Exp(dtheta): p_B ~ p_B + p_B^ dtheta
    H_x = np.zeros((F, m, 2, m, 6))
    i = np.arange(m)
    # Advanced indices around a slice put the view axis first: (m, F, 2, 3).
    H_x[:, i, :, i, :3] = np.moveaxis(H_th, 1, 0)
    H_x[:, i, :, i, 3:] = -np.moveaxis(H_f, 1, 0)
    return (xy - z).reshape(F, -1), H_x.reshape(F, 2 * m, 6 * m), H_f.reshape(F, -1, 3), ok


def whiten(W: np.ndarray, r: np.ndarray, H_x: np.ndarray,
           H_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply each view's 2x2 whitener ``W`` (F,m,2,2) to its two rows of ``r, H_x, H_f``."""
    F, m = W.shape[:2]

    def rows(A: np.ndarray) -> np.ndarray:
        return np.einsum("fmij,fmj...->fmi...", W, A.reshape(F, m, 2, *A.shape[2:])
                         ).reshape(A.shape)

    return rows(r), rows(H_x), rows(H_f)


def nullspace_project(r: np.ndarray, H_x: np.ndarray,
                      H_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project onto the left null space of each ``H_f``: ``(Q_2^T r, Q_2^T H_x)``, 2m-3 rows.

    ``Q_2`` (from one batched Householder QR) has orthonormal columns, so unit
    measurement noise stays unit. A Householder reflector of a column with zero
    trailing rows leaves those rows alone, so a feature padded to ``m`` slots from
    ``n`` views has its ``2n - 3`` rows first and exact zeros after them.
    """
    Q = np.linalg.qr(H_f, mode="complete")[0]
    Q2t = np.swapaxes(Q[..., 3:], -1, -2)
    return np.einsum("fij,fj->fi", Q2t, r), Q2t @ H_x


def chi2_statistic(r: np.ndarray, H: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``r^T (H P H^T + I)^-1 r`` per feature: ``r`` (F,k), ``H`` (F,k,n), ``P`` (n,n)
    or (F,n,n).

    Not finite where ``H P H^T + I`` is not positive definite (a corrupted ``P``).
    """
    S = H @ P @ np.swapaxes(H, -1, -2) + np.eye(r.shape[1])
    out = np.full(len(r), np.inf)
    try:
        out[:] = np.einsum("fi,fi->f", r, np.linalg.solve(S, r[..., None])[..., 0])
    except np.linalg.LinAlgError:
        for f in range(len(r)):
            try:
                out[f] = r[f] @ np.linalg.solve(S[f], r[f])
            except np.linalg.LinAlgError:
                pass
    return out


def compress(r: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thin QR of a tall ``H``: the same information in at most ``H.shape[1]`` rows."""
    if H.shape[0] <= H.shape[1]:
        return r, H
    Q, Rh = np.linalg.qr(H, mode="reduced")
    return Q.T @ r, Rh


def ekf_update(P: np.ndarray, H: np.ndarray, r: np.ndarray,
               var: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Correction ``dx = K r`` and ``P+ = P - K S K^T`` (symmetrized), noise ``var I``."""
    PHt = P @ H.T
    S = H @ PHt + var * np.eye(len(r))
    L = np.linalg.cholesky(S)
    # K = P H^T S^-1 via the Cholesky factor: W = P H^T L^-T, K S K^T = W W^T.
    W = solve_triangular(L, PHt.T, lower=True).T
    dx = W @ solve_triangular(L, r, lower=True)
    P_new = P - W @ W.T
    return dx, 0.5 * (P_new + P_new.T)
