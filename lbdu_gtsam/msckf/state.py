"""MSCKF state: the IMU state, a sliding window of camera-time body clones, and
the joint error covariance.

Covariance layout ``[IMU (15) | clone_0 (6) | clone_1 (6) | ...]``, a clone's
error being ``[dtheta, dp]`` of the body pose at its camera stamp (oldest first).
The IMU block is propagated every sample; its cross-covariance with the clones
is brought up to date lazily with the accumulated transition (:meth:`sync`), so
the per-sample cost does not grow with the window.

First-estimate Jacobians (``fej``, OpenVINS' FEJ): the IMU's first estimate is its
propagated mean, which an update corrects but does not move; a clone's is the IMU's
at its stamp. The propagation's attitude columns (:func:`transition_fej`) and the
feature Jacobians (:meth:`linearization_poses`) are evaluated there, so every
Jacobian of a state is taken at one point and the linearized system keeps the four
unobservable directions (global position, yaw) that the nonlinear one has; with
Jacobians at the latest estimates it gains spurious information on yaw.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.msckf.propagation import G_W, NB, transition, transition_fej

CLONE_DIM = 6
_POSE = np.r_[0:3, 6:9]   # the IMU error's [dtheta, dp] rows


@dataclass
class MsckfState:
    """Mean ``R_WB, v_WB (m/s), p_WB (m), b = [b_g rad/s, b_a m/s^2]`` and covariance ``P``.

    The window's clones, oldest first: ``clone_ids``, camera stamps ``clone_t_ns``
    and body poses ``clone_R_WB`` (n,3,3), ``clone_p_WB`` (n,3) m, kept stacked so
    that updates gather and correct them in one numpy call.
    """

    R_WB: np.ndarray
    v_WB: np.ndarray
    p_WB: np.ndarray
    b: np.ndarray
    P: np.ndarray
    clone_ids: list[int] = field(default_factory=list)
    clone_t_ns: list[int] = field(default_factory=list)
    clone_R_WB: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    clone_p_WB: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # Transition accumulated since the last sync, applied to the IMU-clone block
    # (None: the identity, nothing pending).
    Phi_pending: np.ndarray | None = None
    # First estimates (module doc): the IMU's ``(R, v, p)`` and the clones' poses.
    fej: bool = False
    fej_nav: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    clone_R_fej: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    clone_p_fej: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    _next_id: int = 0

    def __post_init__(self) -> None:
        if self.fej and self.fej_nav is None:
            self.fej_nav = (self.R_WB.copy(), self.v_WB.copy(), self.p_WB.copy())

    @property
    def n_clones(self) -> int:
        return len(self.clone_ids)

    @property
    def dim(self) -> int:
        return NB + CLONE_DIM * self.n_clones

    def transition(self, R: np.ndarray, v: np.ndarray, p: np.ndarray, w_B: np.ndarray,
                   a_B: np.ndarray, F_bb: np.ndarray, dt_s: np.ndarray,
                   dR: np.ndarray | None = None, g_W: np.ndarray = G_W) -> np.ndarray:
        """``Phi`` (n,15,15) of the steps from the current mean whose propagated means are
        ``R (n+1,3,3), v, p (n+1,3)`` (``integrate_nav``): at the first estimates with
        ``fej`` (the first step's start is the IMU's, each later one's the propagated mean,
        no update came between; the end becomes the next first estimate), else
        :func:`transition` at the current means."""
        if not self.fej:
            return transition(R[:-1], w_B, a_B, F_bb, dt_s, dR)
        R0, v0, p0 = self.fej_nav
        start = (np.concatenate([R0[None], R[1:-1]]), np.concatenate([v0[None], v[1:-1]]),
                 np.concatenate([p0[None], p[1:-1]]))
        self.fej_nav = (R[-1].copy(), v[-1].copy(), p[-1].copy())
        return transition_fej(*start, R[1:], v[1:], p[1:], w_B, a_B, F_bb, dt_s, g_W)

    def linearization_poses(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Clone poses ``(R_WB, p_WB)`` at window positions ``idx`` at which the feature
        Jacobians are evaluated: the first estimates with ``fej``, else None (the means)."""
        return (self.clone_R_fej[idx], self.clone_p_fej[idx]) if self.fej else None

    def propagate_cov(self, Phi: np.ndarray, Qd: np.ndarray) -> None:
        """Apply steps ``Phi`` (n,15,15), ``Qd`` (n,15,15) to the IMU block."""
        P = self.P[:NB, :NB]
        acc = self.Phi_pending
        for F, Q in zip(Phi, Qd):
            P = F @ P @ F.T + Q
            acc = F if acc is None else F @ acc
        self.P[:NB, :NB] = 0.5 * (P + P.T)
        self.Phi_pending = acc

    def sync(self) -> None:
        """Bring the IMU-clone cross-covariance up to the current IMU time."""
        if self.Phi_pending is not None and self.clone_ids:
            cross = self.Phi_pending @ self.P[:NB, NB:]
            self.P[:NB, NB:] = cross
            self.P[NB:, :NB] = cross.T
        self.Phi_pending = None

    def augment(self, t_ns: int) -> int:
        """Clone the current body pose (its error is the IMU's ``[dtheta, dp]``); its id."""
        self.sync()
        n = self.dim
        P = np.empty((n + CLONE_DIM, n + CLONE_DIM))
        P[:n, :n] = self.P
        P[n:, :n] = self.P[_POSE]
        P[:n, n:] = self.P[:, _POSE]
        P[n:, n:] = self.P[_POSE][:, _POSE]
        self.P = P
        self.clone_ids.append(self._next_id)
        self.clone_t_ns.append(int(t_ns))
        self.clone_R_WB = np.concatenate([self.clone_R_WB, self.R_WB[None]])
        self.clone_p_WB = np.concatenate([self.clone_p_WB, self.p_WB[None]])
        if self.fej:
            self.clone_R_fej = np.concatenate([self.clone_R_fej, self.fej_nav[0][None]])
            self.clone_p_fej = np.concatenate([self.clone_p_fej, self.fej_nav[2][None]])
        self._next_id += 1
        return self._next_id - 1

    def marginalize(self, index: int) -> None:
        """Drop clone ``index`` (position in the window) and its covariance rows."""
        self.sync()
        rows = np.arange(NB + CLONE_DIM * index, NB + CLONE_DIM * (index + 1))
        self.P = np.delete(np.delete(self.P, rows, 0), rows, 1)
        del self.clone_ids[index], self.clone_t_ns[index]
        self.clone_R_WB = np.delete(self.clone_R_WB, index, axis=0)
        self.clone_p_WB = np.delete(self.clone_p_WB, index, axis=0)
        if self.fej:
            self.clone_R_fej = np.delete(self.clone_R_fej, index, axis=0)
            self.clone_p_fej = np.delete(self.clone_p_fej, index, axis=0)

    def boxplus(self, dx: np.ndarray) -> None:
        """Apply a correction ``dx`` (dim,) on the manifold (right rotation error)."""
        d = dx[NB:].reshape(-1, CLONE_DIM)
        dR = so3.exp(np.concatenate([dx[None, 0:3], d[:, :3]]))
        self.R_WB = self.R_WB @ dR[0]
        self.v_WB = self.v_WB + dx[3:6]
        self.p_WB = self.p_WB + dx[6:9]
        self.b = self.b + dx[9:15]
        self.clone_R_WB = self.clone_R_WB @ dR[1:]
        self.clone_p_WB = self.clone_p_WB + d[:, 3:]
