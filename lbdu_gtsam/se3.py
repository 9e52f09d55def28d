"""Rigid transforms as 4x4 numpy matrices (estimation side).

``T_AB = make_T(R_AB, p_AB)`` maps B coordinates to A coordinates,
``x_A = R_AB x_B + p_AB``; :func:`inverse` gives ``T_BA``. Both accept a
leading batch axis.
"""

from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[[R, t], [0, 1]]`` of shape ``(..., 4, 4)`` from ``R (..., 3, 3)``, ``t (..., 3)``."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``[[R^T, -R^T t], [0, 1]]``."""
    T = np.asarray(T, dtype=float)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(R_inv, -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3]))
