"""Three-stage training (gyro ODE, accel ODE, uncertainty) with exact resume.

Truncated backprop: each sequence is cut into chunks. At the start of every epoch
the current ODE is rolled along each whole sequence from its b0 (numpy path of
the estimators, no gradient); a chunk starts from that rolled bias, is rolled
again in torch *with* gradient, and is cut into N-sample windows, each starting
from the GT state. So training sees the bias an estimator gets by rolling the
ODE sample by sample, and the gradient spans one chunk.

Stage-1 horizon (a deviation from the paper's N = 16 for the CPU preset): a gyro
bias error ``d`` shows in a window as ``e_R ~ d t``, so in 80 ms a 1e-3 rad/s
error is 8e-5 rad, below the ground truth's orientation noise, and a drifting
rate (1e-4 rad/s^2) costs nothing there although it ruins a 100 s rollout. The
cpu-quick preset supervises rotation over ``gyro_window`` = 5 s windows instead
(one window per chunk), where the same errors are 50x larger than in 80 ms and
a drift of the rate is seen as ``1/2 f t^2``. The epoch-level re-roll closes the
loop over whole sequences: a field that drifts moves later chunks' start bias
away, and their loss then pushes it back.

The Linear baseline is not trained by Adam (its steps on ``A`` were driven by
the ground truth's noise): at the start of each of stages 1-2 it is fitted by
Gauss-Newton least squares (:func:`fit_linear`) on that stage's windows and
residuals, which depends on the data only, jointly with one bias offset per
``Preset.linear_segment_s`` = 20 s segment (the diagnosis's nuisance), so the bias
change over a sequence is not fitted as scale or misalignment; with
``ode_input='linear'`` the stage's ODE is then trained on the calibrated measurements.

Stage 3 fits the uncertainty net with the decoupled NLL and a learned
ground-truth noise floor (deviations from the paper, :mod:`lbdu_gtsam.training.losses`).
The floor is a training-only parameter: it lives in the checkpoint and in the
model directory's ``meta.gt_noise_sigma``, never in the IMU model the estimators
bind. The bias is frozen in stage 3, so its rollout is computed once there, and
so are the window residuals and the linear maps from the densities to the NLL's
variances (:mod:`~lbdu_gtsam.training.noise_maps`); each step then runs the
uncertainty net at the anchors of ``noise_stride`` and one small product.

That is the paper's stage 3 (``Preset.noise_horizons_s = ()``, the ``paper`` preset): it
scores 0.2 s windows, where a bias error and its drift are invisible, so its densities
were overconfident at the seconds a smoother weighs at once. The CPU presets fit the
multi-horizon NLL instead (:mod:`~lbdu_gtsam.training.horizons`, windows of 0.2-5 s
scored at their end under a 15-state covariance with the bias error;
:func:`_train_noise_horizons`): the tuned constants are fitted first
(:func:`fit_tuned`, kept as the model's ``--noise tuned``) and the net starts from
them, its densities per block of ``noise_stride`` samples entering the covariance
through fixed linear maps (:func:`~lbdu_gtsam.training.horizons.block_basis`), beside
a learned start-bias error, the GT floor and the walk. The walk is hardly
identifiable within 5 s windows that start from the rollout's bias; with
``Preset.walk_fit`` 'segments' it is fitted after the epochs from segment-to-segment
bias steps instead (:mod:`~lbdu_gtsam.training.segment_walk`; not the default: it
cost accuracy). White and walk densities are floored at the datasheet's
(:mod:`lbdu_gtsam.models`).

Integration (:mod:`lbdu_gtsam.integration`, the model's ``cfg.integration``): a chunk
holds ``L + 1`` samples (both ends of its ``L`` steps) so that the midpoint rule has
the sample after each step; the bias is rolled over all of them and the corrected
samples become the steps' inputs in :func:`step_inputs`. Under the zero-order hold
the extra sample is read and dropped.

Early stopping (``train(val_fraction=...)``): the chunks that start in the last
``val_fraction`` of each training sequence are held out of the Adam steps of stages
1-2; after every epoch the stage's loss on them is scored from the
re-rolled bias, and the stage ends with the weights of its best epoch (``meta.early_stop``).
The tail is where a rollout from the sequence's start has run longest, so it scores
the drift a whole-sequence open loop accumulates. The Linear fit, a closed-form
calibration fixed through the stage, still uses every window: on TUM-VI, whose
open-loop error is mostly the gyro offset ``c_g``, leaving the tail out of it moved the
test rooms' Linear AOE from 0.78-1.06 to 1.29-2.36 deg. Off by default.

Resume is exact: shuffles come from a generator seeded by (seed, stage, epoch),
and the checkpoint after every epoch holds the model, the optimizer state and
the stage/epoch counters.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from lbdu_gtsam.imu_model import ode_measurements
from lbdu_gtsam.model_dir import save_model
from lbdu_gtsam.choices import Integration, NoiseFloor, RolloutScheme, WalkFit
from lbdu_gtsam.integration import interval_inputs, interval_psd
from lbdu_gtsam.models import BiasHalf, ImuModel, ModelConfig, RolloutKernels
from lbdu_gtsam.types import ImuNoise, seconds
from lbdu_gtsam.training import horizons, losses, noise_maps, segment_walk
from lbdu_gtsam.training.noise_maps import NoiseMaps
from lbdu_gtsam.training.data import TrainSeq, initial_bias, input_stats

STAGES = ("gyro", "accel", "noise")
TUNED = "tuned"   # a closed fit after the gradient stages (:func:`fit_tuned`), no epochs
NOISE_WALK = "noise_walk"  # the multi-horizon stage 3's segment-step walk fit (meta record)
CHECKPOINT = "checkpoint.pt"
BEST = "best"              # checkpoint: the running stage's best held-out epoch and weights
EARLY_STOP = "early_stop"  # meta: each bias stage's chosen epoch and held-out loss
NOISE_FLOOR = "noise_floor_psd"  # checkpoint: the tuned floor of the net (NoiseFloor.TUNED)


@dataclass(frozen=True)
class Preset:
    width: int
    window: int           # N, stage 2
    batch: int            # windows per step, stage 2
    lr: float
    epochs: int           # stages 1-2
    lambda_g: float
    lambda_a: float
    noise_window: int     # stage-3 window (samples)
    noise_batch: int
    noise_lr: float
    noise_epochs: int
    noise_hidden: int
    chunk_windows: int    # windows per truncated-backprop chunk, stage 2
    dtype: str
    gyro_window: int      # N, stage 1 (samples)
    gyro_batch: int       # windows per step, stage 1
    rate_scale: tuple[float, float]  # ModelConfig.rate_scale: rad/s^2, m/s^3 per unit MLP output
    # Bias nuisance segment of :func:`fit_linear` (s): the diagnosis's (its Options.segment_s),
    # so what it takes as bias the fit takes as bias too; 4 of cpu-quick's 5 s gyro windows.
    linear_segment_s: float = 20.0
    # Windows (samples) of the Linear accel fit. The stage-2 windows (80 ms) attenuate A_a:
    # the regressor is the measured specific force, whose vibration and noise, averaged over
    # 16 samples, are a large part of its variation there (errors in variables; the ground
    # truth's own smoothing adds to it). On EuRoC's train split diag(A_a) was 0.96 / 0.93 /
    # 0.92 at 80 ms, 0.98 / 0.99 / 0.98 at 0.5 s, 0.98 / 0.995 / 0.993 at 1 s.
    linear_accel_window: int = 200
    noise_stride: int = 1  # ModelConfig.noise_stride: samples between uncertainty-net runs
    # Stage 3's objective: () the paper's, the NLL along noise_window-sample windows;
    # window lengths (s): the multi-horizon NLL (training.horizons) at those lengths,
    # with learned walk and start-bias error, from the tuned constants (module doc).
    noise_horizons_s: tuple[float, ...] = ()
    # The walk densities of the tuned constants and of the net: the NLL's (floored at the
    # datasheet). The segment-step fit makes the held-out walk claim hold (EuRoC gyro
    # chi2/dof 2.73 -> 1.12) but cost accuracy: over 23 paired ablation cells the
    # learned-noise modes' APE rose by a median 17 % (README, calibrated uncertainty).
    walk_fit: WalkFit = WalkFit.NLL


RATE_SCALE = ModelConfig.rate_scale  # physical bias rates (see ModelConfig)
# Start of the GT floor's log-variances [phi, v, p]: mocap-grade errors of 1 mrad,
# 1 cm/s, 1 mm; learned from there in stage 3.
GT_LOG_VAR0 = tuple(2 * np.log(np.repeat([1e-3, 1e-2, 1e-3], 3)))
# Start of the tuned fit's start-bias error: 1e-3 rad/s, 1e-2 m/s^2 per axis.
B0_SIGMA0 = np.repeat([1e-3, 1e-2], 3)


def new_gt_log_var(dtype: torch.dtype) -> torch.nn.Parameter:
    """The ground-truth floor's (9,) log-variances as a trainable parameter at
    :data:`GT_LOG_VAR0` (stage 3 fits it beside the net)."""
    return torch.nn.Parameter(torch.tensor(GT_LOG_VAR0, dtype=dtype))


PRESETS = {
    "paper": Preset(width=512, window=16, batch=1000, lr=5e-3, epochs=1600, lambda_g=1e-10,
                    lambda_a=1e-12, noise_window=40, noise_batch=64, noise_lr=1e-3,
                    noise_epochs=500, noise_hidden=64, chunk_windows=10, dtype="float32",
                    gyro_window=16, gyro_batch=1000, rate_scale=RATE_SCALE),
    # Smaller batches for more steps per epoch; 5 s stage-1 windows (module doc); a
    # larger stage-3 rate because the log-densities move by units from the datasheet,
    # and 15 stage-3 epochs (~35 steps each on EuRoC: 5 had not converged). The
    # uncertainty net at every 8th sample: its stage-3 loss after all 525 steps on
    # EuRoC is within 3e-7 of the every-sample net's, in a sixth of the time
    # (``lbdu bench train``); its densities vary by < 3e-4 in log along a sequence.
    "cpu-quick": Preset(width=32, window=16, batch=200, lr=5e-3, epochs=8, lambda_g=1e-10,
                        lambda_a=1e-12, noise_window=40, noise_batch=64, noise_lr=1e-2,
                        noise_epochs=15, noise_hidden=16, chunk_windows=10, dtype="float64",
                        gyro_window=1000, gyro_batch=8, rate_scale=RATE_SCALE, noise_stride=8,
                        noise_horizons_s=horizons.HORIZONS_S),
    # Ten times cpu-quick's optimizer steps in every stage (10x the epochs on the same
    # windows and batches), nets twice as wide: what 2 cores train in well under 45 min.
    "cpu-full": Preset(width=64, window=16, batch=200, lr=5e-3, epochs=80, lambda_g=1e-10,
                       lambda_a=1e-12, noise_window=40, noise_batch=64, noise_lr=1e-2,
                       noise_epochs=150, noise_hidden=32, chunk_windows=10, dtype="float64",
                       gyro_window=1000, gyro_batch=8, rate_scale=RATE_SCALE, noise_stride=8,
                       noise_horizons_s=horizons.HORIZONS_S),
}


def preset_named_by(doc: object) -> Preset | None:
    """The preset a model directory's ``meta.preset`` (its JSON) records, or None."""
    import json

    return next((p for p in PRESETS.values() if json.loads(json.dumps(asdict(p))) == doc), None)


@dataclass(frozen=True)
class TrainKernels:
    """How the training losses are evaluated. Every choice computes the same losses
    up to round-off (:data:`REFERENCE_KERNELS`, the sample-by-sample float64 path,
    is what ``lbdu bench train`` measures the default against)."""

    rollout_scheme: RolloutScheme = RolloutScheme.PICARD
    net_dtype: str | None = "float32"  # the networks' arithmetic (None: the model's dtype)
    scan: bool = True                  # preintegration by prefix products
    # Stage 3 from per-window residuals and variance maps built once per stage
    # (:mod:`~lbdu_gtsam.training.noise_maps`), when they fit in MAX_MAP_BYTES.
    noise_maps: bool = True

    @property
    def rollout(self) -> RolloutKernels:
        return RolloutKernels(self.rollout_scheme, self.net_dtype)

    @property
    def torch_net_dtype(self) -> torch.dtype | None:
        return self.rollout.torch_net_dtype


REFERENCE_KERNELS = TrainKernels(RolloutScheme.SEQUENTIAL, net_dtype=None, scan=False,
                                 noise_maps=False)
# The maps hold (n_blocks * 6 + 9) float32 columns per sample and variance: 120 MB for
# EuRoC's train split at noise_stride 8, 0.8 GB at stride 1 (then the direct path).
MAX_MAP_BYTES = 256 * 2 ** 20


@dataclass
class Chunks:
    """Stacked chunks of all sequences: ``seq``, ``k0`` (C,) and per-chunk tensors:
    samples ``k0..k0+L`` (both ends of the ``L`` steps, module doc), steps ``dt``."""

    seq: np.ndarray
    k0: np.ndarray
    u: torch.Tensor      # (C, L+1, 6)
    s: torch.Tensor      # (C, L+1, 12)
    dt: torch.Tensor     # (C, L)
    R: torch.Tensor      # (C, L+1, 3, 3)
    v: torch.Tensor      # (C, L+1, 3)
    p: torch.Tensor
    valid: torch.Tensor  # (C * L/N,) windows fully covered by GT
    win_t0_s: np.ndarray  # (C * L/N,) window starts, s since the sequence's first sample

    @property
    def n_steps(self) -> int:
        return self.dt.shape[1]


def sample_dt(dt: torch.Tensor) -> torch.Tensor:
    """(B, L) steps -> (B, L+1) per sample for a bias rollout over a chunk's ``L + 1``
    samples: the last one starts no step (its Euler increment reaches no output)."""
    return torch.cat([dt, torch.zeros_like(dt[:, :1])], 1)


def step_inputs(corrected: torch.Tensor, dt: torch.Tensor, scheme: Integration
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Gyro and accel step inputs (B, L, 3) of corrected samples (B, L+1, 6), steps ``dt``
    (B, L), by ``scheme`` (:func:`lbdu_gtsam.integration.interval_inputs`)."""
    return interval_inputs(corrected[..., :3], corrected[..., 3:], dt, scheme)


def make_chunks(seqs: list[TrainSeq], L: int, n: int, dtype: torch.dtype) -> Chunks:
    parts = {k: [] for k in ("seq", "k0", "u", "s", "dt", "R", "v", "p", "valid", "win_t0_s")}
    for j, q in enumerate(seqs):
        for k0 in range(0, len(q.u) - L, L):
            sl, st = slice(k0, k0 + L), slice(k0, k0 + L + 1)  # steps, samples
            ok = (np.isfinite(q.R_WB[st]).all((1, 2)) & np.isfinite(q.v_WB[st]).all(1)
                  & np.isfinite(q.p_WB[st]).all(1))
            win_ok = np.array([ok[w * n:(w + 1) * n + 1].all() for w in range(L // n)])
            if not win_ok.any():
                continue
            parts["seq"].append(j), parts["k0"].append(k0)
            parts["u"].append(q.u[st]), parts["s"].append(q.s[st]), parts["dt"].append(q.dt[sl])
            # NaN rows of skipped windows become identity/zero: finite math, masked loss.
            parts["R"].append(np.where(ok[:, None, None], q.R_WB[st], np.eye(3)))
            parts["v"].append(np.where(ok[:, None], q.v_WB[st], 0.0))
            parts["p"].append(np.where(ok[:, None], q.p_WB[st], 0.0))
            parts["valid"].append(win_ok)
            parts["win_t0_s"].append(seconds(q.t_ns[k0:k0 + L:n], int(q.t_ns[0])))

    def t(x):
        return torch.as_tensor(np.asarray(x), dtype=dtype)
    return Chunks(np.asarray(parts["seq"]), np.asarray(parts["k0"]), t(parts["u"]), t(parts["s"]),
                  t(parts["dt"]), t(parts["R"]), t(parts["v"]), t(parts["p"]),
                  t(np.concatenate(parts["valid"]) if parts["valid"] else []),
                  np.concatenate(parts["win_t0_s"]) if parts["win_t0_s"] else np.zeros(0))


# The whole-sequence re-roll gives the chunks' start biases; float32 networks there
# differ from the estimators' float64 path by float32 round-off of the rates (1e-7
# relative of the bias change) and run 3x faster than that numpy loop.
REROLL_KERNELS = RolloutKernels(net_dtype="float32")
TRAINED_HALF = {"gyro": BiasHalf.GYRO, "accel": BiasHalf.ACCEL}


def rolled_bias(model: ImuModel, seqs: list[TrainSeq], halves: tuple[BiasHalf, ...] = tuple(BiasHalf),
                previous: list[np.ndarray] | None = None,
                kernels: RolloutKernels = REROLL_KERNELS) -> list[np.ndarray]:
    """Bias (N, 6) at every sample of every sequence from its b0, no gradient.

    Only ``halves`` are rolled; the others are copied from ``previous`` (a re-roll with
    the same weights of those halves: a stage leaves the half it does not train as it
    was) or, without one, held at b0."""
    out = []
    T = model.cfg.torch_dtype
    for i, q in enumerate(seqs):
        b0 = initial_bias(ode_measurements(model, q.imu), q.dataset)
        traj = previous[i].copy() if previous is not None else np.tile(b0, (len(q.u), 1))
        zs = model.bias.normalize(torch.as_tensor(q.s[:-1], dtype=T)[None])
        dt = torch.as_tensor(q.dt, dtype=T)[None]
        for h in halves:
            cols = slice(3 * h, 3 * h + 3)
            with torch.no_grad():
                b, f = model.bias.rollout_half(h, torch.as_tensor(b0[cols], dtype=T)[None], zs, dt,
                                               kernels)
            traj[:-1, cols] = b[0].double().numpy()
            traj[-1, cols] = traj[-2, cols] + f[0, -1].double().numpy() * q.dt[-1]
        out.append(traj)
    return out


def new_model(seqs: list[TrainSeq], preset: Preset, noise: ImuNoise, dataset: str,
              ode_input: str = "linear",
              integration: Integration = Integration.MIDPOINT) -> ImuModel:
    mean, std = input_stats(seqs)
    lp = np.log(np.r_[np.full(3, noise.gyro_noise ** 2), np.full(3, noise.accel_noise ** 2)])
    cfg = ModelConfig(dataset=dataset, width=preset.width, in_mean=mean, in_std=std,
                      rate_scale=preset.rate_scale, noise_window=16, noise_hidden=preset.noise_hidden,
                      noise_stride=preset.noise_stride,
                      noise_log_psd0=lp.tolist(), dtype=preset.dtype, ode_input=ode_input,
                      integration=integration,
                      walk_log_psd0=(np.log(noise.walk_psd()).tolist() if preset.noise_horizons_s
                                     else None))
    return ImuModel(cfg)


def stage_shape(stage: str, preset: Preset) -> tuple[int, int, int, int]:
    """``(N, chunk length L, chunks per step, epochs)`` of ``stage``."""
    if stage == "noise":
        return preset.noise_window, preset.noise_window, preset.noise_batch, preset.noise_epochs
    n, batch = (preset.gyro_window, preset.gyro_batch) if stage == "gyro" else (preset.window, preset.batch)
    w = max(preset.chunk_windows * preset.window // n, 1)
    return n, n * w, max(batch // w, 1), preset.epochs


def _optimizers(model: ImuModel, stage: str, preset: Preset,
                gt_log_var: torch.Tensor | None = None) -> dict[str, torch.optim.Optimizer]:
    """Adam on the parameters ``stage`` owns (stage 3: and the GT floor, if given)."""
    for p in model.parameters():
        p.requires_grad_(False)
    name, params = (("noise", [*model.noise.parameters(),
                               *([gt_log_var] if gt_log_var is not None else [])])
                    if stage == "noise" else ("ode", list(_half_net(model, stage).parameters())))
    for p in params:
        p.requires_grad_(True)
    return {name: torch.optim.Adam(params, lr=preset.noise_lr if stage == "noise" else preset.lr)}


def _stage_step(model: ImuModel, stage: str, preset: Preset, ch: Chunks, idx: torch.Tensor,
                b_start: torch.Tensor, seqs_u: list[torch.Tensor],
                gt_log_var: torch.Tensor | None = None,
                b_frozen: torch.Tensor | None = None,
                kernels: TrainKernels = TrainKernels(),
                maps: NoiseMaps | None = None) -> dict[str, torch.Tensor]:
    """Loss of one batch of chunks ``idx``: 'ode' (stages 1-2) or 'noise' (GT floor
    ``gt_log_var`` (9,), default :data:`GT_LOG_VAR0`). ``b_frozen``: the batch's rows of
    :func:`frozen_bias` (rolled here when None); ``maps``: stage 3's of all chunks
    (:func:`stage_maps`), else the NLL is propagated here."""
    n = stage_shape(stage, preset)[0]
    u, dt = ch.u[idx], ch.dt[idx]
    if maps is not None:
        log_psd = noise_log_psd(model, seqs_u, ch.seq[idx.numpy()], maps.anchors[idx],
                                kernels.torch_net_dtype)
        lv = torch.tensor(GT_LOG_VAR0, dtype=u.dtype) if gt_log_var is None else gt_log_var
        return {"noise": noise_maps.nll(maps, idx, log_psd, lv, ch.valid[idx])}
    m = model.ode_measurements(u).detach()  # what the bias is subtracted from
    W = ch.n_steps // n
    valid = ch.valid.view(-1, W)[idx].reshape(-1)
    if b_frozen is None:
        b_frozen = frozen_bias(model, stage, ch.s[idx], dt, b_start, kernels.rollout)
    if stage == "noise":
        return {"noise": _noise_loss(model, ch, idx, m - b_frozen, seqs_u, gt_log_var, valid, n,
                                     kernels)}
    half = BiasHalf.GYRO if stage == "gyro" else BiasHalf.ACCEL
    cols = slice(3 * half, 3 * half + 3)
    trained, rates = model.bias.rollout_half(half, b_start[:, cols], model.bias.normalize(ch.s[idx]),
                                             sample_dt(dt), kernels.rollout)
    b = torch.cat([trained, b_frozen[..., 3:]] if half is BiasHalf.GYRO
                  else [b_frozen[..., :3], trained], -1)
    w, a = step_inputs(m - b, dt, model.cfg.integration)
    e_R, e_v, e_p, _ = losses.window_residuals(w, a, dt, ch.R[idx], ch.v[idx], ch.p[idx], n,
                                               scan=kernels.scan,
                                               gravity_mps2=model.calibration.gravity_mps2)
    per_window = (losses.rotation_loss(e_R) if stage == "gyro"
                  else losses.velocity_position_loss(e_v, e_p))
    lam = preset.lambda_g if stage == "gyro" else preset.lambda_a
    curv = losses.curvature(rates[:, :-1])  # the rates of the L steps
    return {"ode": losses.masked_mean(per_window, valid) + lam * curv}


def frozen_bias(model: ImuModel, stage: str, s: torch.Tensor, dt: torch.Tensor,
                b_start: torch.Tensor, kernels: RolloutKernels = RolloutKernels()) -> torch.Tensor:
    """Bias (B, L+1, 6) of chunks with inputs ``s`` (B, L+1, 12), steps ``dt`` (B, L),
    from ``b_start`` (B, 6) for
    the halves that ``stage`` does not train, without gradient (``kernels``): stage 1
    holds the accel bias at its start value (its rotation loss does not read it), stage
    2 rolls the frozen gyro half, stage 3 both. The trained half's columns are unused."""
    dt = sample_dt(dt)
    with torch.no_grad():
        if stage == "noise":
            return model.bias.rollout(b_start, s, dt, kernels)[0]
        b = b_start[:, None, :].expand(*s.shape[:-1], 6)
        if stage == "gyro":
            return b
        b_g, _ = model.bias.rollout_half(BiasHalf.GYRO, b_start[:, :3], model.bias.normalize(s),
                                         dt, kernels)
        return torch.cat([b_g, b[..., 3:]], -1)


def _noise_loss(model: ImuModel, ch: Chunks, idx: torch.Tensor, corrected: torch.Tensor,
                seqs_u: list[torch.Tensor], gt_log_var: torch.Tensor | None,
                valid: torch.Tensor, n: int, kernels: TrainKernels) -> torch.Tensor:
    """Stage 3's decoupled NLL of the bias-corrected measurements (B, L+1, 6)."""
    if gt_log_var is None:
        gt_log_var = torch.tensor(GT_LOG_VAR0, dtype=corrected.dtype)
    scheme = model.cfg.integration
    L = corrected.shape[1]
    k = torch.as_tensor(ch.k0[idx.numpy()])[:, None] + torch.arange(L)
    log_psd = noise_log_psd(model, seqs_u, ch.seq[idx.numpy()], k, kernels.torch_net_dtype)
    dt = ch.dt[idx]
    w, a = step_inputs(corrected, dt, scheme)
    psd = interval_psd(torch.exp(log_psd), scheme)
    e_R, e_v, e_p, var = losses.window_residuals(w, a, dt, ch.R[idx], ch.v[idx], ch.p[idx], n,
                                                 losses.decoupled_psd(psd), gt_log_var,
                                                 kernels.scan, model.calibration.gravity_mps2)
    return losses.masked_mean(losses.decoupled_nll_loss(e_R, e_v, e_p, var), valid)


def stage_maps(model: ImuModel, ch: Chunks, b_frozen: torch.Tensor,
               kernels: TrainKernels = TrainKernels()) -> NoiseMaps | None:
    """Stage 3's :class:`NoiseMaps` of every chunk, or None (the direct path) when
    ``kernels`` say so or they would exceed :data:`MAX_MAP_BYTES`."""
    C, L = ch.u.shape[:2]
    n_blocks = noise_maps.block_anchors(model.noise, ch.k0, L)[0].shape[1]
    if not kernels.noise_maps or noise_maps.map_bytes(C, L, n_blocks) > MAX_MAP_BYTES:
        return None
    with torch.no_grad():
        corrected = model.ode_measurements(ch.u) - b_frozen
    return noise_maps.build_maps(model.noise, ch.k0, corrected, ch.dt, ch.R, ch.v, ch.p,
                                 model.cfg.integration,
                                 gravity_mps2=model.calibration.gravity_mps2)


def noise_log_psd(model: ImuModel, seqs_u: list[torch.Tensor], seq: np.ndarray, k: torch.Tensor,
                  net_dtype: torch.dtype | None = None) -> torch.Tensor:
    """``log psd`` (B, L, 6) at samples ``k`` (B, L) of sequences ``seq`` (B,): the window
    of each distinct (sequence, anchor) pair (``UncertaintyNet.anchors``) encoded once
    and gathered, as ``UncertaintyNet.forward`` evaluates a whole sequence."""
    n_max = max(len(u) for u in seqs_u)
    key = torch.as_tensor(seq)[:, None] * n_max + model.noise.anchors(k)
    uniq, inv = torch.unique(key, return_inverse=True)   # sorted: grouped by sequence
    j, a = uniq // n_max, uniq % n_max
    wins = torch.cat([model.noise.windows(seqs_u[int(q)], a[j == q]) for q in torch.unique(j)])
    return model.noise.encode(wins, net_dtype)[inv]


@dataclass(frozen=True)
class LinearFit:
    """One :func:`fit_linear`: ``A`` (3, 3) and ``c`` (3,) as written to the model, and
    the offset ``segment_c`` (S, 3) of each bias segment, keyed by ``segments`` (S, 2):
    (sequence index in the chunks, segment number ``floor(t / segment_s)``)."""

    A: np.ndarray
    c: np.ndarray
    segment_c: np.ndarray
    segments: np.ndarray


def bias_segments(ch: Chunks, segment_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Segment index of every window of ``ch`` (windows of one sequence starting in
    ``[k segment_s, (k+1) segment_s)`` share one) and the (sequence, k) keys of the
    segments that hold a valid window; an invalid window gets 0 (its rows are masked)."""
    W = len(ch.win_t0_s) // max(len(ch.seq), 1)
    key = np.c_[np.repeat(ch.seq, W), np.floor(ch.win_t0_s / segment_s)].astype(np.int64)
    valid = ch.valid.numpy() > 0
    keys, inverse = np.unique(key[valid], axis=0, return_inverse=True)
    seg = np.zeros(len(key), dtype=np.int64)
    seg[valid] = inverse.reshape(-1)
    return seg, keys


def fit_linear(model: ImuModel, stage: str, ch: Chunks, n: int, iters: int = 3,
               group: int = 16, segment_s: float = Preset.linear_segment_s) -> LinearFit:
    """Gauss-Newton least squares of the Linear ``A, c`` of ``stage`` ('gyro': rotation
    residuals, 'accel': velocity/position residuals with the fitted gyro) on every
    valid window of ``ch``, jointly with a bias nuisance; updates ``model.linear`` in place.

    The nuisance is the diagnosis's (:mod:`lbdu_gtsam.diagnose.trace`): one constant
    offset per segment of ``segment_s`` seconds of each sequence (``inf``: one per
    sequence), so a bias that changes over a sequence is not taken as scale or
    misalignment, as one constant ``c`` for all windows took it. ``c`` and the segment
    offsets are not separately identifiable: ``c`` is the one constant that fits the
    windows best with the fitted ``A`` (:func:`_pooled_offset`). The b0 rule then
    applies unchanged: where it gives no bias (accel, TUM-VI gyro) ``c`` carries the
    mean offset, as before; where it is the mean calibrated gyro at rest (EuRoC) ``c``
    cancels at the start. The accel stage integrates the gyro with the constant
    ``c_g``: over its windows (1 s, ``Preset.linear_accel_window``) a gyro bias error of
    1e-3 rad/s tilts gravity by 5e-4 rad on average, 5e-3 m/s^2, a twentieth of the
    accel offsets it fits.

    The accel residuals are linear in ``A_a`` and the offsets, so one step is exact there.
    """
    lin = model.linear
    A, c = (lin.A_g, lin.c_g) if stage == "gyro" else (lin.A_a, lin.c_a)
    W = ch.n_steps // n
    valid = ch.valid.view(-1, W)
    seg, keys = bias_segments(ch, segment_s)

    def residuals(a_flat, c_win, idx):
        """Masked residual rows of chunks ``idx``, window-major; ``c_win`` (B*W, 3)."""
        u = ch.u[idx]
        w = u[..., :3] @ lin.A_g.T + lin.c_g
        a = u[..., 3:] @ lin.A_a.T + lin.c_a
        corr = u[..., :3] if stage == "gyro" else u[..., 3:]
        offset = c_win.view(len(idx), W, 1, 3).expand(-1, -1, n, -1).reshape(len(idx), W * n, 3)
        # The chunk's closing sample (the midpoint rule's last step reads it) takes the
        # last window's offset; a step across a segment boundary averages two offsets.
        offset = torch.cat([offset, offset[:, -1:].expand(-1, corr.shape[1] - W * n, -1)], 1)
        fit = corr @ a_flat.view(3, 3).T + offset
        w, a = (fit, a) if stage == "gyro" else (w, fit)
        w, a = step_inputs(torch.cat([w, a], -1), ch.dt[idx], model.cfg.integration)
        e_R, e_v, e_p, _ = losses.window_residuals(w, a, ch.dt[idx], ch.R[idx], ch.v[idx],
                                                   ch.p[idx], n,
                                                   gravity_mps2=model.calibration.gravity_mps2)
        e = e_R if stage == "gyro" else torch.cat([e_v, e_p], -1)
        return (e * valid[idx].reshape(-1)[:, None, None]).reshape(-1)

    with torch.no_grad():
        a_flat = A.reshape(-1).clone()
        C = c.detach().clone().expand(len(keys), 3).clone()
        for _ in range(1 if stage == "accel" else iters):
            H, g, H_seg = _normal_equations(residuals, a_flat, C, seg, len(ch.seq), W, group)
            step = torch.linalg.solve(H, g)
            a_flat, C = a_flat - step[:9], C - step[9:].view(-1, 3)
        A.copy_(a_flat.view(3, 3))
        c.copy_(_pooled_offset(C, H_seg))
    return LinearFit(A.detach().numpy().copy(), c.detach().numpy().copy(), C.numpy(), keys)


def _normal_equations(residuals, a_flat: torch.Tensor, C: torch.Tensor, seg: np.ndarray,
                      n_chunks: int, W: int, group: int
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton ``H`` (9+3S, 9+3S), ``g`` of ``[A, offsets of S segments]`` and the
    segments' offset blocks ``H_seg`` (S, 3, 3). A window's rows depend on its own
    segment's offset only, so one Jacobian in ``[A, c]`` (12 columns) per row holds them."""
    S, T = len(C), C.dtype
    H_AA, g_A = torch.zeros(9, 9, dtype=T), torch.zeros(9, dtype=T)
    H_AC, H_seg, g_C = (torch.zeros(S, 9, 3, dtype=T), torch.zeros(S, 3, 3, dtype=T),
                        torch.zeros(S, 3, dtype=T))
    seg_t = torch.as_tensor(seg)
    for idx in torch.arange(n_chunks).split(group):
        win = (idx[:, None] * W + torch.arange(W)).reshape(-1)
        s = seg_t[win]
        c_win = C[s]

        def rows(theta):
            r = residuals(theta[:9], c_win + theta[9:], idx)
            return r, r  # (output, aux): jacfwd hands back the residuals with J

        J, r = torch.func.jacfwd(rows, has_aux=True)(torch.cat([a_flat, torch.zeros(3, dtype=T)]))
        J, r = J.view(len(win), -1, 12), r.view(len(win), -1)
        J_A, J_c = J[..., :9], J[..., 9:]
        H_AA += torch.einsum("wri,wrj->ij", J_A, J_A)
        g_A += torch.einsum("wri,wr->i", J_A, r)
        H_AC.index_add_(0, s, torch.einsum("wri,wrj->wij", J_A, J_c))
        H_seg.index_add_(0, s, torch.einsum("wri,wrj->wij", J_c, J_c))
        g_C.index_add_(0, s, torch.einsum("wri,wr->wi", J_c, r))
    H = torch.zeros(9 + 3 * S, 9 + 3 * S, dtype=T)
    H[:9, :9] = H_AA
    H[:9, 9:] = H_AC.permute(1, 0, 2).reshape(9, 3 * S)
    H[9:, :9] = H[:9, 9:].T
    H[9:, 9:] = torch.block_diag(*H_seg)
    return H, torch.cat([g_A, g_C.reshape(-1)]), H_seg


def _pooled_offset(C: torch.Tensor, H_seg: torch.Tensor) -> torch.Tensor:
    """The constant ``c`` that, with ``A`` held, fits all windows best: at the joint
    solution each segment's offset zeroes its own gradient, so the gradient in one
    shared ``c`` is ``sum_s H_s (c - C_s)`` and ``c`` is the ``H_s``-weighted mean."""
    return torch.linalg.solve(H_seg.sum(0), torch.einsum("sij,sj->i", H_seg, C))


@dataclass
class _Run:
    """What every stage and epoch of one :func:`train` call shares."""

    seqs: list[TrainSeq]
    preset: Preset
    model: ImuModel
    gt_log_var: torch.nn.Parameter
    ckpt_path: Path
    seed: int
    progress: bool
    stop_after_epochs: int | None
    state: dict
    seqs_u: list[torch.Tensor]
    noise: ImuNoise   # the datasheet's: the tuned fit's start and the walk floor
    val_fraction: float = 0.0  # held-out tail of the bias stages (module doc)
    noise_floor: NoiseFloor = NoiseFloor.DATASHEET  # of the net's white densities


def train(seqs: list[TrainSeq], run_dir: str | Path, *, stages: list[str], preset: Preset,
          noise: ImuNoise, dataset: str, seed: int = 0, resume: bool = False,
          progress: bool = True, stop_after_epochs: int | None = None,
          meta: dict | None = None, init: str | Path | None = None,
          ode_input: str = "linear",
          integration: Integration = Integration.MIDPOINT,
          val_fraction: float = 0.0,
          noise_floor: NoiseFloor = NoiseFloor.DATASHEET) -> ImuModel:
    """Train ``stages`` in order on ``seqs``; model directory and checkpoint in ``run_dir``.

    ``stop_after_epochs`` ends the run (checkpoint written) after that many epochs in
    total, as an interruption would; ``resume=True`` continues from the checkpoint.
    ``init``: a model directory trained on the same sequences and preset whose bias ODE
    and Linear weights start this run (e.g. to retrain only ``stages=['noise']``).
    ``ode_input``: what the bias is subtracted from (:mod:`lbdu_gtsam.models`);
    ``integration``: the scheme of every loss (module doc), recorded in the model's config;
    ``val_fraction``: the bias stages' held-out tail for early stopping (module doc);
    ``noise_floor``: the floor of the net's white densities (:class:`NoiseFloor`).
    """
    if not 0.0 <= val_fraction < 0.5:
        raise ValueError(f"val_fraction must be in [0, 0.5), got {val_fraction}")
    noise_floor = NoiseFloor.parse(noise_floor, "noise_floor")
    if noise_floor is NoiseFloor.TUNED and not preset.noise_horizons_s:
        raise ValueError("noise_floor 'tuned' needs the multi-horizon stage 3 "
                         "(a preset with noise_horizons_s)")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = new_model(seqs, preset, noise, dataset, ode_input, Integration.parse(integration))
    dtype = model.cfg.torch_dtype
    gt_log_var = new_gt_log_var(dtype)
    if init is not None:
        _load_bias_stages(model, Path(init))
        seqs = _fold_calibration(model, seqs, Path(init))
    ckpt_path = run_dir / CHECKPOINT
    state, opt_state = ({"stage": 0, "epoch": 0, "done": 0, "history": []}, None)
    if resume and ckpt_path.is_file():
        state, opt_state = _resume(ckpt_path, model, gt_log_var)
    r = _Run(seqs, preset, model, gt_log_var, ckpt_path, seed, progress, stop_after_epochs,
             state, [torch.as_tensor(q.u, dtype=dtype) for q in seqs], noise, val_fraction,
             noise_floor)
    meta = {"preset": asdict(preset), "seed": seed, "stages": stages, "val_fraction": val_fraction,
            "noise_floor": str(noise_floor),
            "sequences": [q.name for q in seqs], "b0_rule": "training.data.initial_bias",
            **({"init": str(init)} if init is not None else {}), **(meta or {})}
    for si in range(state["stage"], len(stages)):
        if stages[si] == TUNED:
            state[TUNED] = fit_tuned(model, seqs, noise)
        elif not _train_stage(r, si, stages[si], opt_state):
            return model  # stopped after stop_after_epochs
        opt_state = None
        state["stage"], state["epoch"] = si + 1, 0
        _save_stage(model, run_dir, meta, stages[:si + 1], state, gt_log_var)
        _checkpoint(ckpt_path, model, {}, state, gt_log_var)
    return model


def _resume(ckpt_path: Path, model: ImuModel, gt_log_var: torch.Tensor) -> tuple[dict, dict]:
    """Load the checkpoint into ``model`` and the GT floor; the counters and optimizer state."""
    ck = torch.load(ckpt_path, weights_only=True)
    model.load_state_dict(ck["model"])
    if "gt_log_var" in ck:  # checkpoints before the floor start it at GT_LOG_VAR0
        with torch.no_grad():
            gt_log_var.copy_(ck["gt_log_var"])
    if NOISE_FLOOR in ck:  # the floor lives in the config, not the weights
        floor_at(model, ck[NOISE_FLOOR])
    return ({k: ck[k] for k in ("stage", "epoch", "done", "history", TUNED, NOISE_WALK, BEST,
                                 EARLY_STOP, NOISE_FLOOR)
             if k in ck},
            ck["optim"])


def _linear_windows(r: _Run, stage: str, ch: Chunks, n: int) -> tuple[Chunks, int]:
    """The chunks and window length the Linear fit of ``stage`` runs on: the gyro stage's
    own, one window of ``preset.linear_accel_window`` samples per chunk for the accel."""
    if stage == "gyro":
        return ch, n
    m = r.preset.linear_accel_window
    return make_chunks(r.seqs, m, m, r.model.cfg.torch_dtype), m


def _train_stage(r: _Run, si: int, stage: str, opt_state: dict | None) -> bool:
    """The remaining epochs of stage ``si``; False if stopped by ``stop_after_epochs``."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; known: {(*STAGES, TUNED)}")
    model, state = r.model, r.state
    n, L, per_batch, epochs = stage_shape(stage, r.preset)
    ch = make_chunks(r.seqs, L, n, model.cfg.torch_dtype)
    opts = _optimizers(model, stage, r.preset, r.gt_log_var)
    for k, o in opts.items():
        if opt_state is not None and k in opt_state:
            o.load_state_dict(opt_state[k])
    held = tail_chunks(ch, r.seqs, r.val_fraction if stage != "noise" else 0.0)
    if stage != "noise" and state["epoch"] == 0:
        # Before the ODE: with ode_input 'linear' it is trained on the calibrated
        # measurements. (A resumed stage has the fit in its checkpoint.)
        fit_linear(model, stage, *_linear_windows(r, stage, ch, n),
                   segment_s=r.preset.linear_segment_s)
    if stage == "noise" and r.preset.noise_horizons_s:
        return _train_noise_horizons(r, si, opts)
    train_idx, held_idx = np.flatnonzero(~held), np.flatnonzero(held)
    traj, rolled = None, False
    for epoch in range(state["epoch"], epochs):
        if r.stop_after_epochs is not None and state["done"] >= r.stop_after_epochs:
            return False
        if traj is None or (stage != "noise" and not rolled):
            # All halves at the stage's start (its Linear fit moved b0), then only the
            # trained one: the frozen halves' start biases, and so their rollouts over
            # the chunks, stay as they were for the whole stage.
            first = traj is None
            traj = (rolled_bias(model, r.seqs) if first
                    else rolled_bias(model, r.seqs, (TRAINED_HALF[stage],), traj))
            b_start = chunk_start_bias(traj, ch, model.cfg.torch_dtype)
            if first:
                b_frozen = frozen_bias(model, stage, ch.s, ch.dt, b_start, REROLL_KERNELS)
                maps = stage_maps(model, ch, b_frozen) if stage == "noise" else None
        means = _epoch(r, si, stage, epoch, ch, opts, b_start, b_frozen, maps, train_idx)
        rolled = False
        if len(held_idx):  # the next epoch starts from this re-roll
            traj = rolled_bias(model, r.seqs, (TRAINED_HALF[stage],), traj)
            b_start, rolled = chunk_start_bias(traj, ch, model.cfg.torch_dtype), True
            means["val_ode"] = _held_loss(r, stage, ch, held_idx, b_start, b_frozen)
            _keep_best(r, stage, epoch, means["val_ode"])
        _end_epoch(r, stage, epoch, opts, means)
    if len(held_idx):
        _restore_best(r, stage, epochs)
    return True


def tail_chunks(ch: Chunks, seqs: list[TrainSeq], fraction: float) -> np.ndarray:
    """(C,) True for the chunks that start in the last ``fraction`` of their sequence's
    samples: the bias stages' held-out tail (module doc)."""
    start = np.array([int(np.ceil((1.0 - fraction) * len(q.u))) for q in seqs])
    return (ch.k0 >= start[ch.seq]) if fraction > 0 else np.zeros(len(ch.seq), bool)


def chunk_start_bias(traj: list[np.ndarray], ch: Chunks, dtype: torch.dtype) -> torch.Tensor:
    """(C, 6) rolled bias at each chunk's first sample."""
    return torch.as_tensor(np.stack([traj[j][k] for j, k in zip(ch.seq, ch.k0)]), dtype=dtype)


def _held_loss(r: _Run, stage: str, ch: Chunks, held_idx: np.ndarray, b_start: torch.Tensor,
               b_frozen: torch.Tensor) -> float:
    """The stage's loss on the held-out chunks (chunk-weighted, as the epoch means)."""
    per_batch = stage_shape(stage, r.preset)[2]
    total = 0.0
    with torch.no_grad():
        for idx in torch.as_tensor(held_idx).split(per_batch):
            ls = _stage_step(r.model, stage, r.preset, ch, idx, b_start[idx], r.seqs_u,
                             b_frozen=b_frozen[idx])
            total += float(ls["ode"]) * len(idx)
    return total / len(held_idx)


def _half_net(model: ImuModel, stage: str) -> torch.nn.Module:
    """The bias ODE's half that bias stage ``stage`` trains."""
    return model.bias.f_g if stage == "gyro" else model.bias.f_a


def _keep_best(r: _Run, stage: str, epoch: int, val: float) -> None:
    """Remember this epoch's weights of the trained half if its held-out loss is the
    stage's lowest so far (kept in the checkpoint, so a resumed stage keeps it)."""
    best = r.state.get(BEST)
    if best is None or best["stage"] != stage or val < best["val"]:
        r.state[BEST] = {"stage": stage, "epoch": epoch + 1, "val": val,
                         "weights": {k: v.detach().clone()
                                     for k, v in _half_net(r.model, stage).state_dict().items()}}


def _restore_best(r: _Run, stage: str, epochs: int) -> None:
    """End the stage with its best epoch's weights; record the choice."""
    best = r.state.pop(BEST)
    _half_net(r.model, stage).load_state_dict(best["weights"])
    r.state.setdefault(EARLY_STOP, {})[stage] = {"epoch": best["epoch"], "epochs": epochs,
                                                 "val_loss": best["val"]}


def _epoch(r: _Run, si: int, stage: str, epoch: int, ch: Chunks,
           opts: dict[str, torch.optim.Optimizer], b_start: torch.Tensor,
           b_frozen: torch.Tensor, maps: NoiseMaps | None = None,
           order: np.ndarray | None = None) -> dict[str, float]:
    """One pass over the stage's chunks ``order`` (default all) in a shuffle seeded by
    (seed, stage, epoch); returns the mean losses."""
    from lbdu_gtsam.progress import progress as progress_bar

    _, _, per_batch, epochs = stage_shape(stage, r.preset)
    g = torch.Generator().manual_seed(r.seed * 1_000_003 + si * 10_007 + epoch)
    order = torch.arange(len(ch.seq)) if order is None else torch.as_tensor(order)
    perm = order[torch.randperm(len(order), generator=g)]
    sums: dict[str, float] = {}
    bar = progress_bar(perm.split(per_batch), f"train {stage} epoch {epoch + 1}/{epochs}",
                       unit="batch", disable=not r.progress)
    for idx in bar:
        ls = _stage_step(r.model, stage, r.preset, ch, idx, b_start[idx], r.seqs_u, r.gt_log_var,
                         b_frozen[idx], maps=maps)
        for k, o in opts.items():
            o.zero_grad()
            ls[k].backward()
            o.step()
            sums[k] = sums.get(k, 0.0) + float(ls[k].detach()) * len(idx)
        bar.set_postfix({k: f"{float(v.detach()):.3e}" for k, v in ls.items()})
    return {k: v / len(order) for k, v in sums.items()}


def _end_epoch(r: _Run, stage: str, epoch: int, opts: dict[str, torch.optim.Optimizer],
               losses_mean: dict[str, float]) -> None:
    """Record an epoch's mean losses, say them on a terminal, write the checkpoint."""
    from tqdm import tqdm

    from lbdu_gtsam.progress import on_terminal

    rec = {"stage": stage, "epoch": epoch + 1, **losses_mean}
    state = r.state
    state["history"].append(rec)
    if r.progress and on_terminal():  # the losses are in the model's meta.history too
        tqdm.write(" ".join(f"{k}={v:.4e}" if isinstance(v, float) else f"{k}={v}"
                            for k, v in rec.items()), file=sys.stderr)
    state["epoch"], state["done"] = epoch + 1, state["done"] + 1
    _checkpoint(r.ckpt_path, r.model, opts, state, r.gt_log_var)


def _save_stage(model: ImuModel, run_dir: Path, meta: dict, trained: list[str], state: dict,
                gt_log_var: torch.Tensor) -> None:
    """The model directory after a stage: meta, history, GT floor, tuned noise."""
    from lbdu_gtsam.tuned_noise import META_KEY, TunedNoise

    floor = {"gt_noise_sigma": dict(zip(("phi", "v", "p"), torch.exp(0.5 * gt_log_var.detach())
                                        .view(3, 3).tolist()))} if "noise" in trained else {}
    tuned = {META_KEY: state[TUNED]} if TUNED in state else {}
    if tuned:
        model.tuned_noise = TunedNoise.from_json(state[TUNED], run_dir)
    kept = {k: state[k] for k in (NOISE_WALK, EARLY_STOP) if k in state}
    save_model(model, run_dir, {**meta, "trained": trained, "history": state["history"],
                                **floor, **tuned, **kept})


def fit_tuned(model: ImuModel, seqs: list[TrainSeq], noise: ImuNoise,
              horizons_s: tuple[float, ...] = horizons.HORIZONS_S,
              walk_fit: WalkFit = WalkFit.NLL,
              sets: list[horizons.HorizonSet] | None = None) -> dict:
    """The tuned constants (``meta.tuned_noise``) by the multi-horizon NLL
    (:mod:`lbdu_gtsam.training.horizons`) on windows of each horizon tiled over ``seqs``,
    corrected with the model's bias rollout as stage 3 sees it (with untrained bias
    stages: the constant b0); start values the datasheet ``noise``. ``sets``: those
    windows already built (the multi-horizon stage 3 has them), else built here.

    The walk densities are held at or above the datasheet's: on EuRoC's train split
    (raw b0) the fit without that bound took most walks to zero, the start-bias error
    (``T^2``) explaining what the walk (``T^3``) would within 5 s, and an estimator
    given no walk cannot follow its bias; ``walk_fit`` 'segments' replaces them by the
    segment-step fit, floored the same. The white densities too: without the bound
    the GT velocity floor took the accel y density to 2e-4 of the datasheet's
    (:mod:`lbdu_gtsam.models`)."""
    if sets is None:
        sets = [horizons.horizon_set(w, a, dt, R, v, p, ch.valid, h, ch.seq, ch.win_t0_s,
                                     model.calibration.gravity_mps2)
                for h, ch, w, a, dt, R, v, p in _horizons_f64(model, seqs,
                                                              rolled_bias(model, seqs), horizons_s)]
    theta0 = np.r_[noise.white_psd(), noise.walk_psd(), B0_SIGMA0 ** 2, np.exp(GT_LOG_VAR0)]
    floor = np.full(horizons.N_THETA, np.nan)
    floor[horizons.WALK] = noise.walk_psd()
    floor[horizons.WHITE] = noise.white_psd()
    fit = horizons.fit_variances(sets, theta0, floor=floor)
    walk_set = _walk_set(sets)
    theta = torch.as_tensor(np.r_[fit.white, np.zeros(12), fit.gt])
    q, steps = _segment_walk(walk_set, walk_set.covariance(theta))
    segments = np.maximum(q, noise.walk_psd())
    walk = segments if walk_fit == WalkFit.SEGMENTS else fit.walk
    return {"white_psd": fit.white.tolist(), "walk_psd": walk.tolist(),
            "b0_var": fit.b0.tolist(), "gt_var": fit.gt.tolist(), "nll": fit.nll,
            "horizons_s": list(horizons_s), "windows": [int(s.valid.sum()) for s in sets],
            "walk_fit": {"used": str(walk_fit), "nll_walk_psd": fit.walk.tolist(),
                         "segment_walk_psd": segments.tolist(), "segment_steps": steps,
                         "horizon_s": walk_set.horizon_s, "segment_s": segment_walk.SEGMENT_S}}


WALK_HORIZON_S = 1.0  # the windows the segment biases are fitted on (segment_walk)


def _walk_set(sets: list):
    """The horizon set the segment-step walk is fitted on: the one nearest 1 s."""
    return min(sets, key=lambda st: abs(st.horizon_s - WALK_HORIZON_S))


def _segment_walk(st, C: torch.Tensor) -> tuple[np.ndarray, int]:
    """:func:`~training.segment_walk.walk_from_steps` of set ``st`` under the white and
    GT covariance ``C`` (M, 9, 9) of its windows."""
    sb = segment_walk.segment_biases(st.e, st.J, C, st.valid, st.seq, st.t0_s)
    return segment_walk.walk_from_steps(sb)


def horizon_samples(seqs: list[TrainSeq], horizon_s: float) -> int:
    """Steps in a window of ``horizon_s`` at the sequences' median sample interval."""
    dt_s = float(np.median(np.concatenate([q.dt for q in seqs])))
    return max(int(round(horizon_s / dt_s)), 1)


def horizon_windows(model: ImuModel, seqs: list[TrainSeq], traj: list[np.ndarray],
                    horizon_s: float) -> tuple[Chunks, torch.Tensor, torch.Tensor] | None:
    """Windows of ``horizon_s`` tiled over ``seqs`` (one per chunk) and their float64
    step inputs ``w``, ``a``, corrected with the bias rollout ``traj``
    (:func:`rolled_bias`) as stage 3 sees it; None when no window fits."""
    dtype = model.cfg.torch_dtype
    n = horizon_samples(seqs, horizon_s)
    ch = make_chunks(seqs, n, n, dtype)
    if not len(ch.seq):
        return None
    b_start = chunk_start_bias(traj, ch, dtype)
    with torch.no_grad():
        c = model.ode_measurements(ch.u) - frozen_bias(model, "noise", ch.s, ch.dt, b_start)
    w, a = step_inputs(c.double(), ch.dt.double(), model.cfg.integration)
    return ch, w, a


def _horizons_f64(model: ImuModel, seqs: list[TrainSeq], traj: list[np.ndarray],
                  horizons_s: tuple[float, ...]):
    """For each horizon that fits in the data, :func:`horizon_windows` and its steps and
    ground truth in float64: ``(h, chunks, w, a, dt, R, v, p)``."""
    for h in horizons_s:
        if (win := horizon_windows(model, seqs, traj, h)) is None:
            continue
        ch, w, a = win
        d = torch.float64
        yield h, ch, w, a, ch.dt.to(d), ch.R.to(d), ch.v.to(d), ch.p.to(d)


def block_horizon_sets(model: ImuModel, seqs: list[TrainSeq], traj: list[np.ndarray],
                       horizons_s: tuple[float, ...]) -> list[horizons.BlockHorizonSet]:
    """The multi-horizon stage 3's windows (:class:`~training.horizons.BlockHorizonSet`),
    one set per horizon that fits in the data, their white columns per block of the
    uncertainty net (float32: the densities' gradients need no more)."""
    sets = []
    for h, ch, w, a, dt, R, v, p in _horizons_f64(model, seqs, traj, horizons_s):
        anchors, block = noise_maps.block_anchors(model.noise, ch.k0, ch.n_steps + 1)
        with torch.no_grad():
            basis, white, J = horizons.block_basis(w, a, dt, block, anchors.shape[1],
                                                   model.cfg.integration)
            e = horizons.end_residuals(w, a, dt, R, v, p, model.calibration.gravity_mps2)
        sets.append(horizons.BlockHorizonSet(h, e, white.float(), basis, J, ch.valid.double(),
                                             ch.seq, anchors, ch.win_t0_s))
    return sets


# With the tuned floor the net is the excess over the tuned constants: it starts at
# this fraction of them (Adam's steps do not depend on its gradient's scale).
EXCESS0 = 0.1


def init_from_tuned(model: ImuModel, gt_log_var: torch.Tensor, tuned: dict,
                    noise_floor: NoiseFloor = NoiseFloor.DATASHEET) -> None:
    """Start the multi-horizon stage 3 at the tuned constants (:func:`fit_tuned`): the
    net's decoders output the tuned white densities at every sample (with the tuned
    floor: :data:`EXCESS0` of them, over the floor), the walk, start-bias error and GT
    floor are the tuned ones; the net then learns what varies."""
    net = model.noise
    scale = 1.0
    if noise_floor is NoiseFloor.TUNED:
        floor_at(model, tuned["white_psd"])
        scale = EXCESS0
    with torch.no_grad():
        off = (torch.log(scale * torch.as_tensor(tuned["white_psd"], dtype=net.log_psd0.dtype))
               - net.log_psd0)
        for dec, half in ((net.d_g, slice(0, 3)), (net.d_a, slice(3, 6))):
            dec[2].weight.zero_()
            dec[2].bias.copy_(off[half])
        net.log_walk.copy_(torch.log(torch.as_tensor(tuned["walk_psd"])))
        net.log_b0_var.copy_(torch.log(torch.as_tensor(tuned["b0_var"])))
        gt_log_var.copy_(torch.log(torch.as_tensor(tuned["gt_var"])))


def floor_at(model: ImuModel, white_psd: list[float]) -> None:
    """Floor the net's white densities additively at ``white_psd`` (6,), in its config
    (so a saved model keeps the floor) and its net."""
    log_floor = np.log(np.asarray(white_psd, dtype=float))
    model.cfg.noise_log_floor = log_floor.tolist()
    model.noise.floor_at(torch.as_tensor(log_floor))


def horizon_loss(model: ImuModel, sets: list[horizons.BlockHorizonSet],
                 batches: list[torch.Tensor], seqs_u: list[torch.Tensor],
                 gt_log_var: torch.Tensor, net_dtype: torch.dtype | None = None) -> torch.Tensor:
    """:func:`~training.horizons.net_horizon_nll` of windows ``batches`` (one index
    tensor per set): every block's densities from one encoder call."""
    seq = np.concatenate([np.repeat(s.seq[b.numpy()], s.anchors.shape[1])
                          for s, b in zip(sets, batches)])
    k = torch.cat([s.anchors[b].reshape(-1) for s, b in zip(sets, batches)])[:, None]
    lp = noise_log_psd(model, seqs_u, seq, k, net_dtype)[:, 0]
    sizes = [len(b) * s.anchors.shape[1] for s, b in zip(sets, batches)]
    lps = [x.view(len(b), -1, 6) for x, b in zip(lp.split(sizes), batches)]
    net = model.noise
    log_theta = torch.cat([torch.zeros(6, dtype=lp.dtype), torch.log(net.walk_psd()),
                           net.log_b0_var, gt_log_var])
    return horizons.net_horizon_nll(sets, batches, lps, log_theta)


def horizon_stage_start(model: ImuModel, seqs: list[TrainSeq], noise: ImuNoise, preset: Preset,
                        gt_log_var: torch.Tensor, fresh: bool,
                        noise_floor: NoiseFloor = NoiseFloor.DATASHEET
                        ) -> tuple[list[horizons.BlockHorizonSet], dict | None]:
    """What the multi-horizon stage 3 computes once: its windows, and when ``fresh`` (not
    resumed) the tuned constants (:func:`fit_tuned`) the net and the GT floor start at."""
    # The bias is frozen: one rollout and one pass per horizon serve the tuned fit and
    # the net (the tuned constants' windows are the same, read with constant densities).
    sets = block_horizon_sets(model, seqs, rolled_bias(model, seqs), preset.noise_horizons_s)
    if not fresh:
        return sets, None
    tuned = fit_tuned(model, seqs, noise, preset.noise_horizons_s, preset.walk_fit,
                      [st.constant() for st in sets])
    init_from_tuned(model, gt_log_var, tuned, noise_floor)
    return sets, tuned


def horizon_steps(sets: list[horizons.BlockHorizonSet], batch: int) -> int:
    """Steps per epoch of the multi-horizon stage 3: one pass over the shortest horizon."""
    return max(-(-len(sets[0]) // batch), 1)


def horizon_epoch(sets: list[horizons.BlockHorizonSet], n_steps: int, g: torch.Generator
                  ) -> list[list[torch.Tensor]]:
    """Each step's windows of every set (empty where a set has fewer windows than steps)."""
    perms = [torch.randperm(len(s), generator=g).tensor_split(n_steps) for s in sets]
    return [[p[step] for p in perms] for step in range(n_steps)]


def horizon_step(model: ImuModel, sets: list[horizons.BlockHorizonSet],
                 batches: list[torch.Tensor], seqs_u: list[torch.Tensor],
                 gt_log_var: torch.Tensor, opt: torch.optim.Optimizer,
                 net_dtype: torch.dtype | None) -> float:
    """One Adam step of the multi-horizon NLL on ``batches`` (:func:`horizon_epoch`)."""
    keep = [i for i, b in enumerate(batches) if len(b)]
    loss = horizon_loss(model, [sets[i] for i in keep], [batches[i] for i in keep], seqs_u,
                        gt_log_var, net_dtype)
    opt.zero_grad()
    loss.backward()
    opt.step()
    return float(loss.detach())


def _train_noise_horizons(r: _Run, si: int, opts: dict[str, torch.optim.Optimizer]) -> bool:
    """Stage 3 by the multi-horizon NLL (``Preset.noise_horizons_s``): from the tuned
    constants (fitted here, kept as ``meta.tuned_noise``), epochs of one pass over the
    shortest horizon's windows, each step a share of every horizon's."""
    from lbdu_gtsam.progress import progress as progress_bar

    model, state, preset = r.model, r.state, r.preset
    sets, tuned = horizon_stage_start(model, r.seqs, r.noise, preset, r.gt_log_var,
                                      fresh=state["epoch"] == 0, noise_floor=r.noise_floor)
    if tuned is not None:
        state[TUNED] = tuned
        if r.noise_floor is NoiseFloor.TUNED:  # set by init_from_tuned; kept for a resume
            state[NOISE_FLOOR] = tuned["white_psd"]
    n_steps = horizon_steps(sets, preset.noise_batch)
    for epoch in range(state["epoch"], preset.noise_epochs):
        if r.stop_after_epochs is not None and state["done"] >= r.stop_after_epochs:
            return False
        g = torch.Generator().manual_seed(r.seed * 1_000_003 + si * 10_007 + epoch)
        total = 0.0
        bar = progress_bar(horizon_epoch(sets, n_steps, g),
                           f"train noise epoch {epoch + 1}/{preset.noise_epochs}",
                           unit="batch", disable=not r.progress)
        for batches in bar:
            loss = horizon_step(model, sets, batches, r.seqs_u, r.gt_log_var, opts["noise"],
                                TrainKernels().torch_net_dtype)
            total += loss
            bar.set_postfix({"noise": f"{loss:.3e}"})
        _end_epoch(r, "noise", epoch, opts, {"noise": total / n_steps})
    if preset.walk_fit == WalkFit.SEGMENTS:
        state[NOISE_WALK] = _fit_net_walk(model, sets, r.seqs_u, r.gt_log_var)
    return True


def _fit_net_walk(model: ImuModel, sets: list, seqs_u: list[torch.Tensor],
                  gt_log_var: torch.Tensor) -> dict:
    """The net's walk from segment steps (:mod:`~training.segment_walk`) under its own
    densities and the GT floor; floored at the datasheet by ``walk_psd``. Returns what
    the model's ``meta.noise_walk`` records of the fit."""
    st = _walk_set(sets)
    idx = torch.arange(len(st))
    with torch.no_grad():
        lp = noise_log_psd(model, seqs_u, np.repeat(st.seq, st.anchors.shape[1]),
                           st.anchors.reshape(-1, 1))[:, 0].view(len(st), -1, 6)
        theta = torch.cat([torch.zeros(18, dtype=lp.dtype), torch.exp(gt_log_var)])
        q, steps = _segment_walk(st, st.covariance(idx, torch.exp(lp), theta))
        model.noise.log_walk.copy_(torch.log(torch.as_tensor(q).clamp_min(1e-300)))
    return {"walk_psd_unfloored": q.tolist(), "segment_steps": steps, "horizon_s": st.horizon_s,
            "segment_s": segment_walk.SEGMENT_S}


def _load_bias_stages(model: ImuModel, init: Path) -> None:
    """Copy the bias ODE and Linear weights of model directory ``init`` into ``model``."""
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.model_dir import load_model

    src = load_model(init)
    if src.cfg.ode_input != model.cfg.ode_input:
        raise DataError(init, f"its bias ODE reads ode_input={src.cfg.ode_input!r}, this run "
                        f"{model.cfg.ode_input!r}")
    for name in ("bias", "linear"):
        theirs, ours = getattr(src, name).state_dict(), getattr(model, name).state_dict()
        if any(theirs[k].shape != ours[k].shape or
               (k in ("in_mean", "in_std") and not torch.allclose(theirs[k], ours[k]))
               for k in ours):
            raise DataError(init, f"{name} weights do not fit this run (other preset or sequences)")
        getattr(model, name).load_state_dict(theirs)


def _fold_calibration(model: ImuModel, seqs: list[TrainSeq], init: Path) -> list[TrainSeq]:
    """``init``'s fixed calibration (folded effects) carried into ``model`` and removed
    from the training samples, so the stages continue on the corrected measurements; a
    folded ``gravity_magnitude`` is the gravity every loss then integrates with
    (``model.calibration.gravity_mps2``). (The normalization stays ``init``'s:
    :func:`_load_bias_stages` checks it on the raw data.)"""
    from lbdu_gtsam.model_dir import load_model
    from lbdu_gtsam.training.data import recalibrated

    model.calibration = calib = load_model(init).calibration
    return [recalibrated(q, calib) for q in seqs] if calib.effects else seqs


def _checkpoint(path: Path, model: ImuModel, opts: dict, state: dict,
                gt_log_var: torch.Tensor) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "optim": {k: o.state_dict() for k, o in opts.items()},
                "gt_log_var": gt_log_var.detach(), **state}, tmp)
    tmp.replace(path)
