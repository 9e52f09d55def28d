"""Causal cubic Hermite spline of the raw IMU input (numpy; shared by training and estimators).

Knots are the samples: ``S(t_k) = u_k``. Knot slopes are backward differences,
``S'(t_0) = 0`` and ``S'(t_k) = (u_k - u_{k-1}) / (t_k - t_{k-1})``, so the segment
``[t_k, t_{k+1}]`` depends on samples up to ``k+1`` only: the spline never looks
further ahead than the sample that closes the segment, which an online filter has.

The bias ODE is integrated by explicit Euler at the IMU rate, so it only reads
the spline at knots (``u_k``, ``slopes[k]``); :class:`CausalHermiteSpline`
evaluates it anywhere for finer solvers and for plots.
"""

from __future__ import annotations

import numpy as np


def knot_slopes(t_s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Backward-difference slopes (N, D) of samples ``u`` (N, D) at times ``t_s`` (N,) s."""
    u = np.asarray(u, dtype=float)
    m = np.zeros_like(u)
    m[1:] = np.diff(u, axis=0) / np.diff(np.asarray(t_s, dtype=float))[:, None]
    return m


class CausalHermiteSpline:
    """Piecewise cubic Hermite interpolant with :func:`knot_slopes` as tangents."""

    def __init__(self, t_s: np.ndarray, u: np.ndarray) -> None:
        self.t_s = np.asarray(t_s, dtype=float)
        self.u = np.asarray(u, dtype=float)
        if self.t_s.ndim != 1 or len(self.t_s) < 2 or np.any(np.diff(self.t_s) <= 0):
            raise ValueError("spline knots need at least 2 strictly increasing times")
        self.m = knot_slopes(self.t_s, self.u)

    def _segment(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, len(self.t_s) - 2)
        h = self.t_s[k + 1] - self.t_s[k]
        return k, h, (t - self.t_s[k]) / h

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """``S(t)`` (..., D) at times ``t`` (...) s, extrapolating the end segments."""
        k, h, x = self._segment(t)
        x2, x3 = x * x, x * x * x
        h00, h10 = 2 * x3 - 3 * x2 + 1, x3 - 2 * x2 + x
        h01, h11 = -2 * x3 + 3 * x2, x3 - x2
        return ((h00[..., None] * self.u[k] + (h10 * h)[..., None] * self.m[k])
                + (h01[..., None] * self.u[k + 1] + (h11 * h)[..., None] * self.m[k + 1]))

    def derivative(self, t: np.ndarray) -> np.ndarray:
        """``S'(t)`` (..., D) in units of ``u`` per second."""
        k, h, x = self._segment(t)
        x2 = x * x
        d00, d10 = (6 * x2 - 6 * x) / h, 3 * x2 - 4 * x + 1
        d01, d11 = (-6 * x2 + 6 * x) / h, 3 * x2 - 2 * x
        return ((d00[..., None] * self.u[k] + d10[..., None] * self.m[k])
                + (d01[..., None] * self.u[k + 1] + d11[..., None] * self.m[k + 1]))
