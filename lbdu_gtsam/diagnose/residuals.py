"""Preintegration residuals against ground truth over non-overlapping windows.

For a window from sample ``i`` to ``j = i + L`` the model's corrected inputs,
made step inputs by the model's ``integration`` (:mod:`lbdu_gtsam.integration`; the
midpoint rule by default: the zero-order hold lags by half a sample, which reads as a
time offset of the sensor), are preintegrated (:func:`lbdu_gtsam.preintegration.preintegrate`) and propagated from
the ground-truth state at ``i`` (:func:`~lbdu_gtsam.preintegration.predict`); the
residuals are the paper's::

    e_R = Log(R_j^T R^_j)      e_v = R_i^T (v^_j - v_j)      e_p = R_i^T (p^_j - p_j)

rad, m/s, m, in the body frame at the window start, where the propagated
covariance ``Sigma_j`` of ``[dphi, dv, dp]`` applies directly.

Because the residual is a differentiable function of the raw samples, the
first-order effect of any input perturbation ``u_k -> u_k + theta d_k`` on it is
``sum_k (d r / d u_k) d_k``: :func:`input_jacobian` returns ``d r / d u_k`` by
autograd, so every regressor sees the inputs through exactly the same
integration as the residual (no differentiated ground truth, no filter mismatch).

Ground-truth velocity: the sequence's own ``v_WB`` when it has one, otherwise a
central difference of interpolated positions over +-``VEL_HALF_SPAN_S``. Its
error enters ``e_v``/``e_p`` as noise, not as a regressor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from lbdu_gtsam import so3, torch_so3
from lbdu_gtsam.choices import Integration
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.integration import interval_inputs, interval_psd
from lbdu_gtsam.preintegration import predict, preintegrate
from lbdu_gtsam.types import GRAVITY_MPS2, ImuNoise, Sequence, seconds

VEL_HALF_SPAN_S = 0.025


@dataclass(frozen=True)
class GtAtImu:
    """Ground truth at every IMU stamp of a sequence; ``ok`` marks covered samples.

    ``R_WB`` (N,3,3), ``v_WB``/``p_WB`` (N,3) m/s, m; rows outside coverage are NaN.
    """

    R_WB: np.ndarray
    v_WB: np.ndarray
    p_WB: np.ndarray
    ok: np.ndarray


def gt_at_imu(seq: Sequence) -> GtAtImu:
    if seq.gt is None:
        raise DataError(seq.path, "diagnosis needs ground truth (poses) for the IMU span; "
                        "none was found (expected state_groundtruth_estimate0/ or mocap0/)")
    t = seq.imu.t_ns
    g = seq.gt.interpolate(t, strict=False)
    ok = np.all(np.isfinite(g.p_WB), axis=1)
    if g.v_WB is not None:
        v = g.v_WB
        ok &= np.all(np.isfinite(v), axis=1)
    else:
        h = np.int64(round(VEL_HALF_SPAN_S * 1e9))
        ahead, behind = seq.gt.interpolate(t + h, strict=False), seq.gt.interpolate(t - h, strict=False)
        v = (ahead.p_WB - behind.p_WB) / (2.0 * VEL_HALF_SPAN_S)
        ok &= np.all(np.isfinite(v), axis=1)
    R = np.full((len(t), 3, 3), np.nan)
    R[ok] = so3.quat_to_matrix(g.q_WB_wxyz[ok])
    return GtAtImu(R, v, g.p_WB, ok)


def window_steps(seq: Sequence, window_s: float) -> int:
    """Steps of a ``window_s`` window at the sequence's IMU rate (at least 2)."""
    return max(2, int(round(window_s * seq.imu.rate_hz)))


def window_starts(ok: np.ndarray, length: int, i_begin: int = 0, i_end: int | None = None
                  ) -> np.ndarray:
    """Start indices of back-to-back windows of ``length`` steps whose samples are all
    covered by ground truth, scanning ``[i_begin, i_end)``; a gap restarts the tiling."""
    i_end = len(ok) if i_end is None else min(i_end, len(ok))
    starts, i = [], i_begin
    bad = np.r_[~ok, True]
    while i + length < i_end:
        seg = bad[i:i + length + 1]
        if seg.any():
            i += int(np.argmax(seg)) + 1
            continue
        starts.append(i)
        i += length
    return np.asarray(starts, dtype=np.int64)


class InputModel(Protocol):
    """What the diagnosis needs of an IMU model, in torch: corrected inputs and noise.

    ``u`` (W,L+1,6) raw ``[gyro rad/s, accel m/s^2]`` at samples ``idx`` (W,L+1) of the
    bound sequence; ``corrected`` must be differentiable in ``u``. ``integration``: how
    the residuals integrate the corrected samples.
    """

    integration: Integration

    def corrected(self, u: torch.Tensor, idx: np.ndarray) -> torch.Tensor: ...

    def noise_psd(self, idx: np.ndarray) -> torch.Tensor: ...

    walk_psd: np.ndarray   # (6,) the bias-walk densities squared the model claims
    # (9,) [phi, v, p] variances of the ground truth's own error that training fitted
    # (the model directory's gt_noise_sigma), or None: at a window's start (carried by
    # the propagation) and at its end, as training's NLL has it.
    gt_var: np.ndarray | None


class RawInputs:
    """The classic model: inputs as measured (bias handled as a nuisance), datasheet noise."""

    def __init__(self, noise: ImuNoise, integration: Integration = Integration.MIDPOINT) -> None:
        self.integration = Integration.parse(integration, "integration")
        self._psd = torch.tensor([noise.gyro_noise ** 2] * 3 + [noise.accel_noise ** 2] * 3,
                                 dtype=torch.float64)
        self.walk_psd = noise.walk_psd()
        self.gt_var = None

    def corrected(self, u: torch.Tensor, idx: np.ndarray) -> torch.Tensor:
        return u

    def noise_psd(self, idx: np.ndarray) -> torch.Tensor:
        return self._psd.expand(*idx.shape, 6)


@dataclass
class WindowResiduals:
    """Residuals of W windows of one sequence.

    ``r`` (W,9) ``[e_R rad, e_v m/s, e_p m]``; ``cov`` (W,9,9) the model's propagated
    covariance (None if not computed); ``t0_s`` (W,) window starts, s since the first
    IMU sample; ``starts`` (W,) sample indices; ``length`` steps per window.
    """

    r: np.ndarray
    cov: np.ndarray | None
    t0_s: np.ndarray
    starts: np.ndarray
    length: int
    duration_s: float


def _inputs(seq: Sequence, starts: np.ndarray, length: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample indices (W,L+1) of a window's L steps and both ends, raw inputs, steps (W,L)."""
    idx = starts[:, None] + np.arange(length + 1)[None, :]
    u = np.concatenate([seq.imu.gyro_radps, seq.imu.accel_mps2], axis=1)[idx]
    t = seconds(seq.imu.t_ns, seq.t0_ns)
    dt = t[idx[:, 1:]] - t[idx[:, :-1]]
    return idx, u, dt


def residual_fn(seq: Sequence, gt: GtAtImu, starts: np.ndarray, length: int,
                model: InputModel, points: np.ndarray | None = None,
                gravity: float = GRAVITY_MPS2):
    """``(u0, f)``: the raw inputs (W,L+1,6) and ``f(u, bias=None, with_cov)`` giving the
    residuals (W,P,9) at the window steps ``points`` (default: the end only) and the
    propagated covariance there (W,P,9,9) as torch tensors; ``bias`` (W,1,6) is
    subtracted from the corrected inputs."""
    points = np.array([length]) if points is None else np.asarray(points)
    idx, u0, dt = _inputs(seq, starts, length)
    at = starts[:, None] + points[None, :]
    f64 = dict(dtype=torch.float64)
    R_i, v_i, p_i = (torch.tensor(x[starts], **f64) for x in (gt.R_WB, gt.v_WB, gt.p_WB))
    R_k, v_k, p_k = (torch.tensor(x[at], **f64) for x in (gt.R_WB, gt.v_WB, gt.p_WB))
    dt_t = torch.tensor(dt, **f64)
    scheme = model.integration
    psd = interval_psd(model.noise_psd(idx), scheme)
    pts = torch.as_tensor(points)
    gt_cov = None if model.gt_var is None else torch.diag(torch.as_tensor(model.gt_var, **f64))

    def f(u: torch.Tensor, bias: torch.Tensor | None = None, with_cov: bool = False):
        uc = model.corrected(u, idx)
        if bias is not None:
            uc = uc - bias
        w, a = interval_inputs(uc[..., :3], uc[..., 3:], dt_t, scheme)
        pre = preintegrate(w, a, dt_t, psd if with_cov else None, gt_cov if with_cov else None)
        R, v, p = predict(R_i, v_i, p_i, pre, gravity)
        R, v, p = R[:, pts], v[:, pts], p[:, pts]
        e_R = torch_so3.log(R_k.transpose(-1, -2) @ R)
        Rt = R_i.transpose(-1, -2)[:, None]
        e_v = (Rt @ (v - v_k)[..., None])[..., 0]
        e_p = (Rt @ (p - p_k)[..., None])[..., 0]
        r = torch.cat([e_R, e_v, e_p], -1)
        if not with_cov:
            return r, None
        return r, pre.cov[:, pts] + (0.0 if gt_cov is None else gt_cov)

    return torch.tensor(u0, **f64), f


def window_residuals(seq: Sequence, gt: GtAtImu, starts: np.ndarray, length: int,
                     model: InputModel, bias: np.ndarray | None = None,
                     with_cov: bool = True, gravity: float = GRAVITY_MPS2) -> WindowResiduals:
    """End-of-window residuals (and covariance); ``bias`` (W,6) per window."""
    u0, f = residual_fn(seq, gt, starts, length, model, gravity=gravity)
    b = None if bias is None else torch.tensor(bias, dtype=torch.float64)[:, None, :]
    with torch.no_grad():
        r, cov = f(u0, b, with_cov)
    t = seconds(seq.imu.t_ns, seq.t0_ns)
    return WindowResiduals(r[:, -1].numpy(), None if cov is None else cov[:, -1].numpy(),
                           t[starts], starts, length,
                           float(np.median(t[starts + length] - t[starts])))


def input_jacobian(seq: Sequence, gt: GtAtImu, starts: np.ndarray, length: int,
                   model: InputModel, points: np.ndarray, components: tuple[int, ...],
                   gravity: float = GRAVITY_MPS2) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (W,P,c) at ``points`` for the residual ``components`` (indices into
    ``[e_R, e_v, e_p]``) and ``J = d r / d u`` (W,P,c,L+1,6) with respect to the raw
    inputs. Windows are independent, so one backward pass per (point, component)
    gives every window's row at once."""
    u0, f = residual_fn(seq, gt, starts, length, model, points, gravity)
    u = u0.clone().requires_grad_(True)
    r, _ = f(u)
    r = r[..., list(components)]
    W, P, C = r.shape
    # One batched backward pass (vmap over the P*C cotangents) instead of P*C passes.
    eye = torch.eye(P * C, dtype=r.dtype).reshape(P * C, 1, P, C).expand(P * C, W, P, C)
    (g,) = torch.autograd.grad(r, u, grad_outputs=eye, is_grads_batched=True)
    J = g.reshape(P, C, W, length + 1, 6).permute(2, 0, 1, 3, 4).numpy()
    return r.detach().numpy(), J
