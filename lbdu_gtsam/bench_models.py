"""``lbdu bench models``: per-sample inference costs of the learned IMU models.

Shapes, not data, set these costs, so it runs on synthetic IMU streams (with
``--model`` the per-sample costs use that model's weights and width).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _synthetic(n: int, seed: int = 0):
    from lbdu_gtsam import so3
    from lbdu_gtsam.training.data import TrainSeq
    from lbdu_gtsam.imu_model import imu_inputs
    from lbdu_gtsam.types import ImuSamples

    r = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 5_000_000
    u = np.c_[0.3 * r.normal(size=(n, 3)), r.normal(size=(n, 3)) + [0, 0, 9.81]]
    R = np.tile(np.eye(3), (n, 1, 1)) @ so3.exp(np.array([0.1, 0.2, 0.3]))
    q = TrainSeq("synthetic", t_ns, u, imu_inputs(ImuSamples(t_ns, u[:, :3], u[:, 3:])),
                 np.full(n - 1, 0.005), R, np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(6), True)
    return q


def _timeit(fn, reps: int) -> float:
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def bench_models(args: argparse.Namespace) -> int:
    """Per-IMU-sample inference cost: raw path, numpy ODE step, torch ODE step, noise net."""
    import torch

    from lbdu_gtsam.imu_model import LearnedBiasDynamics, RandomWalkBias, imu_inputs, learned_noise_psd
    from lbdu_gtsam.models import ImuModel, ModelConfig, bias_jacobian
    from lbdu_gtsam.training.trainer import PRESETS
    from lbdu_gtsam.types import ImuSamples

    torch.set_num_threads(1)  # an estimator's per-sample calls run on one thread
    if args.model:
        from lbdu_gtsam.model_dir import load_model
        model = load_model(args.model)
    else:
        pre = PRESETS["cpu-quick"]
        torch.manual_seed(0)
        model = ImuModel(ModelConfig(width=pre.width, noise_hidden=pre.noise_hidden,
                                     in_std=[0.3] * 3 + [1.0] * 3 + [50.0] * 6)).eval()
        with torch.no_grad():  # untrained last layers are zero; time a non-trivial field
            for p in model.bias.parameters():
                p.add_(0.1 * torch.randn_like(p))
    q = _synthetic(20_000)
    imu = ImuSamples(q.t_ns, q.u[:, :3], q.u[:, 3:])
    dyn, raw = LearnedBiasDynamics(model, imu), RandomWalkBias()
    b = np.r_[0.0, 0.02, 0.08, 0.0, 0.1, 0.0]
    s = torch.as_tensor(imu_inputs(imu), dtype=model.cfg.torch_dtype)
    bt = torch.as_tensor(b, dtype=model.cfg.torch_dtype)
    ks = iter(range(10**9))
    reps = 2000

    def torch_step():
        k = next(ks) % 20_000
        with torch.no_grad():
            model.bias(bt, s[k])

    def torch_step_jac():
        k = next(ks) % 20_000
        bias_jacobian(model.bias, bt, s[k])
    n_noise = 20_000
    rows = [
        ("raw (random walk) step", _timeit(lambda: raw.step(next(ks) % 20_000, b, 0.005), reps)),
        ("learned ODE step, numpy (+df/db)", _timeit(lambda: dyn.step(next(ks) % 20_000, b, 0.005), reps)),
        ("learned ODE rate, numpy (no jac)", _timeit(lambda: dyn.rate(next(ks) % 20_000, b, False), reps)),
        ("learned ODE rate, torch", _timeit(torch_step, reps)),
        ("learned ODE df/db, torch jacrev", _timeit(torch_step_jac, 200)),
        ("uncertainty net, per sample (bind)", _timeit(lambda: learned_noise_psd(model, imu), 1) / n_noise),
    ]
    base = rows[0][1]
    if args.json:
        print(json.dumps([{"what": w, "us_per_sample": t * 1e6, "vs_raw": t / base} for w, t in rows],
                         indent=2))
        return 0
    print(f"model width {model.cfg.width}, noise hidden {model.cfg.noise_hidden}, "
          f"{model.cfg.dtype}; 1 torch thread")
    print(f"{'per IMU sample':38} {'us':>9} {'vs raw':>9}")
    for w, t in rows:
        print(f"{w:38} {t * 1e6:9.2f} {t / base:9.1f}")
    return 0
