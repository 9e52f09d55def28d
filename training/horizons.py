"""Multi-horizon NLL of the IMU residuals under a covariance that includes the bias error.

Stage 3 scores 0.2 s windows, where a bias error ``db`` (its ``e_R ~ db t``) and its
drift are invisible; the smoother weighs seconds at once. Here windows of several
lengths (:data:`HORIZONS_S`, 0.2 to 5 s, each tiled over the data) are scored at
their end under the covariance of a 15-state error ``x = [phi, v, p, db_g, db_a]``,
``db = b - b^`` the error of the bias the inputs were corrected with. The
measurement error is ``n_k + db_k``, so ``db`` enters ``phi, v, p`` through the same
columns ``B_k`` as the white noise (Forster et al.'s ``-J dt`` with their sign,
``db = b^ - b``)::

    x_{k+1} = [[A_k, B_k], [0, I]] x_k + [B_k; 0] n_k + [0; I] w_k
    n_k ~ N(0, diag(white) / dt_k),  w_k ~ N(0, diag(walk) dt_k)
    x_0 ~ N(0, diag(gt, b0))

``A_k``, ``B_k`` as in :mod:`lbdu_gtsam.preintegration`; ``b0`` is the variance of the
start bias's error (the ODE rollout's, a fitted constant), ``gt`` the ground-truth
floor of :mod:`lbdu_gtsam.training.losses` (at the start, carried by the recursion,
and again at the end). The end covariance is linear in the 27 variances
``theta = [white (6), walk (6), b0 (6), gt (9)]``: ``Cov(e)_cd = sum_j basis[c, d, j]
theta_j`` with ``basis`` from the rows of ``Phi(N, k)``, one backward pass per window
that does not depend on ``theta``, so a fit evaluates the NLL without propagating.

Closed form at rest (``w = a = 0``, ``Jr = I``), rotation, ``N`` samples of ``dt``::

    Var(e_phi) = sigma^2 T + sigma_b0^2 T^2 + q dt^3 sum_{m<N} m^2   (-> q T^3 / 3)

The fit keeps stage 3's decoupling: the velocity/position terms see the gyro-side
variances but do not move them (:func:`fit_variances`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from lbdu_gtsam import torch_so3
from lbdu_gtsam.choices import Integration
from lbdu_gtsam.integration import step_psd
from lbdu_gtsam.preintegration import preintegrate
from lbdu_gtsam.training.losses import window_residuals
from lbdu_gtsam.types import GRAVITY_MPS2

HORIZONS_S = (0.2, 0.5, 1.0, 2.0, 5.0)
WHITE, WALK, B0, GT = slice(0, 6), slice(6, 12), slice(12, 18), slice(18, 27)
N_THETA = 27
# theta entries of the gyro side (white, walk, b0, GT attitude): fitted on e_R only.
GYRO_THETA = np.r_[0:3, 6:9, 12:15, 18:21]


@dataclass
class HorizonSet:
    """Windows of one horizon: end residuals ``e`` (M, 9) [phi, v, p], their covariance
    ``basis`` (M, 9, 9, 27), ``valid`` (M,) (windows fully covered by GT), and for
    :mod:`~lbdu_gtsam.training.segment_walk` the start-bias error's columns ``J``
    (M, 9, 6) (``e ~ J db``), each window's sequence ``seq`` and start ``t0_s`` (M,)."""

    horizon_s: float
    e: torch.Tensor
    basis: torch.Tensor
    valid: torch.Tensor
    J: torch.Tensor | None = None
    seq: np.ndarray | None = None
    t0_s: np.ndarray | None = None

    def covariance(self, theta: torch.Tensor) -> torch.Tensor:
        """(M, 9, 9) end covariances for ``theta`` (27,)."""
        return self.basis @ theta


def _transition_terms(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor
                      ) -> tuple[torch.Tensor, ...]:
    """Per-sample pieces of ``A_k``, ``B_k`` (M, N, ...): ``R_k`` (the window's rotation
    before sample k), ``Exp(w_k dt_k)``, ``J_r(w_k dt_k)``."""
    phi = w * dt[..., None]
    R = preintegrate(w, a, dt).dR[..., :-1, :, :]
    return R, torch_so3.exp(phi), torch_so3.right_jacobian(phi)


def _step(R: torch.Tensor, E: torch.Tensor, Jr: torch.Tensor, a: torch.Tensor,
          dt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``A_k`` (..., 9, 9) and ``B_k`` (..., 9, 6) of one sample (module doc)."""
    h = dt[..., None, None]
    RaX = R @ torch_so3.hat(a)
    A = torch.eye(9, dtype=a.dtype).repeat(*a.shape[:-1], 1, 1)
    A[..., 0:3, 0:3] = E.transpose(-1, -2)
    A[..., 3:6, 0:3] = -RaX * h
    A[..., 6:9, 0:3] = -0.5 * RaX * h * h
    A[..., 6:9, 3:6] = torch.eye(3, dtype=a.dtype) * h
    B = torch.zeros(*a.shape[:-1], 9, 6, dtype=a.dtype)
    B[..., 0:3, 0:3] = Jr * h
    B[..., 3:6, 3:6] = R * h
    B[..., 6:9, 3:6] = 0.5 * R * h * h
    return A, B


def bias_error_transition(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """The 15-state ``[[A_k, B_k], [0, I]]`` (M, N, 15, 15) and the white-noise columns
    ``[B_k; 0]`` (M, N, 15, 6) of windows with corrected inputs ``w``, ``a`` (M, N, 3),
    ``dt`` (M, N) s, all at once (what :func:`covariance_basis` applies step by step)."""
    R, E, Jr = _transition_terms(w, a, dt)
    A9, B9 = _step(R, E, Jr, a, dt)
    A = torch.eye(15, dtype=w.dtype).repeat(*w.shape[:-1], 1, 1)
    A[..., :9, :9], A[..., :9, 9:] = A9, B9
    B = torch.zeros(*w.shape[:-1], 15, 6, dtype=w.dtype)
    B[..., :9, :] = B9
    return A, B


def covariance_basis(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor,
                     observe: Callable[[int, torch.Tensor, torch.Tensor], None] | None = None
                     ) -> torch.Tensor:
    """(M, 9, 9, 27) ``basis`` of the end covariances (module doc): backward over the
    samples, ``Psi = Phi(N, k)[:9] = [P, Pb]``, each noise's column through it times its
    transpose. With the block form of ``A15``, ``Psi A15 = [P A_k, P B_k + Pb]``: nothing
    15x15 is stored. ``observe(k, U, h)``, when given, sees step k's white-noise columns
    ``U = P B_k`` (M, 9, 6) and its ``dt`` ``h`` (M, 1, 1, 1) (:func:`block_basis`,
    :func:`horizon_set`)."""
    R, E, Jr = _transition_terms(w, a, dt)
    M, N = w.shape[:2]
    P = torch.eye(9, dtype=w.dtype).repeat(M, 1, 1)
    Pb = torch.zeros(M, 9, 6, dtype=w.dtype)
    basis = torch.zeros(M, 9, 9, N_THETA, dtype=w.dtype)

    def outer(U: torch.Tensor) -> torch.Tensor:   # (M, 9, J) -> (M, 9, 9, J)
        return U[:, :, None, :] * U[:, None, :, :]
    for k in range(N - 1, -1, -1):
        A, B = _step(R[:, k], E[:, k], Jr[:, k], a[:, k], dt[:, k])
        h = dt[:, k, None, None, None]
        U = P @ B
        basis[..., WHITE] += outer(U) / h
        if observe is not None:
            observe(k, U, h)
        basis[..., WALK] += outer(Pb) * h
        P, Pb = P @ A, Pb + U
    basis[..., B0] = outer(Pb)
    eye = torch.eye(9, dtype=w.dtype)
    basis[..., GT] = outer(P) + eye[:, :, None] * eye[:, None, :]
    return basis


def block_basis(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor, block: torch.Tensor,
                n_blocks: int, scheme: Integration
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`covariance_basis` for densities held per block of samples (the
    uncertainty net's stride): ``block`` (M, N+1) the block of each sample. Returns
    :func:`covariance_basis`'s basis (from the same pass, so a constant-density
    :class:`HorizonSet` needs no second one), ``white`` (M, 81, n_blocks, 6), so that
    the end covariance is ``white . psd_blocks + basis . theta`` with theta's WHITE
    entries zero, and the bias columns ``J`` (M, 9, 6). A step's density is its two samples' mixed by ``scheme``
    (:func:`~lbdu_gtsam.integration.step_psd`, linear), so its columns go to both
    samples' blocks with those weights."""
    M = w.shape[0]
    white = torch.zeros(M, 81, n_blocks, 6, dtype=w.dtype)
    J = torch.zeros(M, 9, 6, dtype=w.dtype)
    one, zero = np.ones(()), np.zeros(())
    weights = (float(step_psd(one, zero, scheme)), float(step_psd(zero, one, scheme)))

    def sink(k: int, U: torch.Tensor, h: torch.Tensor) -> None:
        J.add_(U)
        X = (U[:, :, None, :] * U[:, None, :, :] / h).reshape(M, 81, 1, 6)
        for j, c in enumerate(weights):
            if c:
                idx = block[:, k + j].view(M, 1, 1, 1).expand(M, 81, 1, 6)
                white.scatter_add_(2, idx, c * X)
    return covariance_basis(w, a, dt, sink), white, J


def horizon_set(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor, R: torch.Tensor,
                v: torch.Tensor, p: torch.Tensor, valid: torch.Tensor,
                horizon_s: float, seq: np.ndarray | None = None,
                t0_s: np.ndarray | None = None, gravity_mps2: float = GRAVITY_MPS2
                ) -> HorizonSet:
    """One horizon's windows: corrected inputs ``w``, ``a`` (M, N, 3), ``dt`` (M, N), GT
    ``R`` (M, N+1, 3, 3), ``v``, ``p`` (M, N+1, 3) from each window's start; ``seq``,
    ``t0_s`` where they come from; ``gravity_mps2`` the model's."""
    J = torch.zeros(w.shape[0], 9, 6, dtype=w.dtype)
    with torch.no_grad():
        basis = covariance_basis(w, a, dt, lambda k, U, h: J.add_(U))
        return HorizonSet(horizon_s, end_residuals(w, a, dt, R, v, p, gravity_mps2), basis,
                          valid.to(w.dtype), J, seq, t0_s)


def end_residuals(w: torch.Tensor, a: torch.Tensor, dt: torch.Tensor, R: torch.Tensor,
                  v: torch.Tensor, p: torch.Tensor, gravity_mps2: float = GRAVITY_MPS2
                  ) -> torch.Tensor:
    """(M, 9) [phi, v, p] residuals at the end of each window (inputs as :func:`horizon_set`)."""
    e_R, e_v, e_p, _ = window_residuals(w, a, dt, R, v, p, w.shape[1],
                                        gravity_mps2=gravity_mps2)
    return torch.cat([e_R[:, -1], e_v[:, -1], e_p[:, -1]], -1)


def gaussian_nll(C: torch.Tensor, e: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Masked mean over windows of ``1/2 (e^T C^-1 e + ln det C)``, ``C`` (M, d, d),
    ``e`` (M, d), ``valid`` (M,)."""
    L = torch.linalg.cholesky(C)
    z = torch.linalg.solve_triangular(L, e[..., None], upper=False)[..., 0]
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    per = 0.5 * (z.pow(2).sum(-1) + logdet)
    return (per * valid).sum() / valid.sum().clamp_min(1)


def multi_horizon_nll(sets: list[HorizonSet], log_theta: torch.Tensor,
                      rows: slice = slice(0, 9)) -> torch.Tensor:
    """Mean over horizons of the windows' Gaussian NLL at their end, of the block
    ``rows`` of [phi, v, p]: ``1/2 (e^T C^-1 e + ln det C)`` with the full block ``C``
    (the axes mix as the body turns, so the diagonal alone cannot tell them apart)."""
    theta = torch.exp(log_theta)
    total = 0.0
    for s in sets:
        total = total + gaussian_nll(s.covariance(theta)[:, rows, rows], s.e[:, rows], s.valid)
    return total / len(sets)


@dataclass
class BlockHorizonSet:
    """Windows of one horizon for the per-sample uncertainty net: end residuals ``e``
    (M, 9), ``white`` (M, 81, n_blocks, 6), ``basis`` (M, 9, 9, 27) and bias columns
    ``J`` (M, 9, 6) of :func:`block_basis`, ``valid`` (M,), where each block's densities
    come from: sequence ``seq`` (M,) and encoder anchor ``anchors`` (M, n_blocks), and
    the windows' starts ``t0_s`` (M,)."""

    horizon_s: float
    e: torch.Tensor
    white: torch.Tensor
    basis: torch.Tensor
    J: torch.Tensor
    valid: torch.Tensor
    seq: np.ndarray
    anchors: torch.Tensor
    t0_s: np.ndarray

    def __len__(self) -> int:
        return len(self.e)

    def covariance(self, idx: torch.Tensor, psd: torch.Tensor, theta: torch.Tensor
                   ) -> torch.Tensor:
        """(B, 9, 9) end covariances of windows ``idx`` (B,) for their blocks' densities
        ``psd`` (B, n_blocks, 6) and the constants ``theta`` (27,) (its WHITE entries are
        not used: the white noise is ``white``'s)."""
        W = self.white[idx].to(psd.dtype)
        theta = torch.cat([torch.zeros_like(theta[WHITE]), theta[WHITE.stop:]])
        return (torch.einsum("mcbj,mbj->mc", W, psd).view(len(idx), 9, 9)
                + self.basis[idx] @ theta)

    def constant(self) -> HorizonSet:
        """The same windows for constant densities (the tuned fit), sharing the basis."""
        return HorizonSet(self.horizon_s, self.e, self.basis, self.valid, self.J, self.seq,
                          self.t0_s)


def net_horizon_nll(sets: list[BlockHorizonSet], batches: list[torch.Tensor],
                    log_psd: list[torch.Tensor], log_theta: torch.Tensor) -> torch.Tensor:
    """The multi-horizon NLL of the per-sample densities: for each set its windows
    ``batches[i]`` with their blocks' ``log_psd[i]`` (B, n_blocks, 6), constants
    ``log_theta`` (27,) (walk, start-bias error, GT floor). Decoupled as stage 3 and
    :func:`fit_variances` are: the rotation block moves the gyro side, the
    velocity/position block only the accel side (the gyro side enters it detached)."""
    gyro = torch.zeros(N_THETA, dtype=torch.bool)
    gyro[GYRO_THETA] = True
    theta = torch.exp(log_theta)
    theta_vp = torch.where(gyro, theta.detach(), theta)
    total = 0.0
    for s, idx, lp in zip(sets, batches, log_psd):
        psd = torch.exp(lp)
        psd_vp = torch.cat([psd[..., :3].detach(), psd[..., 3:]], -1)
        e, valid = s.e[idx], s.valid[idx]
        C_R = s.covariance(idx, psd, theta)[:, :3, :3]
        C_vp = s.covariance(idx, psd_vp, theta_vp)[:, 3:, 3:]
        total = total + gaussian_nll(C_R, e[:, :3], valid) + gaussian_nll(C_vp, e[:, 3:], valid)
    return total / len(sets)


@dataclass(frozen=True)
class HorizonFit:
    """The fitted variances: ``white`` (6,) (rad/s)^2/Hz, (m/s^2)^2/Hz; ``walk`` (6,)
    (rad/s^2)^2/Hz, (m/s^3)^2/Hz; ``b0`` (6,) start-bias error variances (rad/s)^2,
    (m/s^2)^2; ``gt`` (9,) GT floor [phi, v, p]; ``nll`` the final loss (all channels)."""

    white: np.ndarray
    walk: np.ndarray
    b0: np.ndarray
    gt: np.ndarray
    nll: float


def fit_variances(sets: list[HorizonSet], theta0: np.ndarray, span: float = 25.0,
                  floor: np.ndarray | None = None) -> HorizonFit:
    """Minimize :func:`multi_horizon_nll` over the log-variances from ``theta0`` (27,),
    decoupled as stage 3 is: the gyro side on the rotation terms (which no accel-side
    variance enters), then the accel side on velocity/position with the gyro side held.
    L-BFGS-B (scipy) with each log-variance within ``span`` of its start, so that a
    variance the data cannot see (a GT floor far below the noise) stays finite;
    ``floor`` (27,): lower bounds on the variances where finite (NaN: none)."""
    from scipy.optimize import minimize

    log_theta = np.log(np.asarray(theta0, dtype=float))
    lo = log_theta - span
    if floor is not None:
        lo = np.where(np.isfinite(floor), np.log(np.where(np.isfinite(floor), floor, 1.0)), lo)
    log_theta = np.maximum(log_theta, lo)
    gyro = np.zeros(N_THETA, dtype=bool)
    gyro[GYRO_THETA] = True
    for side, rows in ((gyro, slice(0, 3)), (~gyro, slice(3, 9))):
        def f(x: np.ndarray, side=side, rows=rows) -> tuple[float, np.ndarray]:
            full = torch.as_tensor(log_theta.copy())
            xs = torch.as_tensor(x).requires_grad_(True)
            loss = multi_horizon_nll(sets, full.masked_scatter(torch.as_tensor(side), xs), rows)
            loss.backward()
            return float(loss.detach()), xs.grad.numpy()
        x0 = log_theta[side]
        res = minimize(f, x0, jac=True, method="L-BFGS-B",
                       bounds=list(zip(lo[side], x0 + span)),
                       options={"maxiter": 1000, "ftol": 1e-14, "gtol": 1e-9})
        log_theta[side] = res.x
    th = np.exp(log_theta)
    return HorizonFit(th[WHITE], th[WALK], th[B0], th[GT],
                      float(multi_horizon_nll(sets, torch.as_tensor(log_theta))))
