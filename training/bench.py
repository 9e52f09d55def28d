"""``lbdu bench train``: training throughput per stage, today's kernels against the
sample-by-sample float64 reference, on the same EuRoC train-split windows, in one run.

For each stage the same batches of chunks go through ``steps`` Adam steps twice,
from the same weights: with :data:`~lbdu_gtsam.training.trainer.REFERENCE_KERNELS`
(the path training used before the batched kernels) and with the default
:class:`~lbdu_gtsam.training.trainer.TrainKernels`. Stage 3's reference is also the
model form before ``noise_stride`` (the uncertainty net at every sample), so its
loss difference is that of the model change too; stage 3 runs at least one epoch of
steps, for the held densities to move away from the untrained (constant) net.
The CPU presets train stage 3 by the multi-horizon NLL instead: the ``horizons`` row
times it as training runs it (windows and tuned fit once per stage, then the net's
steps), against the same code with the every-sample net in float64; the weighted
ratios count the stage 3 the preset trains.
It prints samples per second by the wall clock and per CPU-second (per core), their
ratio, the relative difference of the loss after the last step, and the ratios
weighted by the steps the preset takes in each stage on these windows. Then the default kernels once per
torch thread count, alone and beside one competing CPU-bound process, which is how
the thread default of every command was chosen
(:data:`lbdu_gtsam.threads.DEFAULT_THREADS`).

The untrained ODE's last layers are zero (a constant bias, which the batched
rollout settles in one iteration), so without ``--model`` the bias MLPs' output
layers get a fixed random perturbation to time a non-trivial field.
"""

from __future__ import annotations

import argparse
import copy
import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class StageTiming:
    stage: str
    kernels: str
    threads: int
    competitor: bool
    samples: int      # IMU samples through the loss per step
    wall_s: float     # per step
    cpu_s: float      # per step, all threads of this process
    loss: float       # after the last step
    train_steps: int  # steps the preset takes in this stage on these windows
    load: float       # 1-min load average after the row

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.wall_s

    @property
    def samples_per_cpu_s(self) -> float:
        return self.samples / self.cpu_s


def _busy(stop) -> None:
    while not stop.is_set():
        pass


def _train_split(args: argparse.Namespace) -> list:
    from lbdu_gtsam.cli.train import find_split
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.training.data import prepare

    root = args.data or os.environ.get("LBDU_DATA")
    if not root:
        raise DataError("--data", "give the data root or EuRoC folder (or set LBDU_DATA)")
    euroc = Path(root) / "euroc" if (Path(root) / "euroc").is_dir() else Path(root)
    return [prepare(load_sequence(p)) for p in find_split(euroc, "euroc", "train")]


def _model(seqs: list, preset, model_dir: str | None):
    import torch

    from lbdu_gtsam.training import trainer
    from lbdu_gtsam.types import EUROC_NOISE

    model = trainer.new_model(seqs, preset, EUROC_NOISE, "euroc")
    if model_dir:
        from lbdu_gtsam.model_dir import load_model
        model.load_state_dict(load_model(model_dir).state_dict())
        return model
    torch.manual_seed(0)
    with torch.no_grad():
        for mlp in (model.bias.f_g, model.bias.f_a):
            for p in mlp.out.parameters():
                p.add_(0.3 * torch.randn_like(p))
    return model


def _reference_rolled_bias(model, seqs: list) -> list[np.ndarray]:
    """The per-epoch re-roll as training did it before: the estimators' numpy Euler loop."""
    from lbdu_gtsam.imu_model import LearnedBiasDynamics, ode_measurements
    from lbdu_gtsam.training.data import initial_bias

    return [LearnedBiasDynamics(model, q.imu).trajectory(
        initial_bias(ode_measurements(model, q.imu), q.dataset)) for q in seqs]


def reference_form(model):
    """A copy of ``model`` as the uncertainty net was before ``noise_stride``: every sample."""
    import dataclasses

    ref = copy.deepcopy(model)
    ref.cfg = dataclasses.replace(ref.cfg, noise_stride=1)
    ref.noise.stride = 1
    return ref


def _epoch_start(model, seqs: list, stage: str, ch, reference: bool, preset):
    """What training computes before an epoch's steps, and its wall and CPU seconds per
    epoch: the re-rolled start biases, the frozen halves of every chunk and (stage 3,
    default kernels) the NLL's maps.

    The reference re-rolled both halves by the numpy loop every epoch (stage 3: once)
    and the frozen halves in every step. The default rolls all halves and the frozen
    halves' chunks once per stage, then the trained half each epoch."""
    import torch

    from lbdu_gtsam.training import trainer

    epochs = trainer.stage_shape(stage, preset)[3]
    w0, c0 = time.perf_counter(), time.process_time()
    traj = (_reference_rolled_bias if reference else trainer.rolled_bias)(model, seqs)
    b_start = trainer.chunk_start_bias(traj, ch, model.cfg.torch_dtype)
    b_frozen = None if reference else trainer.frozen_bias(model, stage, ch.s, ch.dt, b_start,
                                                          trainer.REROLL_KERNELS)
    maps = None if reference or stage != "noise" else trainer.stage_maps(model, ch, b_frozen)
    w_stage, c_stage = time.perf_counter() - w0, time.process_time() - c0
    if reference and stage != "noise":
        return b_start, b_frozen, maps, w_stage, c_stage
    w_epoch = c_epoch = 0.0
    if stage != "noise":
        w0, c0 = time.perf_counter(), time.process_time()
        trainer.rolled_bias(model, seqs, (trainer.TRAINED_HALF[stage],), traj)
        w_epoch, c_epoch = time.perf_counter() - w0, time.process_time() - c0
    return b_start, b_frozen, maps, w_epoch + w_stage / epochs, c_epoch + c_stage / epochs


def time_stage(model, seqs: list, stage: str, preset, kernels, steps: int
               ) -> tuple[int, float, float, float, int]:
    """``steps`` Adam steps of ``stage`` on a copy of ``model``, batches of fixed
    shuffles (one per epoch): (samples per step, wall s per step, CPU s per step, last
    loss, the stage's steps in training). The step times include the epoch's start
    (:func:`_epoch_start`) spread over its steps."""
    import torch

    from lbdu_gtsam.training import trainer

    model = copy.deepcopy(model)
    dtype = model.cfg.torch_dtype
    n, L, per, epochs = trainer.stage_shape(stage, preset)
    ch = trainer.make_chunks(seqs, L, n, dtype)
    b_start, b_frozen, maps, w_epoch, c_epoch = _epoch_start(
        model, seqs, stage, ch, kernels == trainer.REFERENCE_KERNELS, preset)
    n_batches = -(-len(ch.seq) // per)
    steps = max(steps, n_batches) if stage == "noise" else steps  # module doc
    t_wall, t_cpu = w_epoch / n_batches * steps, c_epoch / n_batches * steps
    batches = [b for e in range(steps // n_batches + 1) for b in torch.randperm(
        len(ch.seq), generator=torch.Generator().manual_seed(e)).split(per)]
    seqs_u = [torch.as_tensor(q.u, dtype=dtype) for q in seqs]
    opts = trainer._optimizers(model, stage, preset)
    for i, idx in enumerate(batches[:steps + 1]):
        w0, c0 = time.perf_counter(), time.process_time()
        ls = trainer._stage_step(model, stage, preset, ch, idx, b_start[idx], seqs_u,
                                 b_frozen=None if b_frozen is None else b_frozen[idx],
                                 kernels=kernels, maps=maps)
        for k, o in opts.items():
            o.zero_grad()
            ls[k].backward()
            o.step()
        if i:  # the first step warms up
            t_wall += time.perf_counter() - w0
            t_cpu += time.process_time() - c0
    loss = float(next(iter(ls.values())).detach())
    return per * L, t_wall / steps, t_cpu / steps, loss, n_batches * epochs


HORIZONS = "horizons"  # the CPU presets' stage 3, the multi-horizon NLL (its own row)


def time_horizons(model, seqs: list, preset, reference: bool, steps: int
                  ) -> tuple[int, float, float, float, int]:
    """:func:`time_stage` for the multi-horizon stage 3 as training runs it
    (``trainer.horizon_stage_start`` once, then ``horizon_step``), its once-per-stage
    cost spread over the stage's steps. ``reference``: the uncertainty net in float64."""
    import torch

    from lbdu_gtsam.training import trainer
    from lbdu_gtsam.types import EUROC_NOISE

    model = copy.deepcopy(model)
    gt_log_var = trainer.new_gt_log_var(torch.float64)
    w0, c0 = time.perf_counter(), time.process_time()
    sets, _ = trainer.horizon_stage_start(model, seqs, EUROC_NOISE, preset, gt_log_var, fresh=True)
    w_stage, c_stage = time.perf_counter() - w0, time.process_time() - c0
    n_steps = trainer.horizon_steps(sets, preset.noise_batch)
    train_steps = n_steps * preset.noise_epochs
    steps = max(steps, n_steps)
    batches = [b for e in range(steps // n_steps + 1)
               for b in trainer.horizon_epoch(sets, n_steps, torch.Generator().manual_seed(e))]
    seqs_u = [torch.as_tensor(q.u, dtype=model.cfg.torch_dtype) for q in seqs]
    opt = trainer._optimizers(model, "noise", preset, gt_log_var)["noise"]
    net_dtype = None if reference else trainer.TrainKernels().torch_net_dtype
    t_wall, t_cpu = w_stage / train_steps * steps, c_stage / train_steps * steps
    for i, b in enumerate(batches[:steps + 1]):
        w0, c0 = time.perf_counter(), time.process_time()
        loss = trainer.horizon_step(model, sets, b, seqs_u, gt_log_var, opt, net_dtype)
        if i:  # the first step warms up
            t_wall += time.perf_counter() - w0
            t_cpu += time.process_time() - c0
    # samples through the loss in the last timed step
    samples = sum(len(x) * trainer.horizon_samples(seqs, s.horizon_s)
                  for s, x in zip(sets, batches[steps]))
    return samples, t_wall / steps, t_cpu / steps, loss, train_steps


def measure(seqs: list, preset, model, steps: int, threads: list[int]) -> list[StageTiming]:
    import torch

    from lbdu_gtsam.training import trainer

    rows = []
    reference = reference_form(model)

    def run(stage, name, kernels, n_threads, competitor):
        torch.set_num_threads(n_threads)
        ref = name == "reference"
        m = reference if ref else model
        timing = (time_horizons(m, seqs, preset, ref, steps) if stage == HORIZONS
                  else time_stage(m, seqs, stage, preset, kernels, steps))
        rows.append(StageTiming(stage, name, n_threads, competitor, *timing, os.getloadavg()[0]))
    stages = (*trainer.STAGES, *((HORIZONS,) if preset.noise_horizons_s else ()))
    for stage in stages:
        run(stage, "reference", trainer.REFERENCE_KERNELS, 1, False)
        run(stage, "default", trainer.TrainKernels(), 1, False)
    stop = mp.Event()
    for competitor in (False, True):
        proc = None
        if competitor:
            proc = mp.Process(target=_busy, args=(stop,), daemon=True)
            proc.start()
        try:
            for n_threads in threads:
                if n_threads == 1 and not competitor:
                    continue  # measured above
                for stage in stages:
                    run(stage, "default", trainer.TrainKernels(), n_threads, competitor)
        finally:
            if proc is not None:
                stop.set()
                proc.join()
    return rows


def trained_stages(rows: list[StageTiming]) -> set[str]:
    """The stages a training of the bench's preset runs: its stage 3 is the multi-horizon
    NLL when the rows have one, else the paper's window NLL."""
    has_horizons = any(r.stage == HORIZONS for r in rows)
    return {"gyro", "accel", HORIZONS if has_horizons else "noise"}


def weighted(rows: list[StageTiming], ref: dict[str, StageTiming]) -> tuple[float, float]:
    """Ratios (by wall, by CPU) of the reference's time for the training steps of the
    stages the preset trains (:func:`trained_stages`) to that of ``rows`` (one per
    stage), each stage weighted by its steps."""
    def total(rs, attr):
        return sum(r.train_steps * getattr(r, attr) for r in rs)
    rows = [r for r in rows if r.stage in trained_stages(rows)]
    base = [ref[r.stage] for r in rows]
    return total(base, "wall_s") / total(rows, "wall_s"), total(base, "cpu_s") / total(rows, "cpu_s")


def _print(rows: list[StageTiming], header: str) -> None:
    print(header)
    print(f"{'stage':8} {'kernels':10} {'thr':>3} {'compete':>7} {'samples/s':>10} "
          f"{'per CPU-s':>10} {'x ref wall':>10} {'x ref CPU':>9} {'loss rel diff':>13} "
          f"{'load':>5}")
    ref = {r.stage: r for r in rows if r.kernels == "reference"}
    groups: dict[tuple, list[StageTiming]] = {}
    for r in rows:
        b = ref[r.stage]
        groups.setdefault((r.kernels, r.threads, r.competitor), []).append(r)
        print(f"{r.stage:8} {r.kernels:10} {r.threads:3d} {'yes' if r.competitor else 'no':>7} "
              f"{r.samples_per_s:10.0f} {r.samples_per_cpu_s:10.0f} "
              f"{b.wall_s / r.wall_s:10.2f} {b.cpu_s / r.cpu_s:9.2f} "
              f"{abs(r.loss - b.loss) / abs(b.loss):13.2e} {r.load:5.1f}")
    trained = trained_stages(rows)
    steps = ", ".join(f"{r.stage} {r.train_steps}" for r in rows
                      if r.kernels == "reference" and r.stage in trained)
    print(f"weighted by the steps of training ({steps}):")
    for (kernels, threads, competitor), rs in groups.items():
        if kernels != "reference":
            wall, cpu = weighted(rs, ref)
            print(f"  {kernels} {threads} thread(s){', competitor' if competitor else ''}: "
                  f"x ref wall {wall:.2f}, x ref CPU {cpu:.2f}")


def bench_train(args: argparse.Namespace) -> int:
    from lbdu_gtsam.training import trainer

    preset = trainer.PRESETS[args.preset]
    seqs = _train_split(args)
    model = _model(seqs, preset, args.model)
    load0 = os.getloadavg()[0]
    rows = measure(seqs, preset, model, args.steps, [1, 2])
    if args.json:
        print(json.dumps([{**r.__dict__, "samples_per_s": r.samples_per_s,
                           "samples_per_cpu_s": r.samples_per_cpu_s} for r in rows], indent=2))
        return 0
    _print(rows, f"preset {args.preset} (width {preset.width}, noise_stride "
           f"{model.cfg.noise_stride}), EuRoC train split ({', '.join(q.name for q in seqs)}), "
           f"{args.steps} steps per row (stage 3: at least one epoch), load average "
           f"{load0:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return 0
