"""What an estimator needs from an IMU model, in numpy: bias dynamics and noise.

One :class:`BoundImuModel` is made per sequence (``ImuModel.bind``); it holds the
per-sample inputs so the estimators' inner loops do no model bookkeeping.

- Bias: ``b`` = [b_g (rad/s), b_a (m/s^2)] (6,). ``step(k, b)`` is the explicit
  Euler step of ``db/dt = f(b, S(t_k), S'(t_k))`` from sample k to k+1 and returns
  ``F_bb = df/db`` at ``(b, t_k)`` for the filter's covariance. The random walk is
  ``f = 0``.
- Noise: ``noise_psd`` (N,6), per-sample continuous-time densities squared,
  gyro (rad/s)^2/Hz then accel (m/s^2)^2/Hz. Discrete covariance is ``psd / dt``.
- ``bias_walk_psd`` (6,): the bias diffusion, (rad/s^2)^2/Hz and (m/s^3)^2/Hz: the
  datasheet's, or the tuned constants' with ``noise='tuned'``.
- ``integration``: how the estimators turn the corrected samples into step inputs
  (:mod:`lbdu_gtsam.integration`); a model directory's own scheme unless overridden
  (:func:`lbdu_gtsam.model_dir.resolve_integration`).

The learned implementations (neural ODE, uncertainty network of
``lbdu_gtsam.models``) plug in through :class:`LearnedBiasDynamics` and
:func:`learned_noise_psd`; :func:`bind` picks the modes from a model directory.
The bias ODE's per-sample step runs in numpy on weights extracted once (a torch
call per sample costs ~50-100 us; this path is a few us at width 64), with the
input-dependent part of the first layer precomputed for the whole sequence.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from lbdu_gtsam.choices import Integration
from lbdu_gtsam.spline import knot_slopes
from lbdu_gtsam.types import GRAVITY_MPS2, ImuNoise, ImuSamples, seconds

if TYPE_CHECKING:
    from lbdu_gtsam.models import ImuModel


class BiasDynamics(Protocol):
    """A bias vector field bound to one sequence's samples."""

    def step(self, k: int, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(b_{k+1}, df/db at (b, t_k))`` for one Euler step of ``dt`` s."""
        ...


class NoiseDensities(Protocol):
    def psd(self) -> np.ndarray:
        """(N,6) continuous-time noise densities squared, per sample."""
        ...


class RandomWalkBias:
    """``f = 0``: the bias mean stays constant between updates."""

    def step(self, k: int, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return b, np.zeros((6, 6))


def fixed_noise_psd(noise: ImuNoise, n: int) -> np.ndarray:
    """Datasheet densities repeated for ``n`` samples, (n,6)."""
    row = np.r_[np.full(3, noise.gyro_noise ** 2), np.full(3, noise.accel_noise ** 2)]
    return np.tile(row, (n, 1))


@dataclass
class BoundImuModel:
    """An IMU model bound to one sequence. ``dt_s[k] = t_{k+1} - t_k`` (N-1,) s,
    computed once at construction (``step`` runs per sample). ``gravity_mps2``: the
    gravity magnitude to integrate with (a folded ``gravity_magnitude``, else 9.81)."""

    imu: ImuSamples
    bias: BiasDynamics
    noise_psd: np.ndarray
    bias_walk_psd: np.ndarray
    integration: Integration = Integration.MIDPOINT
    gravity_mps2: float = GRAVITY_MPS2
    dt_s: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.integration = Integration.parse(self.integration, "integration")
        self.dt_s = np.diff(seconds(self.imu.t_ns, int(self.imu.t_ns[0])))

    def step(self, k: int, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.bias.step(k, b, float(self.dt_s[k]))

    def rollout(self, k0: int, k1: int, b0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bias at samples k0..k1 (k1-k0+1, 6) from ``b0`` at k0, and the
        sensitivity ``Phi = d b_{k1} / d b_{k0}`` (6,6) of the Euler recursion."""
        b = np.asarray(b0, dtype=float)
        traj = [b]
        Phi = np.eye(6)
        for k in range(k0, k1):
            dt = float(self.dt_s[k])
            b, F = self.bias.step(k, b, dt)
            Phi = (np.eye(6) + F * dt) @ Phi
            traj.append(b)
        return np.asarray(traj), Phi


def bias_walk_psd(noise: ImuNoise) -> np.ndarray:
    """(6,) datasheet bias diffusion densities squared."""
    return np.r_[np.full(3, noise.gyro_walk ** 2), np.full(3, noise.accel_walk ** 2)]


def bind_raw(imu: ImuSamples, noise: ImuNoise,
             integration: Integration = Integration.MIDPOINT) -> BoundImuModel:
    """The classic model: random-walk bias, datasheet noise."""
    return BoundImuModel(imu, RandomWalkBias(), fixed_noise_psd(noise, len(imu)),
                         bias_walk_psd(noise), integration)


def imu_inputs(imu: ImuSamples) -> np.ndarray:
    """``s = [u, u']`` (N, 12): raw samples and their causal spline knot slopes."""
    u = np.c_[imu.gyro_radps, imu.accel_mps2]
    return np.c_[u, knot_slopes(seconds(imu.t_ns, int(imu.t_ns[0])), u)]


class _ResMLPPairNumpy:
    """Numpy twin of the bias ODE's two :class:`lbdu_gtsam.models.ResMLP` (gyro, accel
    half), stacked on a leading axis of 2 so that one step is one chain of batched
    products, with the input-dependent first-layer term ``W_in[:, 3:] z_s + b_in``
    precomputed per sample."""

    def __init__(self, mlps, zs: np.ndarray, b_scale: np.ndarray,
                 rate_scale: np.ndarray) -> None:
        def weights(layers) -> np.ndarray:   # (2, n_out, n_in)
            return np.stack([layer.weight.detach().cpu().double().numpy() for layer in layers])

        def biases(layers) -> np.ndarray:    # (2, n_out, 1): column vectors
            return np.stack([layer.bias.detach().cpu().double().numpy()
                             for layer in layers])[..., None]
        inp = [mlp.inp for mlp in mlps]
        W_in = weights(inp)
        self.W_b = W_in[:, :, :3] / b_scale[:, None, None]
        self.pre0 = np.stack([zs @ W[:, 3:].T + b[:, 0] for W, b in zip(W_in, biases(inp))],
                             axis=1)[..., None]                        # (N, 2, width, 1)
        self.blocks = [(weights(l1), biases(l1), weights(l2), biases(l2))
                       for l1, l2 in zip(zip(*(mlp.l1 for mlp in mlps)),
                                         zip(*(mlp.l2 for mlp in mlps)))]
        out = [mlp.out for mlp in mlps]
        self.W_out = weights(out) * rate_scale[:, None, None]
        self.b_out = biases(out)[..., 0] * rate_scale[:, None]

    def __call__(self, k: int, b: np.ndarray, jac: bool = True
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """``f`` (2,3) and, with ``jac``, ``df/db`` per half (2,3,3) at ``b`` (6,)."""
        x = self.W_b @ b.reshape(2, 3, 1) + self.pre0[k]
        dx = self.W_b if jac else None
        for W1, b1, W2, b2 in self.blocks:
            t = np.tanh(W1 @ x + b1)
            x = x + W2 @ t + b2
            if jac:
                dx = dx + W2 @ ((1.0 - t * t) * (W1 @ dx))
        t = np.tanh(x)
        f = (self.W_out @ t)[..., 0] + self.b_out
        return f, (self.W_out @ ((1.0 - t * t) * dx) if jac else None)


class LearnedBiasDynamics:
    """The learned bias ODE bound to one sequence (numpy, per-sample Euler step)."""

    def __init__(self, model: "ImuModel", imu: ImuSamples) -> None:
        ode = model.bias
        s = imu_inputs(imu)
        zs = (s - ode.in_mean.double().numpy()) / ode.in_std.double().numpy()
        self._f = _ResMLPPairNumpy((ode.f_g, ode.f_a), zs, ode.bias_scale.double().numpy(),
                                   ode.rate_scale.double().numpy())
        self._dt = np.diff(seconds(imu.t_ns, int(imu.t_ns[0])))

    def rate(self, k: int, b: np.ndarray, jac: bool = True
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """``f(b, t_k)`` (6,) and, with ``jac``, ``df/db`` (6,6) (block diagonal)."""
        f, J = self._f(k, b, jac)
        F = None
        if jac:
            F = np.zeros((6, 6))
            F[:3, :3], F[3:, 3:] = J
        return f.reshape(6), F

    def step(self, k: int, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        f, F = self.rate(k, b)
        return b + f * dt, F

    def trajectory(self, b0: np.ndarray, k0: int = 0, k1: int | None = None,
                   progress: str | None = None) -> np.ndarray:
        """Biases (k1-k0+1, 6) at samples k0..k1 by Euler from ``b0`` (no Jacobians).
        ``progress``: name of a progress bar for a long roll (on a terminal only)."""
        from lbdu_gtsam.progress import progress as bar

        k1 = len(self._f.pre0) - 1 if k1 is None else k1
        out = np.empty((k1 - k0 + 1, 6))
        b = np.asarray(b0, dtype=float)
        out[0] = b
        for j, k in enumerate(bar(range(k0, k1), progress or "", disable=progress is None), 1):
            f, _ = self.rate(k, b, jac=False)
            b = b + f * self._dt[k]
            out[j] = b
        return out


def calibrated_imu(model: "ImuModel", imu: ImuSamples) -> ImuSamples:
    """Raw ``imu`` with the model's fixed calibration removed
    (:mod:`lbdu_gtsam.fixed_calibration`): what its Linear, bias ODE and noise net read.
    The one place the folded effects are applied; a model without any returns ``imu``."""
    return model.calibration.apply(imu) if model.calibration.effects else imu


def ode_measurements(model: "ImuModel", imu: ImuSamples) -> ImuSamples:
    """``imu`` as the learned bias sees it (:meth:`~lbdu_gtsam.models.ImuModel.ode_measurements`):
    Linear-calibrated when the model was trained so, else ``imu`` itself."""
    if model.cfg.ode_input == "raw":
        return imu
    import torch

    u = torch.as_tensor(np.c_[imu.gyro_radps, imu.accel_mps2], dtype=model.cfg.torch_dtype)
    with torch.no_grad():
        c = model.ode_measurements(u).double().numpy()
    return ImuSamples(imu.t_ns, c[:, :3], c[:, 3:])


def learned_noise_psd(model: "ImuModel", imu: ImuSamples) -> np.ndarray:
    """(N, 6) per-sample densities squared from the uncertainty net, run once (at every
    ``noise_stride``-th sample, held in between, as training evaluates it)."""
    import torch

    dtype = model.cfg.torch_dtype
    u = torch.as_tensor(np.c_[imu.gyro_radps, imu.accel_mps2], dtype=dtype)
    with torch.no_grad():
        return np.exp(model.noise(u).double().numpy())


def learned_walk_psd(model: "ImuModel") -> np.ndarray | None:
    """(6,) the bias-walk densities squared that the multi-horizon stage 3 learned, or
    None for a model without them (trained before it, or by the paper's stage 3)."""
    import torch

    if not model.noise.has_walk:
        return None
    with torch.no_grad():
        return model.noise.walk_psd().double().numpy()


def bind(imu: ImuSamples, model: "str | Path | ImuModel | None", *, bias: str = "raw",
         noise: str = "fixed", noise_params: ImuNoise,
         integration: Integration | None = None) -> BoundImuModel:
    """Bind a model to one sequence.

    ``bias``: 'raw' (random walk, f = 0) or 'learned' (the ODE); ``noise``: 'fixed'
    (datasheet ``noise_params``), 'learned' (the uncertainty net), 'tuned' (the
    model directory's fitted constants, :mod:`lbdu_gtsam.tuned_noise`) or
    'learned-floored' (the net's white densities floored at the tuned ones). ``model`` is a
    model directory (``lbdu train``) or a loaded :class:`~lbdu_gtsam.models.ImuModel`
    (for 'tuned' one with a ``tuned_noise`` attribute); it may be None only for 'raw' +
    'fixed'. The bias diffusion is the datasheet value except with 'tuned', whose walk
    densities it is, and with 'learned' for a model that learned its walk
    (:func:`learned_walk_psd`). With the learned bias, the bound ``imu`` is :func:`ode_measurements`
    (the ODE still reads the raw samples' spline). ``integration``: the estimators'
    scheme; None: the model's (midpoint without a model), and one that contradicts the
    model's warns (:func:`~lbdu_gtsam.model_dir.resolve_integration`). Whenever the
    model is used, the raw ``imu`` first goes through its fixed calibration
    (:func:`calibrated_imu`) and the bound gravity is the calibration's.
    """
    from lbdu_gtsam.choices import BiasMode, NoiseMode
    from lbdu_gtsam.model_dir import resolve_integration

    bias, noise = BiasMode.parse(bias, "bias"), NoiseMode.parse(noise, "noise")
    integration = resolve_integration(integration, model)
    if bias == "raw" and noise == "fixed":
        return bind_raw(imu, noise_params, integration)
    if model is None:
        raise ValueError(f"bias={bias!r}, noise={noise!r} needs a model directory")
    tuned = _tuned_noise(model) if noise in ("tuned", "learned-floored") else None
    if isinstance(model, (str, Path)):
        from lbdu_gtsam.model_dir import load_model
        model = load_model(model)
    imu = calibrated_imu(model, imu)
    dyn = LearnedBiasDynamics(model, imu) if bias == "learned" else RandomWalkBias()
    psd, walk = _densities(model, imu, noise, noise_params, tuned)
    meas = ode_measurements(model, imu) if bias == "learned" else imu
    return BoundImuModel(meas, dyn, psd, walk, integration, model.calibration.gravity_mps2)


def _densities(model: ImuModel, imu: ImuSamples, noise: str, noise_params: ImuNoise,
               tuned) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) white densities and (6,) walk densities of ``noise`` (:func:`bind`):
    the tuned constants, the net's (with its walk when it learned one; 'learned-floored':
    its white densities at or above the tuned ones) or the datasheet's."""
    if noise == "tuned":
        return np.tile(tuned.white_psd, (len(imu), 1)), tuned.walk_psd
    if noise in ("learned", "learned-floored"):
        walk = learned_walk_psd(model)
        psd = learned_noise_psd(model, imu)
        if noise == "learned-floored":
            psd = np.maximum(psd, tuned.white_psd)
        return psd, bias_walk_psd(noise_params) if walk is None else walk
    return fixed_noise_psd(noise_params, len(imu)), bias_walk_psd(noise_params)


def _tuned_noise(model: "str | Path | ImuModel"):
    """The :class:`~lbdu_gtsam.tuned_noise.TunedNoise` of a model directory or model."""
    from lbdu_gtsam.tuned_noise import read_tuned_noise

    if isinstance(model, (str, Path)):
        return read_tuned_noise(model)
    tuned = getattr(model, "tuned_noise", None)
    if tuned is None:
        raise ValueError("noise='tuned' needs a model with tuned noise (lbdu train --stages tuned)")
    return tuned
