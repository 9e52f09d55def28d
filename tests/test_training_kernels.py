"""Training's batched kernels against the sample-by-sample float64 reference: the
Picard rollout and its gradients, the prefix-product preintegration, float32 nets."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from lbdu_gtsam.imu_model import LearnedBiasDynamics, imu_inputs
from lbdu_gtsam.choices import RolloutScheme
from lbdu_gtsam.models import BiasHalf, ImuModel, ModelConfig, RolloutKernels
from lbdu_gtsam.preintegration import preintegrate, preintegrate_sequential, prefix_products
from lbdu_gtsam.training import trainer
from lbdu_gtsam.training.data import TrainSeq
from lbdu_gtsam.types import EUROC_NOISE, ImuSamples

torch.set_num_threads(1)
T = torch.float64
SEQUENTIAL = RolloutKernels(RolloutScheme.SEQUENTIAL)


def _imu(n: int, seed: int = 0) -> ImuSamples:
    r = np.random.default_rng(seed)
    t_ns = np.cumsum(r.integers(4_900_000, 5_100_000, n)).astype(np.int64)
    tk = t_ns * 1e-9
    w = np.c_[np.sin(1.3 * tk), 0.6 * np.cos(0.7 * tk), 0.5 * np.sin(2.1 * tk)] + 0.05 * r.normal(size=(n, 3))
    a = np.c_[np.sin(0.9 * tk), np.cos(1.7 * tk), 0.5 * np.sin(tk)] + [0, 0, 9.81] + 0.1 * r.normal(size=(n, 3))
    return ImuSamples(t_ns, w, a)


def _model(rate_scale=(1e-3, 1e-2)) -> ImuModel:
    """A field 100x the physical rates (as if trained far), so the rollout moves."""
    torch.manual_seed(0)
    m = ImuModel(ModelConfig(width=16, in_std=[0.5] * 3 + [1.0] * 3 + [5.0] * 6,
                             noise_hidden=8, rate_scale=rate_scale))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return m


def _inputs(n: int, batch: int = 3):
    imu = _imu(n * batch)
    s = torch.as_tensor(imu_inputs(imu)).view(batch, n, 12)
    dt = torch.as_tensor(np.r_[np.diff(imu.t_ns), 5_000_000] * 1e-9).view(batch, n)
    b0 = torch.tensor([[0.01, -0.02, 0.03, 0.1, -0.05, 0.2]], dtype=T).expand(batch, 6)
    return s, dt, b0


@pytest.mark.parametrize("half", list(BiasHalf))
def test_picard_rollout_equals_euler_and_its_gradient(half):
    m, (s, dt, b0) = _model(), _inputs(1000)  # 5 s windows, as stage 1
    zs, cols = m.bias.normalize(s), slice(3 * half, 3 * half + 3)
    mlp = m.bias.f_g if half is BiasHalf.GYRO else m.bias.f_a

    def run(kernels):
        b, f = m.bias.rollout_half(half, b0[:, cols], zs, dt, kernels)
        loss = (b ** 2).sum() + 1e3 * (f ** 2).sum()
        return b.detach(), f.detach(), torch.autograd.grad(loss, list(mlp.parameters()))
    b_ref, f_ref, g_ref = run(SEQUENTIAL)
    b, f, g = run(RolloutKernels())
    assert (b_ref[:, -1] - b0[:, cols]).abs().max() > 1e-4   # the bias really moves
    torch.testing.assert_close(b, b_ref, rtol=0, atol=1e-15)
    torch.testing.assert_close(f, f_ref, rtol=0, atol=1e-12 * float(f_ref.abs().max()))
    # 2 gradient-carrying iterations: error ~ (|df/db| T)^2, here with 100x the
    # physical rates over 5 s
    for x, y in zip(g, g_ref):
        assert float((x - y).norm()) <= 1e-4 * float(y.norm())
    # float32 networks: the float32 round-off of the rates, sums kept in float64
    b32, _, _ = run(RolloutKernels(net_dtype="float32"))
    assert float((b32 - b_ref).abs().max()) < 1e-6 * float((b_ref - b0[:, None, cols]).abs().max())


def test_picard_falls_back_to_the_loop_when_not_converged():
    m, (s, dt, b0) = _model(), _inputs(200)
    zs = m.bias.normalize(s)
    b_ref, _ = m.bias.rollout_half(BiasHalf.GYRO, b0[:, :3], zs, dt, SEQUENTIAL)
    b, _ = m.bias.rollout_half(BiasHalf.GYRO, b0[:, :3], zs, dt, RolloutKernels(max_iters=1))
    assert torch.equal(b, b_ref)


def test_whole_sequence_reroll_equals_the_estimators_numpy_path():
    m, imu = _model(), _imu(6000)  # 30 s
    u = np.c_[imu.gyro_radps, imu.accel_mps2]
    q = TrainSeq("s", imu.t_ns, u, imu_inputs(imu), np.diff(imu.t_ns) * 1e-9,
                 np.zeros((len(u), 3, 3)), np.zeros((len(u), 3)), np.zeros((len(u), 3)), "tumvi", True)
    m.cfg.ode_input = "raw"
    (exact,) = trainer.rolled_bias(m, [q], kernels=RolloutKernels())
    numpy_traj = LearnedBiasDynamics(m, imu).trajectory(np.zeros(6))
    assert np.abs(numpy_traj[-1]).max() > 1e-3
    np.testing.assert_allclose(exact, numpy_traj, rtol=0, atol=1e-14)
    (fast,) = trainer.rolled_bias(m, [q])  # float32 networks: their round-off only
    assert np.abs(fast - numpy_traj).max() < 1e-6 * np.abs(numpy_traj).max()
    # one half re-rolled, the other copied from a previous re-roll
    (acc_only,) = trainer.rolled_bias(m, [q], (BiasHalf.ACCEL,), [np.zeros_like(fast)])
    assert np.array_equal(acc_only[:, 3:], fast[:, 3:]) and not acc_only[:, :3].any()


def test_prefix_products_and_scanned_preintegration_equal_the_recursion():
    g = torch.Generator().manual_seed(1)
    M = torch.linalg.matrix_exp(0.1 * torch.randn(2, 37, 3, 3, generator=g, dtype=T))
    P = prefix_products(M)
    acc = torch.eye(3, dtype=T).expand(2, 3, 3)
    for k in range(37):
        acc = acc @ M[:, k]
        torch.testing.assert_close(P[:, k], acc, rtol=0, atol=1e-14)
    w = 0.5 * torch.randn(4, 1000, 3, generator=g, dtype=T)
    a = torch.randn(4, 1000, 3, generator=g, dtype=T) + torch.tensor([0, 0, 9.81], dtype=T)
    dt = torch.full((4, 1000), 0.005, dtype=T)
    psd = torch.rand(2, 4, 1000, 6, generator=g, dtype=T) * 1e-4
    cov0 = torch.diag(torch.rand(9, generator=g, dtype=T)) * 1e-6
    ref, fast = preintegrate_sequential(w, a, dt, psd, cov0), preintegrate(w, a, dt, psd, cov0)
    for name in ("dR", "dv", "dp", "t"):
        x, y = getattr(fast, name), getattr(ref, name)
        torch.testing.assert_close(x, y, rtol=0, atol=1e-12 * max(1.0, float(y.abs().max())))
    torch.testing.assert_close(fast.cov, ref.cov, rtol=1e-10, atol=1e-10 * float(ref.cov.abs().max()))


def _train_seq(n: int = 4000) -> TrainSeq:
    """IMU and a GT that is its exact integration plus a small bias: losses are finite
    and non-trivial, as on real data."""
    from lbdu_gtsam.preintegration import predict

    imu = _imu(n, seed=3)
    u = np.c_[imu.gyro_radps, imu.accel_mps2]
    dt = np.diff(imu.t_ns) * 1e-9
    true = torch.as_tensor(u[:-1] - [0.002, -0.001, 0.003, 0.02, 0.0, -0.03])
    R, v, p = predict(torch.eye(3, dtype=T), torch.zeros(3, dtype=T), torch.zeros(3, dtype=T),
                      preintegrate(true[:, :3], true[:, 3:], torch.as_tensor(dt)))
    return TrainSeq("synthetic", imu.t_ns, u, imu_inputs(imu), dt, R.numpy(), v.numpy(),
                    p.numpy(), "sim", True)


@pytest.mark.parametrize("stage", trainer.STAGES)
def test_default_kernels_give_the_reference_loss_and_gradient(stage):
    q = _train_seq()
    # the paper's stage-3 loss (the kernels under test; cpu-quick's own is multi-horizon)
    pre = replace(trainer.PRESETS["cpu-quick"], gyro_window=400, noise_horizons_s=())
    model = trainer.new_model([q], pre, EUROC_NOISE, "sim", "raw")
    with torch.no_grad():
        for p in [*model.bias.f_g.out.parameters(), *model.bias.f_a.out.parameters(),
                  *model.noise.d_g[2].parameters(), *model.noise.d_a[2].parameters()]:
            p.add_(0.3 * torch.randn_like(p))
    n, L, per, _ = trainer.stage_shape(stage, pre)
    ch = trainer.make_chunks([q], L, n, T)
    (traj,) = trainer.rolled_bias(model, [q])
    b_start = torch.as_tensor(traj[ch.k0])
    idx, seqs_u = torch.arange(min(per, len(ch.seq))), [torch.as_tensor(q.u)]
    opts = trainer._optimizers(model, stage, pre)
    (params,) = [o.param_groups[0]["params"] for o in opts.values()]

    def loss_and_grad(kernels, b_frozen):
        ls = trainer._stage_step(model, stage, pre, ch, idx, b_start[idx], seqs_u,
                                 b_frozen=b_frozen, kernels=kernels)
        (loss,) = ls.values()
        return float(loss.detach()), torch.autograd.grad(loss, params)
    ref, g_ref = loss_and_grad(trainer.REFERENCE_KERNELS, None)
    frozen = trainer.frozen_bias(model, stage, ch.s, ch.dt, b_start)[idx]
    fast, g = loss_and_grad(trainer.TrainKernels(), frozen)
    assert abs(fast - ref) <= 1e-5 * abs(ref)
    for x, y in zip(g, g_ref):
        assert float((x - y).norm()) <= 1e-4 * float(y.norm())


def _stage3(stride: int):
    """A stage-3 setup on the synthetic sequence with a non-trivial uncertainty net."""
    q = _train_seq(1200)
    pre = replace(trainer.PRESETS["cpu-quick"], noise_stride=stride, noise_horizons_s=())
    model = trainer.new_model([q], pre, EUROC_NOISE, "sim", "raw")
    torch.manual_seed(2)
    with torch.no_grad():
        for p in model.noise.parameters():
            p.add_(0.3 * torch.randn_like(p))
    n, L, _, _ = trainer.stage_shape("noise", pre)
    ch = trainer.make_chunks([q], L, n, T)
    (traj,) = trainer.rolled_bias(model, [q])
    b_start = torch.as_tensor(traj[ch.k0])
    return q, pre, model, ch, b_start, trainer.frozen_bias(model, "noise", ch.s, ch.dt, b_start)


@pytest.mark.parametrize("scheme", ["midpoint", "zoh"])
@pytest.mark.parametrize("stride", [1, 3, 8])
def test_noise_maps_give_the_propagated_nll_and_gradient(stride, scheme):
    """The per-stage maps (residuals, variances linear in the densities) against the NLL
    propagated with gradient each step, under each integration scheme (the midpoint
    rule's steps mix two samples' densities, possibly of two blocks); stride 3 leaves
    chunks with ragged last blocks."""
    from lbdu_gtsam.choices import Integration
    from lbdu_gtsam.training import noise_maps

    q, pre, model, ch, b_start, frozen = _stage3(stride)
    model.cfg.integration = Integration(scheme)
    idx, seqs_u = torch.arange(5, len(ch.seq)), [torch.as_tensor(q.u)]
    params = list(model.noise.parameters())
    lv = torch.tensor(trainer.GT_LOG_VAR0, dtype=T) + torch.linspace(-1, 1, 9, dtype=T)
    lv.requires_grad_(True)
    kernels = trainer.TrainKernels(net_dtype=None)

    def loss_and_grad(maps):
        loss = trainer._stage_step(model, "noise", pre, ch, idx, b_start[idx], seqs_u, lv,
                                   frozen[idx], kernels, maps)["noise"]
        return float(loss.detach()), torch.autograd.grad(loss, [*params, lv])
    ref, g_ref = loss_and_grad(None)
    corrected = model.ode_measurements(ch.u) - frozen
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-6)):
        maps = noise_maps.build_maps(model.noise, ch.k0, corrected, ch.dt, ch.R, ch.v, ch.p,
                                     model.cfg.integration, dtype, group=5)
        got, g = loss_and_grad(maps)
        assert abs(got - ref) <= tol * abs(ref)
        for x, y in zip(g, g_ref):
            assert float((x - y).norm()) <= 10 * tol * float(y.norm())


def test_training_sees_the_densities_the_estimators_bind():
    """Stage 3's gathered anchors equal the whole-sequence evaluation that
    ``learned_noise_psd`` binds, at every sample of every chunk."""
    q, _, model, ch, _, _ = _stage3(3)
    u = torch.as_tensor(q.u)
    k = torch.as_tensor(ch.k0)[:, None] + torch.arange(ch.u.shape[1])
    with torch.no_grad():
        got = trainer.noise_log_psd(model, [u], ch.seq, k)
        whole = model.noise(u)
    torch.testing.assert_close(got, whole[k], rtol=0, atol=1e-12)
    assert float((whole[1:] - whole[:-1]).abs().max()) > 1e-3  # the net is not constant
