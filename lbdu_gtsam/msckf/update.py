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


def _cofactor_index() -> np.ndarray:
    """Flat indices (4,9) into a 3x3 matrix such that its cofactor matrix is
    ``A[i0] * A[i1] - A[i2] * A[i3]``: row i of it is row i+1 cross row i+2."""
    n1, n2 = np.array([1, 2, 0]), np.array([2, 0, 1])
    i, j = np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3)
    return np.stack([3 * n1[i] + n1[j], 3 * n2[i] + n2[j], 3 * n1[i] + n2[j], 3 * n2[i] + n1[j]])


_COFACTOR = _cofactor_index()


def _solve3(A: np.ndarray, b: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched 3x3 solves by the adjugate (in closed form: these systems are tiny and
    many, and a LAPACK call per batch costs more than the arithmetic); rows not ``ok``
    or numerically singular come back 0, not ok."""
    T = A.reshape(-1, 9)[:, _COFACTOR]
    C = (T[:, 0] * T[:, 1] - T[:, 2] * T[:, 3]).reshape(-1, 3, 3)
    det = np.einsum("fi,fi->f", A[:, 0], C[:, 0])
    ok = ok & (np.abs(det) > 1e-300)
    x = np.einsum("fij,fi->fj", C, b) / np.where(ok, det, 1.0)[:, None]
    ok &= np.isfinite(x).all(1)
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
    R_WA, p_WA = R_WC[:, 0], p_WC[:, 0]
    R_CA = np.swapaxes(R_WC, -1, -2) @ R_WA[:, None]              # anchor -> camera i
    d_W = p_WC - p_WA[:, None]
    p_AC = d_W @ R_WA                                               # camera origins in anchor
    p_CA = -np.einsum("fmji,fmj->fmi", R_WC, d_W)                  # anchor origin in camera i
    bear = R_CA[..., 2, :] + np.einsum("fmji,fmj->fmi", R_CA[..., :2, :], xy)
    bear /= np.sqrt(np.einsum("fmi,fmi->fm", bear, bear))[..., None]
    p_A, ok = _linear_point(bear, p_AC, valid, limits)
    x, ok = _refine_inverse_depth(R_CA, p_CA, xy, valid, p_A, ok, limits)
    rho = np.where(ok, x[:, 2], 1.0)
    p_A = np.concatenate([x[:, :2], np.ones((F, 1))], axis=1) / rho[:, None]
    depth = np.einsum("fmj,fj->fm", R_CA[..., 2, :], p_A) + p_CA[..., 2]
    ok &= ((depth >= limits.min_depth_m) & (depth <= limits.max_depth_m) | ~valid).all(1)
    p_W = np.einsum("fij,fj->fi", R_WA, p_A) + p_WA
    return p_W, ok


def _linear_point(bear: np.ndarray, p_AC: np.ndarray, valid: np.ndarray,
                  limits: TriangulationLimits) -> tuple[np.ndarray, np.ndarray]:
    """The point ``p_A`` (F,3) in the anchor closest to the rays from ``p_AC`` (F,m,3) along
    the unit bearings ``bear`` (F,m,3), and ``ok``: enough parallax, a well-conditioned
    system, in front of the anchor."""
    F = bear.shape[0]
    wgt = valid.astype(float)
    # Parallax: the widest angle between two valid bearings (padding repeats the first).
    bear_v = np.where(valid[..., None], bear, bear[:, :1])
    ok = (bear_v @ np.swapaxes(bear_v, -1, -2)).reshape(F, -1).min(1) \
        < np.cos(limits.min_parallax_rad)
    # Sums over the views of w (I - b b^T) and w (I - b b^T) p_AC.
    bear_wt = np.swapaxes(bear * wgt[..., None], -1, -2)
    A = wgt.sum(1)[:, None, None] * np.eye(3) - bear_wt @ bear
    c = (p_AC * wgt[..., None]).sum(1) \
        - (bear_wt @ np.einsum("fmi,fmi->fm", bear, p_AC)[..., None])[..., 0]
    ev = np.linalg.eigvalsh(np.where(ok[:, None, None], A, np.eye(3)))   # A is symmetric PSD
    ok &= ev[:, 0] * limits.max_condition > ev[:, 2]
    p_A, ok = _solve3(A, c, ok)
    return p_A, ok & (p_A[:, 2] > limits.min_depth_m)


def _refine_inverse_depth(R_CA: np.ndarray, p_CA: np.ndarray, xy: np.ndarray,
                          valid: np.ndarray, p_A: np.ndarray, ok: np.ndarray,
                          limits: TriangulationLimits) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton from ``p_A`` on the anchor's inverse-depth point ``x = (alpha, beta,
    rho)`` (F,3) against the views' ``xy``; ``ok`` cleared where a view falls behind its
    camera or a step is singular."""
    F = xy.shape[0]
    invalid = ~valid
    wgt = valid.astype(float)
    # Inverse depth in the anchor: p_Ci = R_CA (alpha, beta, 1) / rho + p_CiA = J x + R_CA[:, 2].
    z_A = np.where(ok, p_A[:, 2], 1.0)
    x = p_A / z_A[:, None]
    x[:, 2] = 1.0 / z_A
    J = np.concatenate([R_CA[..., :2], p_CA[..., None]], axis=-1)   # dh/dx (F,m,3,3)
    J_xy, J_z, R_CA_z = J[..., :2, :], J[..., 2:, :], R_CA[..., 2]
    active = ok.copy()
    for _ in range(limits.iterations):
        h = np.einsum("fmij,fj->fmi", J, x) + R_CA_z
        ok &= ((h[..., 2] > 0) | invalid).all(1) | ~active
        active &= ok
        hz = np.where(active[:, None] & valid, h[..., 2], 1.0)
        z = h[..., :2] / hz[..., None]
        # Rows dz/dx = (J_xy - z J_z) / h_z and residuals, weighted: [H | r] (F,2m,4).
        Hr = np.concatenate([(J_xy - z[..., None] * J_z) * (wgt / hz)[..., None, None],
                             ((xy - z) * wgt[..., None])[..., None]], axis=-1).reshape(F, -1, 4)
        M = np.swapaxes(Hr, -1, -2) @ Hr
        dx, solved = _solve3(M[:, :3, :3], M[:, :3, 3], active)
        ok &= solved | ~active
        x = x + dx
        adx = np.abs(dx)
        active &= (adx[:, 0] + adx[:, 1] >= 1e-9) | (adx[:, 2] >= 1e-9 * (1.0 + np.abs(x[:, 2])))
        if not active.any():
            break
    return x, ok & (x[:, 2] > 0)


def feature_jacobians(R_WB: np.ndarray, p_WB: np.ndarray, T_BC: np.ndarray, p_W: np.ndarray,
                      xy: np.ndarray, valid: np.ndarray | None = None,
                      lin: tuple[np.ndarray, np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``r`` (F,2m), clone Jacobians ``H_x`` (F,m,2,6), landmark Jacobians
    ``H_f`` (F,2m,3) and ``ok`` (F,): False where the landmark is behind one of the
    (valid) cameras.

    ``H_x[:, i]`` are view ``i``'s two rows on its own clone's ``[dtheta, dp]``; its
    rows on the other clones are zero, so only these blocks are formed.
    ``R_WB`` (F,m,3,3), ``p_WB`` (F,m,3), ``p_W`` (F,3), ``xy`` (F,m,2), ``valid`` (F,m).
    ``lin``: the clone poses ``(R_WB, p_WB)`` to evaluate the Jacobians at (first
    estimates, :class:`~lbdu_gtsam.msckf.state.MsckfState`); the residual is always
    the estimate's. None: the Jacobians at the estimate too.
    """
    F, m = xy.shape[:2]
    valid = np.ones((F, m), bool) if valid is None else valid
    p_B, inv, z, ok = _project(R_WB, p_WB, T_BC, p_W, valid)
    r = (xy - z).reshape(F, -1)
    if lin is not None:
        R_WB, p_WB = lin
        p_B, inv, z, ok_lin = _project(R_WB, p_WB, T_BC, p_W, valid)
        ok &= ok_lin
    # d z / d p_B = J_pi R_CB with J_pi = [I | -z] / Z.
    R_CB = T_BC[:3, :3].T
    J_pi_CB = (R_CB[:2] - z[..., None] * R_CB[2:]) * inv[..., None, None]
    H_f = J_pi_CB @ np.swapaxes(R_WB, -1, -2)    # d z / d p_W
    H_th = J_pi_CB @ so3.hat(p_B)                 # R = R^ Exp(dtheta): p_B ~ p_B + p_B^ dtheta
    H_x = np.concatenate([H_th, -H_f], axis=-1)
    return r, H_x, H_f.reshape(F, -1, 3), ok


def _project(R_WB: np.ndarray, p_WB: np.ndarray, T_BC: np.ndarray, p_W: np.ndarray,
             valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``p_B`` (F,m,3), ``1/Z`` (F,m) (1 behind the camera), ``z = (X/Z, Y/Z)`` (F,m,2) of
    the landmarks in the views, and ``ok`` (F,): every valid view has it in front."""
    R_BC, p_BC = T_BC[:3, :3], T_BC[:3, 3]
    p_B = np.einsum("fmji,fmj->fmi", R_WB, p_W[:, None] - p_WB)
    p_C = (p_B - p_BC) @ R_BC
    front = (p_C[..., 2] > 0) & valid
    inv = 1.0 / np.where(front, p_C[..., 2], 1.0)
    return p_B, inv, p_C[..., :2] * inv[..., None], (front | ~valid).all(1)


def whiten(W: np.ndarray, r: np.ndarray, H_x: np.ndarray,
           H_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply each view's 2x2 whitener ``W`` (F,m,2,2) to its two rows of ``r`` (F,2m),
    ``H_x`` (F,m,2,6) and ``H_f`` (F,2m,3)."""
    F, m = W.shape[:2]
    return ((W @ r.reshape(F, m, 2, 1)).reshape(r.shape), W @ H_x,
            (W @ H_f.reshape(F, m, 2, 3)).reshape(H_f.shape))


def nullspace_project(r: np.ndarray, H_x: np.ndarray,
                      H_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project onto the left null space of each ``H_f``: ``(Q_2^T r, Q_2^T H_x)``, 2m-3 rows.

    ``r`` (F,2m), ``H_x`` (F,m,2,6) per-view blocks (:func:`feature_jacobians`),
    ``H_f`` (F,2m,3); ``Q_2^T H_x`` comes back dense over the views' clones, (F,2m-3,6m).
    ``Q_2`` (from one batched Householder QR) has orthonormal columns, so unit
    measurement noise stays unit. A Householder reflector of a column with zero
    trailing rows leaves those rows alone, so a feature padded to ``m`` slots from
    ``n`` views has its ``2n - 3`` rows first and exact zeros after them.
    """
    F, m = H_x.shape[:2]
    Q = np.linalg.qr(H_f, mode="complete")[0]
    Q2t = np.swapaxes(Q[..., 3:], -1, -2)
    k = Q2t.shape[1]
    H_o = np.swapaxes(np.swapaxes(Q2t.reshape(F, k, m, 2), 1, 2) @ H_x, 1, 2).reshape(F, k, 6 * m)
    return (Q2t @ r[..., None])[..., 0], H_o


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
    """Thin QR of a tall ``H``: the same information in at most ``H.shape[1]`` rows.

    The triangular factor of ``[H | r]`` holds both ``R`` and ``Q^T r``, so ``Q``
    itself is never formed.
    """
    n = H.shape[1]
    if H.shape[0] <= n:
        return r, H
    R = np.linalg.qr(np.concatenate([H, r[:, None]], axis=1), mode="r")
    return R[:n, n], R[:n, :n]


def ekf_update(P: np.ndarray, H: np.ndarray, r: np.ndarray, var: float = 1.0,
               cols: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Correction ``dx = K r`` and ``P+ = P - K S K^T`` (symmetrized), noise ``var I``.

    ``H`` (k, c) is the Jacobian on the states ``cols``; it is zero on all others
    (those columns are never formed).
    """
    PHt = P[:, cols] @ H.T
    S = H @ PHt[cols] + var * np.eye(len(r))
    L = np.linalg.cholesky(S)
    # K = P H^T S^-1 via the Cholesky factor: W = P H^T L^-T, K S K^T = W W^T;
    # one triangular solve gives both L^-1 H P and L^-1 r.
    B = solve_triangular(L, np.concatenate([PHt.T, r[:, None]], axis=1), lower=True)
    W = B[:, :-1].T
    dx = W @ B[:, -1]
    P_new = P - W @ W.T
    return dx, 0.5 * (P_new + P_new.T)
