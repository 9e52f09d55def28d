"""MSCKF visual update: triangulation, feature Jacobians with the landmark
eliminated by a left-null-space projection, chi^2 gating, QR compression and the
EKF correction.

Measurements are undistorted normalized coordinates ``(X/Z, Y/Z)`` of the point
in the camera frame, with isotropic noise ``sigma_norm`` (= sigma_px / fx).
Clone poses are body poses; the camera is ``T_BC`` on the body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve, qr, solve_triangular
from scipy.stats import chi2

from lbdu_gtsam import so3

_CHI2_95 = chi2.ppf(0.95, np.arange(1, 501))


def chi2_95(dof: int) -> float:
    return float(_CHI2_95[dof - 1]) if dof <= len(_CHI2_95) else float(chi2.ppf(0.95, dof))


@dataclass(frozen=True)
class TriangulationLimits:
    """``min_depth_m``/``max_depth_m`` bound every observation's depth; ``min_parallax_rad``
    rejects points whose bearings barely differ (depth unobservable)."""

    min_depth_m: float = 0.1
    max_depth_m: float = 60.0
    min_parallax_rad: float = 0.5 * np.pi / 180.0
    iterations: int = 10


def camera_poses(R_WB: np.ndarray, p_WB: np.ndarray,
                 T_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses ``R_WC (m,3,3)``, ``p_WC (m,3)`` from body poses."""
    return R_WB @ T_BC[:3, :3], p_WB + R_WB @ T_BC[:3, 3]


def triangulate(R_WC: np.ndarray, p_WC: np.ndarray, xy: np.ndarray,
                limits: TriangulationLimits = TriangulationLimits()) -> np.ndarray | None:
    """Landmark ``p_W`` (3,) m from ``m >= 2`` views, or None when ill-posed.

    Linear least squares on the bearing rays, refined by Gauss-Newton on the
    inverse-depth point ``(alpha, beta, rho)`` in the first camera.
    """
    R_AW = R_WC[0].T
    R_AC = R_AW @ R_WC                         # (m,3,3) camera i -> anchor
    p_AC = (p_WC - p_WC[0]) @ R_AW.T           # camera i origins in the anchor frame
    bear = np.einsum("mij,mj->mi", R_AC, np.c_[xy, np.ones(len(xy))])
    bear /= np.linalg.norm(bear, axis=1, keepdims=True)
    if np.max(np.arccos(np.clip(bear @ bear.T, -1.0, 1.0))) < limits.min_parallax_rad:
        return None
    proj = np.eye(3) - bear[:, :, None] * bear[:, None, :]
    A = proj.sum(0)
    c = np.einsum("mij,mj->i", proj, p_AC)
    if np.linalg.cond(A) > 1e8:
        return None
    p_A = np.linalg.solve(A, c)
    if p_A[2] <= limits.min_depth_m:
        return None
    # Inverse depth in the anchor: p_Ci = R_CA (alpha, beta, 1)/rho + p_CiA.
    R_CA = np.swapaxes(R_AC, -1, -2)
    p_CA = -np.einsum("mij,mj->mi", R_CA, p_AC)
    x = np.array([p_A[0] / p_A[2], p_A[1] / p_A[2], 1.0 / p_A[2]])
    J = np.empty((len(xy), 3, 3))
    J[:, :, 0] = R_CA[:, :, 0]
    J[:, :, 1] = R_CA[:, :, 1]
    J[:, :, 2] = p_CA
    for _ in range(limits.iterations):
        h = R_CA @ np.array([x[0], x[1], 1.0]) + x[2] * p_CA
        if np.any(h[:, 2] <= 0):
            return None
        z = h[:, :2] / h[:, 2:3]
        r = (xy - z).ravel()
        inv = 1.0 / h[:, 2]
        dz_dh = np.zeros((len(xy), 2, 3))
        dz_dh[:, 0, 0] = inv
        dz_dh[:, 1, 1] = inv
        dz_dh[:, :, 2] = -z * inv[:, None]
        H = (dz_dh @ J).reshape(-1, 3)
        try:
            dx = np.linalg.solve(H.T @ H, H.T @ r)
        except np.linalg.LinAlgError:
            return None
        x = x + dx
        if abs(dx[0]) + abs(dx[1]) < 1e-9 and abs(dx[2]) < 1e-9 * (1.0 + abs(x[2])):
            break
    if x[2] <= 0:
        return None
    p_A = np.array([x[0], x[1], 1.0]) / x[2]
    depth = (R_CA @ p_A + p_CA)[:, 2]
    if np.any(depth < limits.min_depth_m) or np.any(depth > limits.max_depth_m):
        return None
    return R_WC[0] @ p_A + p_WC[0]


def feature_jacobians(R_WB: np.ndarray, p_WB: np.ndarray, T_BC: np.ndarray, p_W: np.ndarray,
                      xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Residual ``r`` (2m,), clone Jacobian ``H_x`` (2m,6m) on each observing clone's
    ``[dtheta, dp]``, and landmark Jacobian ``H_f`` (2m,3); None if behind a camera."""
    R_BC, p_BC = T_BC[:3, :3], T_BC[:3, 3]
    R_BW = np.swapaxes(R_WB, -1, -2)
    p_B = np.einsum("mij,mj->mi", R_BW, p_W - p_WB)
    p_C = (p_B - p_BC) @ R_BC
    if np.any(p_C[:, 2] <= 0):
        return None
    inv = 1.0 / p_C[:, 2]
    z = p_C[:, :2] * inv[:, None]
    m = len(xy)
    J_pi = np.zeros((m, 2, 3))
    J_pi[:, 0, 0] = inv
    J_pi[:, 1, 1] = inv
    J_pi[:, :, 2] = -z * inv[:, None]
    J_pi_CB = J_pi @ R_BC.T                     # d z / d p_B
    H_f = J_pi_CB @ R_BW                        # d z / d p_W
    H_th = J_pi_CB @ so3.hat(p_B)               # R = R^ Exp(dtheta): p_B ~ p_B + p_B^ dtheta
    H_x = np.zeros((2 * m, 6 * m))
    for i in range(m):
        H_x[2 * i:2 * i + 2, 6 * i:6 * i + 3] = H_th[i]
        H_x[2 * i:2 * i + 2, 6 * i + 3:6 * i + 6] = -H_f[i]
    return (xy - z).ravel(), H_x, H_f.reshape(-1, 3)


def nullspace_project(r: np.ndarray, H_x: np.ndarray,
                      H_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project onto the left null space of ``H_f``: ``(Q_2^T r, Q_2^T H_x)``, 2m-3 rows.

    ``Q_2`` has orthonormal columns, so isotropic measurement noise stays isotropic.
    """
    Q, _ = qr(H_f, mode="full")
    Q2 = Q[:, 3:]
    return Q2.T @ r, Q2.T @ H_x


def compress(r: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thin QR of a tall ``H``: the same information in at most ``H.shape[1]`` rows."""
    if H.shape[0] <= H.shape[1]:
        return r, H
    Q, Rh = qr(H, mode="economic")
    return Q.T @ r, Rh


def chi2_statistic(r: np.ndarray, H: np.ndarray, P: np.ndarray, var: float) -> float:
    """``r^T (H P H^T + var I)^-1 r``."""
    S = H @ P @ H.T + var * np.eye(len(r))
    c = cho_factor(S, lower=True)
    return float(r @ cho_solve(c, r))


def ekf_update(P: np.ndarray, H: np.ndarray, r: np.ndarray,
               var: float) -> tuple[np.ndarray, np.ndarray]:
    """Correction ``dx = K r`` and ``P+ = P - K S K^T`` (symmetrized), noise ``var I``."""
    PHt = P @ H.T
    S = H @ PHt + var * np.eye(len(r))
    L = np.linalg.cholesky(S)
    # K = P H^T S^-1 via the Cholesky factor: W = P H^T L^-T, K S K^T = W W^T.
    W = solve_triangular(L, PHt.T, lower=True).T
    dx = W @ solve_triangular(L, r, lower=True)
    P_new = P - W @ W.T
    return dx, 0.5 * (P_new + P_new.T)
