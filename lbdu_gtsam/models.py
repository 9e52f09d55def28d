"""Learned IMU models (torch): bias ODE, uncertainty network, linear calibration baseline.

Inputs are the raw IMU ``u = [w~ (rad/s), a~ (m/s^2)]`` at the samples and the
causal spline slopes ``u'`` (:func:`lbdu_gtsam.spline.knot_slopes`), stacked as
``s = [u, u']`` (..., 12). Every scale below is fixed in :class:`ModelConfig`
(``config.json`` of a model directory), so the estimators see the same network.

- :class:`BiasODE`: ``db/dt = f(b, S, S')`` with separate residual MLPs ``f_g``
  (reads ``b_g``) and ``f_a`` (reads ``b_a``), so ``df/db`` is block diagonal.
  Inputs are normalized (``b / bias_scale``, ``(s - in_mean) / in_std``); the
  output is ``rate_scale * MLP`` with ``rate_scale`` at physical bias rates
  (1e-5 rad/s^2, 1e-4 m/s^3), so that Adam steps of O(lr) on O(1) weights move
  the field by amounts a 100 s rollout can tolerate.
  The last layer starts at zero: the untrained model is a constant bias.
- :class:`UncertaintyNet`: for every sample ``k`` a causal window of the last
  ``noise_window`` raw samples (left-padded by repeating the first) goes through
  a Conv1d, two GRU layers and decoders ``D_g``, ``D_a``; output
  ``log psd_k`` (6,) of the continuous-time densities squared, as an offset from
  ``log(datasheet density^2)``; the decoders' last layers start at zero, so the
  untrained model is the fixed-noise model. With ``noise_stride`` s > 1 the net runs
  at every s-th sample of a sequence (k = 0, s, 2s, ...) and sample ``k`` takes the
  densities of its anchor ``k - k mod s``, which is still causal; training and the
  estimators' binding use the same anchors. A model trained by the multi-horizon
  stage 3 (``ModelConfig.walk_log_psd0`` set) also holds the constants that stage
  fits beside the per-sample densities: the bias-walk densities ``walk_psd()``
  (floored at ``walk_log_psd0``, the datasheet's; the estimators' bias diffusion)
  and the variance of the bias rollout's start error ``b0_var()`` (training only).
  Its white densities are floored: at the datasheet's by a hard bound (default), or,
  with ``ModelConfig.noise_log_floor`` set (``lbdu train --noise-floor tuned``), at
  the tuned constants additively, ``q = q_tuned + exp(net)``, the net the excess
  (a hard bound there trapped the net: started at the bound, every sample the NLL
  pulled below it lost its gradient, and TUM-VI's net ended at the floor everywhere).
  Without a floor the
  fit on EuRoC's train split put the accel y density at 2e-4 of the datasheet (the
  ground truth's velocity noise explaining the short windows), and the held-out
  diagnosis found it overconfident (accel chi2/dof 1190 at 0.2 s).
- :class:`LinearCalib`: ``w = A_g w~ + c_g``, ``a = A_a a~ + c_a`` (the paper's
  "Linear" baseline).

What the bias is subtracted from (``ModelConfig.ode_input``): 'raw' (the paper:
``w = w~ - b_g``) or 'linear' (``w = A_g w~ + c_g - b_g``, the default of
``lbdu train``): the Linear calibration takes the scale and misalignment, which an
additive, rate-limited bias field cannot represent (TUM-VI's open-loop gain is
mostly that), and the ODE models what is left. :meth:`ImuModel.ode_measurements`
is the one place that applies it; the estimators get it through
:func:`lbdu_gtsam.imu_model.bind`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from lbdu_gtsam.choices import Integration, OdeInput, RolloutScheme
from lbdu_gtsam.fixed_calibration import FixedCalibration
from lbdu_gtsam.preintegration import partial_sums


@dataclass
class ModelConfig:
    """Architecture and fixed scales; saved as ``config.json``."""

    dataset: str = "euroc"
    width: int = 64                      # hidden width of f_g, f_a (paper: 512)
    # Normalization of s = [w~, a~, w~', a~'] (12,): data statistics of the training set.
    in_mean: list[float] = field(default_factory=lambda: [0.0] * 12)
    in_std: list[float] = field(default_factory=lambda: [1.0] * 12)
    bias_scale: tuple[float, float] = (0.05, 0.2)     # rad/s, m/s^2
    # rad/s^2, m/s^3 per unit MLP output: physical bias rates. A 100 s rollout that
    # drifts by the b0 rule's error (~2e-3 rad/s on EuRoC) has 2e-5 rad/s^2; at 1e-3
    # one Adam step (lr 5e-3) on the output weights moved f by ~1e-4 rad/s^2.
    rate_scale: tuple[float, float] = (1e-5, 1e-4)
    noise_window: int = 16               # samples seen by the uncertainty encoder
    noise_hidden: int = 32
    # The encoder runs at samples k = 0, s, 2s, ... and its densities are held until the
    # next one (causal); 1: every sample (the paper, and every directory saved without it).
    noise_stride: int = 1
    # log of the datasheet densities squared, gyro x3 then accel x3; None: those of
    # ``dataset`` (euroc, tumvi), so the default untrained model is the fixed-noise one.
    noise_log_psd0: list[float] | None = None
    dtype: str = "float64"
    ode_input: OdeInput = OdeInput.RAW   # module doc; 'raw' reads old configs
    # The integration scheme it was trained with (lbdu_gtsam.integration); a config
    # from before the field was trained with the zero-order hold: from_json reads 'zoh'.
    integration: Integration = Integration.MIDPOINT
    # log of the datasheet bias-walk densities squared (gyro x3, accel x3): set, the
    # uncertainty net holds learned walk densities floored there (multi-horizon stage
    # 3); None (every directory saved before it): the estimators use the datasheet's.
    walk_log_psd0: list[float] | None = None
    # log of the floor of such a net's white densities (gyro x3, accel x3), added to the
    # net's (module doc); None (the default, and every directory saved before it): the
    # hard bound ``noise_log_psd0``, the datasheet's. ``lbdu train --noise-floor tuned``
    # sets it to the tuned constants before stage 3.
    noise_log_floor: list[float] | None = None

    def __post_init__(self) -> None:
        # config.json holds the word: it becomes the Enum here (a bad one: DataError).
        self.ode_input = OdeInput.parse(self.ode_input, "model config", "ode_input")
        self.integration = Integration.parse(self.integration, "model config", "integration")
        if isinstance(self.noise_stride, bool) or not isinstance(self.noise_stride, int) \
                or self.noise_stride < 1:
            from lbdu_gtsam.errors import DataError
            raise DataError("model config", f"expected an integer >= 1, got {self.noise_stride!r}",
                            field="noise_stride")
        if self.noise_log_psd0 is None:
            from lbdu_gtsam.types import EUROC_NOISE, TUMVI_NOISE

            sheets = {"euroc": EUROC_NOISE, "tumvi": TUMVI_NOISE}
            if self.dataset not in sheets:
                raise ValueError(f"no datasheet noise for dataset {self.dataset!r}; "
                                 "pass noise_log_psd0")
            n = sheets[self.dataset]
            self.noise_log_psd0 = [math.log(n.gyro_noise ** 2)] * 3 + [math.log(n.accel_noise ** 2)] * 3

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        d.setdefault("integration", Integration.ZOH)   # field comment
        d["bias_scale"] = tuple(d["bias_scale"])
        d["rate_scale"] = tuple(d["rate_scale"])
        return cls(**d)

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float32": torch.float32, "float64": torch.float64}[self.dtype]


def _f64(x) -> torch.Tensor:
    # Buffers start in float64 so the config's values survive .to(float64) unrounded.
    return torch.tensor(x, dtype=torch.float64)


class ResMLP(nn.Module):
    """``y = W_out tanh(x2) + b_out``, ``x_{j+1} = x_j + L2_j(tanh(L1_j(x_j)))``, ``x0 = L_in(z)``."""

    def __init__(self, n_in: int, width: int, n_out: int, blocks: int = 2) -> None:
        super().__init__()
        self.inp = nn.Linear(n_in, width)
        self.l1 = nn.ModuleList(nn.Linear(width, width) for _ in range(blocks))
        self.l2 = nn.ModuleList(nn.Linear(width, width) for _ in range(blocks))
        self.out = nn.Linear(width, n_out)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """In ``z``'s dtype (weights cast to it: training evaluates the net in float32)."""
        x = _linear(self.inp, z)
        for l1, l2 in zip(self.l1, self.l2):
            x = x + _linear(l2, torch.tanh(_linear(l1, x)))
        return _linear(self.out, torch.tanh(x))


def _linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    return nn.functional.linear(x, layer.weight.to(x.dtype), layer.bias.to(x.dtype))


class BiasHalf(enum.IntEnum):
    """The two decoupled halves of the bias ODE (``f_g`` reads only ``b_g``, ``f_a`` only
    ``b_a``), as their index into ``[b_g, b_a]``."""

    GYRO = 0
    ACCEL = 1


@dataclass(frozen=True)
class RolloutKernels:
    """How a rollout is computed; every choice gives the same Euler sequence up to
    round-off (``net_dtype`` float32: up to float32 round-off of the rates)."""

    scheme: RolloutScheme = RolloutScheme.PICARD
    net_dtype: str | None = None   # 'float32'/'float64' for the MLP; None: the inputs'
    grad_iters: int = 2            # Picard iterations that carry the gradient
    max_iters: int = 60            # then fall back to the sequential loop
    tol_ulps: float = 64.0         # converged: max change <= tol_ulps eps(net) bias_scale

    @property
    def torch_net_dtype(self) -> torch.dtype | None:
        return None if self.net_dtype is None else getattr(torch, self.net_dtype)


class BiasODE(nn.Module):
    """``f(b, s)`` (..., 6) for biases ``b`` (..., 6) and inputs ``s`` (..., 12)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.f_g = ResMLP(15, cfg.width, 3)
        self.f_a = ResMLP(15, cfg.width, 3)
        self.register_buffer("in_mean", _f64(cfg.in_mean))
        self.register_buffer("in_std", _f64(cfg.in_std))
        self.register_buffer("bias_scale", _f64(cfg.bias_scale))
        self.register_buffer("rate_scale", _f64(cfg.rate_scale))

    def normalize(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.in_mean) / self.in_std

    def half_rate(self, half: BiasHalf, b_half: torch.Tensor, zs: torch.Tensor,
                  net_dtype: torch.dtype | None = None) -> torch.Tensor:
        """``f_g`` or ``f_a`` (..., 3) at that half's bias (..., 3), normalized inputs
        ``zs``; the MLP evaluated in ``net_dtype`` (default: the inputs'), the rate
        returned in the inputs' dtype."""
        mlp = self.f_g if half is BiasHalf.GYRO else self.f_a
        z = torch.cat([b_half / self.bias_scale[half], zs], -1)
        return self.rate_scale[half] * mlp(z.to(net_dtype or z.dtype)).to(z.dtype)

    def forward(self, b: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        zs = self.normalize(s)
        return torch.cat([self.half_rate(BiasHalf.GYRO, b[..., :3], zs),
                          self.half_rate(BiasHalf.ACCEL, b[..., 3:], zs)], -1)

    def rollout(self, b0: torch.Tensor, s: torch.Tensor, dt: torch.Tensor,
                kernels: RolloutKernels = RolloutKernels()) -> tuple[torch.Tensor, torch.Tensor]:
        """Explicit Euler ``b_{k+1} = b_k + f(b_k, s_k) dt_k`` over ``s`` (B, L, 12),
        ``dt`` (B, L) s from ``b0`` (B, 6).

        Returns biases at the L input samples (B, L, 6) (``b_0 = b0``) and the rates
        ``f_k`` (B, L, 6) used for the curvature regularizer. Both halves by
        :meth:`rollout_half`.
        """
        zs = self.normalize(s)
        halves = [self.rollout_half(h, b0[..., 3 * h:3 * h + 3], zs, dt, kernels) for h in BiasHalf]
        return torch.cat([b for b, _ in halves], -1), torch.cat([f for _, f in halves], -1)

    def rollout_half(self, half: BiasHalf, b0: torch.Tensor, zs: torch.Tensor, dt: torch.Tensor,
                     kernels: RolloutKernels = RolloutKernels()
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Euler rollout of one half from ``b0`` (B, 3) over normalized inputs ``zs``
        (B, L, 12): biases and rates (B, L, 3).

        Computed by Picard iteration on the whole sequence at once,
        ``b <- b0 + sum_{j<k} f(b_j, s_j) dt_j``, whose fixed point *is* the Euler
        sequence (the map is triangular, so iteration ``i`` makes ``b_0..b_i`` exact).
        Bias rates are tiny against the bias scale (``|df/db| T`` ~ 1e-2 over 5 s), so
        it converges to round-off in a few iterations, each one batched network call
        instead of L sequential ones (``lbdu bench train`` measures the gain). The
        search runs without gradient; the last ``grad_iters`` iterations carry it,
        which differs from backpropagating through the Euler loop by about
        ``(|df/db| T)^grad_iters`` relative. Not converged after ``max_iters``: the
        sample-by-sample loop (:meth:`rollout_sequential`), which is also the
        ``RolloutScheme.SEQUENTIAL`` reference. The sums stay in the inputs' dtype
        whatever ``kernels.net_dtype`` (float32 would lose the small increments).
        """
        k, net = kernels, kernels.torch_net_dtype
        if k.scheme is RolloutScheme.SEQUENTIAL:
            return self.rollout_sequential(half, b0, zs, dt, net)
        tol = k.tol_ulps * torch.finfo(net or zs.dtype).eps * float(self.bias_scale[half])
        b0 = b0[..., None, :]
        h = dt[..., None]
        with torch.no_grad():
            b = b0.expand(*zs.shape[:-1], 3)
            for _ in range(k.max_iters):
                b_next = b0 + partial_sums(self.half_rate(half, b, zs, net) * h)[..., :-1, :]
                done = bool((b_next - b).abs().max() <= tol)
                b = b_next
                if done:
                    break
            else:
                return self.rollout_sequential(half, b0[..., 0, :], zs, dt, net)
        f = self.half_rate(half, b, zs, net)
        for _ in range(k.grad_iters):
            b = b0 + partial_sums(f * h)[..., :-1, :]
            f = self.half_rate(half, b, zs, net)
        return b, f

    def rollout_sequential(self, half: BiasHalf, b0: torch.Tensor, zs: torch.Tensor,
                           dt: torch.Tensor, net_dtype: torch.dtype | None = None
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`rollout_half` sample by sample: the reference, and the fallback."""
        b = b0
        bs, fs = [], []
        for k in range(zs.shape[-2]):
            f = self.half_rate(half, b, zs[..., k, :], net_dtype)
            bs.append(b)
            fs.append(f)
            b = b + f * dt[..., k, None]
        return torch.stack(bs, -2), torch.stack(fs, -2)


class UncertaintyNet(nn.Module):
    """Per-sample ``log psd`` (..., N, 6) from raw IMU ``u`` (..., N, 6) (see module doc)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        h = cfg.noise_hidden
        self.window = cfg.noise_window
        self.stride = cfg.noise_stride
        self.conv = nn.Conv1d(6, h, kernel_size=3)
        self.gru = nn.GRU(h, h, num_layers=2, batch_first=True)
        self.d_g = nn.Sequential(nn.Linear(h, h), nn.Tanh(), nn.Linear(h, 3))
        self.d_a = nn.Sequential(nn.Linear(h, h), nn.Tanh(), nn.Linear(h, 3))
        for dec in (self.d_g, self.d_a):
            nn.init.zeros_(dec[2].weight)
            nn.init.zeros_(dec[2].bias)
        # The decoders predict the offset from the datasheet log-density.
        self.register_buffer("log_psd0", _f64(cfg.noise_log_psd0))
        # from the config (not the weights), so directories saved before it still load
        self.register_buffer("log_floor", _f64(cfg.noise_log_floor or cfg.noise_log_psd0),
                             persistent=False)
        self.excess_floor = cfg.noise_log_floor is not None
        if cfg.walk_log_psd0 is not None:
            self.register_buffer("log_walk_floor", _f64(cfg.walk_log_psd0))
            self.log_walk = nn.Parameter(_f64(cfg.walk_log_psd0))
            self.log_b0_var = nn.Parameter(torch.zeros(6, dtype=torch.float64))
        self.register_buffer("u_mean", _f64(cfg.in_mean[:6]))
        self.register_buffer("u_std", _f64(cfg.in_std[:6]))

    def encode(self, windows: torch.Tensor, net_dtype: torch.dtype | None = None) -> torch.Tensor:
        """``windows`` (M, W, 6) raw samples, oldest first -> ``log psd`` (M, 6), the
        network evaluated in ``net_dtype`` (default: the windows'; training uses float32
        on float64 weights, which get float64 gradients)."""
        dt = net_dtype or windows.dtype
        z = ((windows - self.u_mean) / self.u_std).to(dt)
        conv = nn.functional.conv1d(z.transpose(1, 2), self.conv.weight.to(dt), self.conv.bias.to(dt))
        x = nn.functional.gelu(conv).transpose(1, 2)
        _, h = _call_in(self.gru, dt, x)
        h = h[-1]
        out = torch.cat([_call_in(self.d_g, dt, h), _call_in(self.d_a, dt, h)], -1)
        log_psd = out.to(windows.dtype) + self.log_psd0
        # The multi-horizon model's densities are floored (module doc): at the datasheet
        # by a hard bound; at the tuned constants additively (the net is the excess).
        if not self.has_walk:
            return log_psd
        if self.excess_floor:
            return torch.logaddexp(log_psd, self.log_floor)
        return torch.maximum(log_psd, self.log_floor)

    @property
    def has_walk(self) -> bool:
        return hasattr(self, "log_walk")

    def floor_at(self, log_floor: torch.Tensor) -> None:
        """Floor the white densities additively at ``exp(log_floor)`` (6,) (module doc)."""
        self.log_floor.copy_(log_floor)
        self.excess_floor = True

    def walk_psd(self) -> torch.Tensor:
        """(6,) bias-walk densities squared, (rad/s^2)^2/Hz then (m/s^3)^2/Hz, at or above
        the datasheet's (module doc)."""
        return torch.exp(torch.maximum(self.log_walk, self.log_walk_floor))

    def b0_var(self) -> torch.Tensor:
        """(6,) variance of the bias rollout's start error, (rad/s)^2 then (m/s^2)^2."""
        return torch.exp(self.log_b0_var)

    def windows(self, u: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Causal windows ending at samples ``k`` (any shape) of one sequence ``u`` (N, 6);
        indices before 0 repeat the first sample (left padding only)."""
        idx = (k[..., None] - self.window + 1
               + torch.arange(self.window, device=u.device)).clamp_min(0)
        return u[idx]

    def anchors(self, k: torch.Tensor) -> torch.Tensor:
        """The sample whose window gives sample ``k``'s densities: ``k - k mod stride``."""
        return k - k % self.stride

    def forward(self, u: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
        """``log psd`` (N, 6) at every sample of one sequence ``u`` (N, 6)."""
        k = torch.arange(0, u.shape[0], self.stride, device=u.device)
        out = torch.cat([self.encode(self.windows(u, kk)) for kk in k.split(chunk)], 0)
        return out.repeat_interleave(self.stride, 0)[:u.shape[0]]


def _call_in(module: nn.Module, dtype: torch.dtype, *args: torch.Tensor):
    """``module(*args)`` with its parameters cast to ``dtype`` (differentiably)."""
    params = {k: v.to(dtype) for k, v in module.named_parameters()}
    return torch.func.functional_call(module, params, args)


class LinearCalib(nn.Module):
    """``[w, a] = [A_g w~ + c_g, A_a a~ + c_a]`` for raw ``u`` (..., 6); starts at identity."""

    def __init__(self) -> None:
        super().__init__()
        self.A_g = nn.Parameter(torch.eye(3))
        self.c_g = nn.Parameter(torch.zeros(3))
        self.A_a = nn.Parameter(torch.eye(3))
        self.c_a = nn.Parameter(torch.zeros(3))

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        w = u[..., :3] @ self.A_g.T + self.c_g
        a = u[..., 3:] @ self.A_a.T + self.c_a
        return torch.cat([w, a], -1)


class ImuModel(nn.Module):
    """Everything one model directory holds."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.bias = BiasODE(cfg)
        self.noise = UncertaintyNet(cfg)
        self.linear = LinearCalib()
        # Folded effects, applied to the raw samples before all of the above
        # (lbdu_gtsam.fixed_calibration; a model directory's meta.calibration).
        self.calibration = FixedCalibration()
        self.to(cfg.torch_dtype)

    def ode_measurements(self, u: torch.Tensor) -> torch.Tensor:
        """The measurements (..., 6) the bias is subtracted from, for raw ``u`` (..., 6)."""
        return self.linear(u) if self.cfg.ode_input == "linear" else u


def bias_jacobian(ode: BiasODE, b: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``df/db`` (6, 6) at one state ``b`` (6,), input ``s`` (12,), by autodiff."""
    return torch.func.jacrev(lambda bb: ode(bb, s))(b)
