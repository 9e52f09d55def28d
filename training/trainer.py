"""Three-stage training (gyro ODE, accel ODE, uncertainty) with exact resume.

Truncated backprop: each sequence is cut into chunks of ``chunk_windows * N``
samples. At the start of every epoch the current ODE is rolled along each whole
sequence from its b0 (numpy path of the estimators, no gradient); a chunk starts
from that rolled bias, is rolled again in torch *with* gradient, and is cut into
N-sample windows, each starting from the GT state. So training sees the same bias
an estimator gets by rolling the ODE sample by sample, and the gradient only
spans one chunk. The Linear baseline is fitted on the same batches and losses.

Resume is exact: shuffles come from a generator seeded by (seed, stage, epoch),
and the checkpoint after every epoch holds the model, all optimizer states and
the stage/epoch counters.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from lbdu_gtsam.imu_model import LearnedBiasDynamics
from lbdu_gtsam.model_dir import save_model
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.types import ImuNoise, ImuSamples
from lbdu_gtsam.training import losses
from lbdu_gtsam.training.data import TrainSeq, input_stats

STAGES = ("gyro", "accel", "noise")
CHECKPOINT = "checkpoint.pt"


@dataclass(frozen=True)
class Preset:
    width: int
    window: int           # N, stages 1-2
    batch: int            # windows per step, stages 1-2
    lr: float
    epochs: int           # stages 1-2
    lambda_g: float
    lambda_a: float
    noise_window: int     # stage-3 window (samples)
    noise_batch: int
    noise_lr: float
    noise_epochs: int
    noise_hidden: int
    chunk_windows: int    # windows per truncated-backprop chunk
    dtype: str


PRESETS = {
    "paper": Preset(width=512, window=16, batch=1000, lr=5e-3, epochs=1600, lambda_g=1e-10,
                    lambda_a=1e-12, noise_window=40, noise_batch=64, noise_lr=1e-3,
                    noise_epochs=500, noise_hidden=64, chunk_windows=10, dtype="float32"),
    # Smaller batches for more steps per epoch; a larger stage-3 rate because the
    # log-densities must move by several units from the datasheet start.
    "cpu-quick": Preset(width=32, window=16, batch=200, lr=5e-3, epochs=10, lambda_g=1e-10,
                        lambda_a=1e-12, noise_window=40, noise_batch=64, noise_lr=1e-2,
                        noise_epochs=5, noise_hidden=16, chunk_windows=10, dtype="float64"),
}


@dataclass
class Chunks:
    """Stacked chunks of all sequences: ``seq``, ``k0`` (C,) and per-chunk tensors."""

    seq: np.ndarray
    k0: np.ndarray
    u: torch.Tensor      # (C, L, 6)
    s: torch.Tensor      # (C, L, 12)
    dt: torch.Tensor     # (C, L)
    R: torch.Tensor      # (C, L+1, 3, 3)
    v: torch.Tensor      # (C, L+1, 3)
    p: torch.Tensor
    valid: torch.Tensor  # (C * L/N,) windows fully covered by GT


def make_chunks(seqs: list[TrainSeq], L: int, n: int, dtype: torch.dtype) -> Chunks:
    parts = {k: [] for k in ("seq", "k0", "u", "s", "dt", "R", "v", "p", "valid")}
    for j, q in enumerate(seqs):
        for k0 in range(0, len(q.u) - L, L):
            sl, st = slice(k0, k0 + L), slice(k0, k0 + L + 1)
            ok = (np.isfinite(q.R_WB[st]).all((1, 2)) & np.isfinite(q.v_WB[st]).all(1)
                  & np.isfinite(q.p_WB[st]).all(1))
            win_ok = np.array([ok[w * n:(w + 1) * n + 1].all() for w in range(L // n)])
            if not win_ok.any():
                continue
            parts["seq"].append(j), parts["k0"].append(k0)
            parts["u"].append(q.u[sl]), parts["s"].append(q.s[sl]), parts["dt"].append(q.dt[sl])
            # NaN rows of skipped windows become identity/zero: finite math, masked loss.
            parts["R"].append(np.where(ok[:, None, None], q.R_WB[st], np.eye(3)))
            parts["v"].append(np.where(ok[:, None], q.v_WB[st], 0.0))
            parts["p"].append(np.where(ok[:, None], q.p_WB[st], 0.0))
            parts["valid"].append(win_ok)

    def t(x):
        return torch.as_tensor(np.asarray(x), dtype=dtype)
    return Chunks(np.asarray(parts["seq"]), np.asarray(parts["k0"]), t(parts["u"]), t(parts["s"]),
                  t(parts["dt"]), t(parts["R"]), t(parts["v"]), t(parts["p"]),
                  t(np.concatenate(parts["valid"]) if parts["valid"] else []))


def _imu(q: TrainSeq) -> ImuSamples:
    return ImuSamples(q.t_ns, q.u[:, :3], q.u[:, 3:])


def rolled_bias(model: ImuModel, seqs: list[TrainSeq]) -> list[np.ndarray]:
    """Bias at every sample of every sequence from its b0 (estimator's numpy path)."""
    return [LearnedBiasDynamics(model, _imu(q)).trajectory(q.b0) for q in seqs]


def new_model(seqs: list[TrainSeq], preset: Preset, noise: ImuNoise, dataset: str) -> ImuModel:
    mean, std = input_stats(seqs)
    lp = np.log(np.r_[np.full(3, noise.gyro_noise ** 2), np.full(3, noise.accel_noise ** 2)])
    cfg = ModelConfig(dataset=dataset, width=preset.width, in_mean=mean, in_std=std,
                      noise_window=16, noise_hidden=preset.noise_hidden,
                      noise_log_psd0=lp.tolist(), dtype=preset.dtype)
    return ImuModel(cfg)


def _optimizers(model: ImuModel, stage: str, preset: Preset) -> dict[str, torch.optim.Optimizer]:
    for p in model.parameters():
        p.requires_grad_(False)
    lin = model.linear
    groups = {"gyro": {"ode": list(model.bias.f_g.parameters()), "linear": [lin.A_g, lin.c_g]},
              "accel": {"ode": list(model.bias.f_a.parameters()), "linear": [lin.A_a, lin.c_a]},
              "noise": {"noise": list(model.noise.parameters())}}[stage]
    lr = preset.noise_lr if stage == "noise" else preset.lr
    out = {}
    for name, params in groups.items():
        for p in params:
            p.requires_grad_(True)
        # The linear calibration's A starts at identity: steps of lr would be 0.5 % scale errors.
        out[name] = torch.optim.Adam(params, lr=lr if name != "linear" else lr * 0.2)
    return out


def _stage_step(model: ImuModel, stage: str, preset: Preset, ch: Chunks, idx: torch.Tensor,
                b_start: torch.Tensor, seqs_u: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    """Losses of one batch of chunks ``idx``: 'ode'/'linear' (stages 1-2) or 'noise'."""
    n = preset.noise_window if stage == "noise" else preset.window
    u, s, dt = ch.u[idx], ch.s[idx], ch.dt[idx]
    R, v, p = ch.R[idx], ch.v[idx], ch.p[idx]
    W = u.shape[1] // n
    valid = ch.valid.view(-1, W)[idx].reshape(-1)
    if stage == "noise":
        with torch.no_grad():
            b, _ = model.bias.rollout(b_start, s, dt)
        k = torch.as_tensor(ch.k0[idx.numpy()])[:, None] + torch.arange(u.shape[1])
        wins = torch.stack([model.noise.windows(seqs_u[j], kk)
                            for j, kk in zip(ch.seq[idx.numpy()], k)])
        log_psd = model.noise.encode(wins.reshape(-1, *wins.shape[2:])).view(*u.shape[:2], 6)
        e_R, e_v, e_p, var = losses.window_residuals(u[..., :3] - b[..., :3], u[..., 3:] - b[..., 3:],
                                                     dt, R, v, p, n, torch.exp(log_psd))
        return {"noise": losses.masked_mean(losses.nll_loss(e_R, e_v, e_p, var), valid)}
    b, rates = model.bias.rollout(b_start, s, dt)
    corr = model.linear(u)
    out = {}
    for name, (w, a) in {"ode": (u[..., :3] - b[..., :3], u[..., 3:] - b[..., 3:]),
                         "linear": (corr[..., :3], corr[..., 3:])}.items():
        e_R, e_v, e_p, _ = losses.window_residuals(w, a, dt, R, v, p, n)
        if stage == "gyro":
            loss = losses.masked_mean(losses.rotation_loss(e_R), valid)
            if name == "ode":
                loss = loss + preset.lambda_g * losses.curvature(rates[..., :3])
        else:
            loss = losses.masked_mean(losses.velocity_position_loss(e_v, e_p), valid)
            if name == "ode":
                loss = loss + preset.lambda_a * losses.curvature(rates[..., 3:])
        out[name] = loss
    return out


def train(seqs: list[TrainSeq], run_dir: str | Path, *, stages: list[str], preset: Preset,
          noise: ImuNoise, dataset: str, seed: int = 0, resume: bool = False,
          progress: bool = True, stop_after_epochs: int | None = None,
          meta: dict | None = None) -> ImuModel:
    """Train ``stages`` in order on ``seqs``; model directory and checkpoint in ``run_dir``.

    ``stop_after_epochs`` ends the run (checkpoint written) after that many epochs in
    total, as an interruption would; ``resume=True`` continues from the checkpoint.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / CHECKPOINT
    torch.manual_seed(seed)
    model = new_model(seqs, preset, noise, dataset)
    state = {"stage": 0, "epoch": 0, "done": 0, "history": []}
    opt_state = None
    if resume and ckpt_path.is_file():
        ck = torch.load(ckpt_path, weights_only=True)
        model.load_state_dict(ck["model"])
        state = {k: ck[k] for k in ("stage", "epoch", "done", "history")}
        opt_state = ck["optim"]
    dtype = model.cfg.torch_dtype
    seqs_u = [torch.as_tensor(q.u, dtype=dtype) for q in seqs]
    meta = {"preset": asdict(preset), "seed": seed, "stages": stages,
            "sequences": [q.name for q in seqs], "b0_rule": "training.data.initial_bias",
            **(meta or {})}
    for si in range(state["stage"], len(stages)):
        stage = stages[si]
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; known: {STAGES}")
        n = preset.noise_window if stage == "noise" else preset.window
        L = n if stage == "noise" else n * preset.chunk_windows
        per_batch = preset.noise_batch if stage == "noise" else max(preset.batch // preset.chunk_windows, 1)
        epochs = preset.noise_epochs if stage == "noise" else preset.epochs
        ch = make_chunks(seqs, L, n, dtype)
        opts = _optimizers(model, stage, preset)
        if opt_state is not None:
            for k, o in opts.items():
                if k in opt_state:
                    o.load_state_dict(opt_state[k])
            opt_state = None
        for epoch in range(state["epoch"], epochs):
            if stop_after_epochs is not None and state["done"] >= stop_after_epochs:
                return model
            traj = rolled_bias(model, seqs)
            b_start = torch.as_tensor(np.stack([traj[j][k] for j, k in zip(ch.seq, ch.k0)]),
                                      dtype=dtype)
            g = torch.Generator().manual_seed(seed * 1_000_003 + si * 10_007 + epoch)
            perm = torch.randperm(len(ch.seq), generator=g)
            sums: dict[str, float] = {}
            bar = tqdm(perm.split(per_batch), desc=f"{stage} {epoch + 1}/{epochs}",
                       disable=not progress, leave=False)
            for idx in bar:
                ls = _stage_step(model, stage, preset, ch, idx, b_start[idx], seqs_u)
                for k, o in opts.items():
                    o.zero_grad()
                    ls[k].backward()
                    o.step()
                    sums[k] = sums.get(k, 0.0) + float(ls[k].detach()) * len(idx)
                bar.set_postfix({k: f"{float(v.detach()):.3e}" for k, v in ls.items()})
            rec = {"stage": stage, "epoch": epoch + 1,
                   **{k: v / len(ch.seq) for k, v in sums.items()}}
            state["history"].append(rec)
            if progress:
                tqdm.write(" ".join(f"{k}={v:.4e}" if isinstance(v, float) else f"{k}={v}"
                                    for k, v in rec.items()))
            state["epoch"], state["done"] = epoch + 1, state["done"] + 1
            _checkpoint(ckpt_path, model, opts, state)
        state["stage"], state["epoch"] = si + 1, 0
        save_model(model, run_dir, {**meta, "trained": stages[:si + 1],
                                    "history": state["history"]})
        _checkpoint(ckpt_path, model, {}, state)
    return model


def _checkpoint(path: Path, model: ImuModel, opts: dict, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "optim": {k: o.state_dict() for k, o in opts.items()},
                **state}, tmp)
    tmp.replace(path)
