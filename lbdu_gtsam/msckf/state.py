"""MSCKF state: the IMU state, a sliding window of camera-time body clones, and
the joint error covariance.

Covariance layout ``[IMU (15) | clone_0 (6) | clone_1 (6) | ...]``, a clone's
error being ``[dtheta, dp]`` of the body pose at its camera stamp (oldest first).
The IMU block is propagated every sample; its cross-covariance with the clones
is brought up to date lazily with the accumulated transition (:meth:`sync`), so
the per-sample cost does not grow with the window.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.msckf.propagation import NB

CLONE_DIM = 6


@dataclass
class Clone:
    id: int
    t_ns: int
    R_WB: np.ndarray
    p_WB: np.ndarray


@dataclass
class MsckfState:
    """Mean ``R_WB, v_WB (m/s), p_WB (m), b = [b_g rad/s, b_a m/s^2]`` and covariance ``P``."""

    R_WB: np.ndarray
    v_WB: np.ndarray
    p_WB: np.ndarray
    b: np.ndarray
    P: np.ndarray
    clones: list[Clone] = field(default_factory=list)
    # Transition accumulated since the last sync, applied to the IMU-clone block.
    Phi_pending: np.ndarray = field(default_factory=lambda: np.eye(NB))
    _next_id: int = 0

    @property
    def dim(self) -> int:
        return NB + CLONE_DIM * len(self.clones)

    def propagate_cov(self, Phi: np.ndarray, Qd: np.ndarray) -> None:
        """Apply steps ``Phi`` (n,15,15), ``Qd`` (n,15,15) to the IMU block."""
        P = self.P[:NB, :NB]
        acc = self.Phi_pending
        for F, Q in zip(Phi, Qd):
            P = F @ P @ F.T + Q
            acc = F @ acc
        self.P[:NB, :NB] = 0.5 * (P + P.T)
        self.Phi_pending = acc

    def sync(self) -> None:
        """Bring the IMU-clone cross-covariance up to the current IMU time."""
        if self.clones:
            cross = self.Phi_pending @ self.P[:NB, NB:]
            self.P[:NB, NB:] = cross
            self.P[NB:, :NB] = cross.T
        self.Phi_pending = np.eye(NB)

    def augment(self, t_ns: int) -> Clone:
        """Clone the current body pose; its error is the IMU's ``[dtheta, dp]``."""
        self.sync()
        n = self.dim
        rows = np.r_[0:3, 6:9]
        P = np.zeros((n + CLONE_DIM, n + CLONE_DIM))
        P[:n, :n] = self.P
        P[n:, :n] = self.P[rows, :]
        P[:n, n:] = self.P[:, rows]
        P[n:, n:] = self.P[np.ix_(rows, rows)]
        self.P = P
        clone = Clone(self._next_id, int(t_ns), self.R_WB.copy(), self.p_WB.copy())
        self._next_id += 1
        self.clones.append(clone)
        return clone

    def marginalize(self, index: int) -> None:
        """Drop clone ``index`` (position in the window) and its covariance rows."""
        self.sync()
        s = NB + CLONE_DIM * index
        keep = np.r_[0:s, s + CLONE_DIM:self.dim]
        self.P = self.P[np.ix_(keep, keep)]
        del self.clones[index]

    def clone_column(self, index: int) -> int:
        return NB + CLONE_DIM * index

    def boxplus(self, dx: np.ndarray) -> None:
        """Apply a correction ``dx`` (dim,) on the manifold (right rotation error)."""
        self.R_WB = self.R_WB @ so3.exp(dx[0:3])
        self.v_WB = self.v_WB + dx[3:6]
        self.p_WB = self.p_WB + dx[6:9]
        self.b = self.b + dx[9:15]
        if self.clones:
            d = dx[NB:].reshape(-1, CLONE_DIM)
            dR = so3.exp(d[:, :3])
            for c, dRi, dpi in zip(self.clones, dR, d[:, 3:]):
                c.R_WB = c.R_WB @ dRi
                c.p_WB = c.p_WB + dpi
