"""IMU propagation for the error-state MSCKF: navigation mean and error-state transition.

Error state ``[dtheta, dv, dp, db_g, db_a]`` (15) with the local (right) rotation
error ``R = R^ Exp(dtheta)`` and additive errors elsewhere. Each step holds one input
constant (the step inputs of :mod:`lbdu_gtsam.integration`: midpoint or zero-order
hold), as training's preintegration does:

    R_{k+1} = R_k Exp(w dt),  v_{k+1} = v_k + (R_k a + g) dt,
    p_{k+1} = p_k + v_k dt + 1/2 (R_k a + g) dt^2,

with ``w, a`` the bias-corrected step gyro (rad/s) and accel (m/s^2). All functions
take a leading batch axis of steps so one camera interval is one numpy call.
"""

from __future__ import annotations

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.types import GRAVITY_MPS2

G_W = np.array([0.0, 0.0, -GRAVITY_MPS2])


def gravity_W(gravity_mps2: float = GRAVITY_MPS2) -> np.ndarray:
    """``g`` in the world frame (z up), m/s^2: a model's folded gravity magnitude."""
    return np.array([0.0, 0.0, -gravity_mps2])

# Error-state layout.
TH, V, P, BG, BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
NB = 15


def integrate_nav(R_WB: np.ndarray, v_WB: np.ndarray, p_WB: np.ndarray, w_B: np.ndarray,
                  a_B: np.ndarray, dt_s: np.ndarray, dR: np.ndarray | None = None,
                  g_W: np.ndarray = G_W) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate ``n`` steps from one state; returns ``R (n+1,3,3), v (n+1,3), p (n+1,3)``.

    ``w_B`` (n,3) rad/s and ``a_B`` (n,3) m/s^2 are bias-corrected, ``dt_s`` (n,) s;
    ``dR``: the increments ``Exp(w_B dt_s)`` (n,3,3) when the caller has them; ``g_W``:
    gravity (:func:`gravity_W`).
    """
    n = len(dt_s)
    dR = so3.exp(w_B * dt_s[:, None]) if dR is None else dR
    R = np.empty((n + 1, 3, 3))
    R[0] = R_WB
    for j in range(n):
        R[j + 1] = R[j] @ dR[j]
    acc_W = np.einsum("nij,nj->ni", R[:-1], a_B) + g_W
    dt = dt_s[:, None]
    v = np.empty((n + 1, 3))
    v[0] = v_WB
    v[1:] = v_WB + np.cumsum(acc_W * dt, axis=0)
    p = np.empty((n + 1, 3))
    p[0] = p_WB
    p[1:] = p_WB + np.cumsum(v[:-1] * dt + 0.5 * acc_W * dt * dt, axis=0)
    return R, v, p


def error_dynamics(R_WB: np.ndarray, w_B: np.ndarray, a_B: np.ndarray,
                   F_bb: np.ndarray) -> np.ndarray:
    """Continuous error-state Jacobian ``F`` (n,15,15) at zero error.

    ``dtheta' = -w^ dtheta - db_g``, ``dv' = -R a^ dtheta - R db_a``, ``dp' = dv``,
    ``db' = F_bb db`` with ``F_bb = df/db`` (n,6,6) from the bias model (0 for a walk).
    """
    n = len(w_B)
    F = np.zeros((n, NB, NB))
    F[:, TH, TH] = -so3.hat(w_B)
    F[:, TH, BG] = -np.eye(3)
    F[:, V, TH] = -R_WB @ so3.hat(a_B)
    F[:, V, BA] = -R_WB
    F[:, P, V] = np.eye(3)
    F[:, 9:, 9:] = F_bb
    return F


def transition(R_WB: np.ndarray, w_B: np.ndarray, a_B: np.ndarray, F_bb: np.ndarray,
               dt_s: np.ndarray, dR: np.ndarray | None = None) -> np.ndarray:
    """``Phi = exp(F dt)`` (n,15,15): second-order series, rotation block exact.

    The neglected terms are third order in ``|F| dt`` (about 1e-8 at 200 Hz and
    1 rad/s); the attitude block uses the exact ``Exp(w dt)^T`` (``dR``, when the
    caller has it).
    """
    Fdt = error_dynamics(R_WB, w_B, a_B, F_bb) * dt_s[:, None, None]
    Phi = np.eye(NB) + Fdt + 0.5 * (Fdt @ Fdt)
    dR = so3.exp(w_B * dt_s[:, None]) if dR is None else dR
    Phi[:, TH, TH] = np.swapaxes(dR, -1, -2)
    return Phi


def process_noise(R_WB: np.ndarray, noise_psd: np.ndarray, bias_walk_psd: np.ndarray,
                  dt_s: np.ndarray) -> np.ndarray:
    """``Q_d = G Q_c G^T dt`` (n,15,15), ``Q_c = blkdiag(Q_ng, Q_na, Q_bg, Q_ba)``.

    ``noise_psd`` (n,6) gyro (rad/s)^2/Hz and accel (m/s^2)^2/Hz densities (diagonal),
    ``bias_walk_psd`` (6,). ``G`` maps ``n_g -> -dtheta'``, ``n_a -> -R dv'``.
    """
    n = len(dt_s)
    dt = dt_s[:, None]
    Q = np.zeros((n, NB, NB))
    idx = np.arange(3)
    Q[:, idx, idx] = noise_psd[:, :3] * dt
    Q[:, V, V] = np.einsum("nij,nj,nkj->nik", R_WB, noise_psd[:, 3:] * dt, R_WB)
    Q[:, 9 + np.arange(6), 9 + np.arange(6)] = bias_walk_psd[None, :] * dt
    return Q


def transition_fej(R_lin: np.ndarray, v_lin: np.ndarray, p_lin: np.ndarray, R_end: np.ndarray,
                   v_end: np.ndarray, p_end: np.ndarray, w_B: np.ndarray, a_B: np.ndarray,
                   F_bb: np.ndarray, dt_s: np.ndarray, g_W: np.ndarray = G_W) -> np.ndarray:
    """First-estimate ``Phi`` (n,15,15) (OpenVINS' FEJ): :func:`transition` at the steps'
    first-estimate start ``R_lin (n,3,3), v_lin, p_lin (n,3)``, with its attitude column
    written through the state itself, as the propagated end ``R_end, v_end, p_end``
    (each step's own end, from the current estimate) minus that start:

        Phi_thth = R_end^T R_lin,  Phi_vth = -[v_end - v_lin - g dt]x R_lin,
        Phi_pth = -[p_end - p_lin - v_lin dt - 1/2 g dt^2]x R_lin.

    Where the start is the current estimate these are the exact Jacobians of the
    step with its input held (``(R a dt)^ R = R a^ dt``). With them the global translation
    and the yaw about gravity, ``N(x) = [[0, R^T g], [0, -v^ g], [I, -p^ g], 0, 0]``,
    map exactly, ``Phi N(x_lin) = N(x_end)``, whatever the correction between the
    first and the current estimate: these four directions stay unobservable.
    """
    Phi = transition(R_lin, w_B, a_B, F_bb, dt_s)
    dt = dt_s[:, None]
    dv = v_end - v_lin - g_W * dt
    dp = p_end - p_lin - v_lin * dt - 0.5 * g_W * dt * dt
    Phi[:, TH, TH] = np.swapaxes(R_end, -1, -2) @ R_lin
    Phi[:, V, TH] = -so3.hat(dv) @ R_lin
    Phi[:, P, TH] = -so3.hat(dp) @ R_lin
    return Phi
