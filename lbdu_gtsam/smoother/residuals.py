"""Factor errors of an optimized graph, whitened, with the dof each one keeps.

For a factor ``i`` at the optimum, ``chi2_i = 2 * factor.error(values)`` is its
whitened squared residual. Its dimension ``d_i`` is the row count of its
whitened linearization: the noise model's dimension, or ``2 m - 3`` for a smart
factor of ``m`` observations (the landmark is eliminated). At an optimum the
residuals are not ``d_i`` free draws: each factor also pulled the estimate
towards itself. To first order ``E[chi2_i] = d_i - h_i`` with the leverage
``h_i = tr(A_i (A^T A)^-1 A_i^T)`` of its whitened Jacobian rows ``A_i`` in the
whole graph's ``A``; the leverages sum to the number of variables, so the sum
of ``d_i - h_i`` is the graph's residual dof. A strong prior that alone fixes
its variables keeps ``d_i - h_i`` close to 0, an IMU factor some of its 9.

Groups (``kind``): ``imu`` (``ImuFactor``, ``CombinedImuFactor`` or the learned
Python IMU factor), ``bias`` (bias random walk or the learned bias factor),
``vision`` (smart factors), ``prior`` (priors: the initial state and the
zero-velocity priors at rest), ``rest`` (no-motion between-pose factors),
``marginal`` (the fixed-lag smoother's marginal priors: they are part of ``A``,
but their error is no measurement and is not tested). A smart factor whose
triangulation is not valid (degenerate, behind the camera, too far, or rejected
by the dynamic outlier threshold) contributes nothing and is marked unused.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.linalg import cho_factor, cho_solve

DENSE_MAX = 3000  # variables (200 keyframes): dense matrices of 72 MB, ~1 s to invert


@dataclass
class FactorResiduals:
    """Per factor (F,): ``kind``, ``chi2`` (2 * error), ``dim`` (whitened rows),
    ``leverage``, ``used`` (counted in the statistics). ``expected_chi2 = dim -
    leverage`` is the first-order mean."""

    kind: np.ndarray
    chi2: np.ndarray
    dim: np.ndarray
    leverage: np.ndarray
    used: np.ndarray

    @property
    def expected_chi2(self) -> np.ndarray:
        return self.dim - self.leverage


def factor_kind(f: gtsam.NonlinearFactor) -> str:
    """The group of a factor built by :mod:`lbdu_gtsam.smoother.graph` (module doc)."""
    name = type(f).__name__
    if name.startswith("SmartProjection"):
        return "vision"
    if name == "LinearContainerFactor":
        return "marginal"
    if name.startswith("PriorFactor"):
        return "prior"
    if name == "BetweenFactorPose3":
        return "rest"
    if name in ("ImuFactor", "CombinedImuFactor"):
        return "imu"
    if name == "BetweenFactorConstantBias":
        return "bias"
    if name == "CustomFactor":
        # The learned IMU factor ties poses and velocities; the learned bias factor only biases.
        chars = {chr(gtsam.Symbol(k).chr()) for k in f.keys()}
        return "imu" if "x" in chars else "bias"
    return name


def _valid(f: gtsam.NonlinearFactor, values: gtsam.Values) -> bool:
    return f.point(values).valid() if type(f).__name__.startswith("SmartProjection") else True


def factor_residuals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                     dense_max: int = DENSE_MAX) -> FactorResiduals:
    """Errors, dimensions and leverages of every factor of ``graph`` at ``values``
    (removed slots of a fixed-lag smoother's graph are skipped). The covariance
    blocks come from a dense inverse of ``A^T A`` up to ``dense_max`` variables,
    else from GTSAM's marginals, one joint marginal per factor."""
    kdim = {k: int(d) for k, d in values.dims().items()}
    offset = dict(zip(kdim, np.cumsum([0] + list(kdim.values()))[:-1].tolist()))
    n = sum(kdim.values())
    kinds, chi2, dims, used, blocks = [], [], [], [], []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        keys = list(f.keys())
        one = gtsam.GaussianFactorGraph()
        one.push_back(f.linearize(values))
        A, _ = one.jacobian(gtsam.Ordering(keys))
        cols = np.concatenate([offset[k] + np.arange(kdim[k]) for k in keys])
        kind, ok = factor_kind(f), _valid(f, values)
        kinds.append(kind)
        chi2.append(2.0 * f.error(values))
        dims.append(A.shape[0] if ok else 0)
        used.append(ok and kind != "marginal")
        blocks.append((keys, cols, A))
    cov = _dense_covariance(blocks, n) if n <= dense_max else None
    marginals = None if cov is not None else gtsam.Marginals(graph, values)
    lev = np.zeros(len(blocks))
    for m, (keys, cols, A) in enumerate(blocks):
        if not dims[m]:
            continue
        S = cov[np.ix_(cols, cols)] if cov is not None else \
            marginals.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
        lev[m] = float(np.sum((A @ S) * A))
    return FactorResiduals(np.asarray(kinds), np.asarray(chi2), np.asarray(dims), lev,
                           np.asarray(used))


def _dense_covariance(blocks: list, n: int) -> np.ndarray:
    """``(A^T A)^-1`` (n,n) from the factors' whitened Jacobian blocks.

    Scaled to a unit diagonal first: datasheet bias walks put ~1e11 next to ~1 on the
    diagonal, beyond what an unscaled Cholesky survives. Should the system still be
    singular (a variable nothing determines), the pseudo-inverse: leverages then sum
    to the rank."""
    H = np.zeros((n, n))
    for _, cols, A in blocks:
        H[np.ix_(cols, cols)] += A.T @ A
    s = 1.0 / np.sqrt(np.where(np.diag(H) > 0, np.diag(H), 1.0))
    Hs = H * s[:, None] * s[None, :]
    try:
        inv = cho_solve(cho_factor(Hs), np.eye(n))
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(Hs, hermitian=True)
    return inv * s[:, None] * s[None, :]
