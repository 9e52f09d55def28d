"""Training: window residual bookkeeping, stage losses, exact resume on a slice of real data."""

import json
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from lbdu_gtsam import so3, torch_so3
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.preintegration import predict, preintegrate
from lbdu_gtsam.training import losses
from lbdu_gtsam.training.data import prepare
from lbdu_gtsam.training.splits import split
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.training.data import TrainSeq, initial_bias
from lbdu_gtsam.model_dir import load_model, read_meta
from lbdu_gtsam.integration import interval_inputs
from lbdu_gtsam.training.trainer import (GT_LOG_VAR0, PRESETS, fit_linear, make_chunks, stage_shape,
                                        step_inputs, train)

torch.set_num_threads(1)
T = torch.float64


def _synthetic(L=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = 0.3 * torch.randn(2, L, 3, generator=g, dtype=T)
    a = torch.randn(2, L, 3, generator=g, dtype=T) + torch.tensor([0, 0, 9.81], dtype=T)
    dt = torch.full((2, L), 0.005, dtype=T)
    R0 = torch.as_tensor(so3.exp(np.array([[0.1, 0.2, 0.3], [-1.0, 0.5, 2.0]])), dtype=T)
    R, v, p = predict(R0, torch.ones(2, 3, dtype=T), torch.zeros(2, 3, dtype=T),
                      preintegrate(w, a, dt))
    return w, a, dt, R, v, p


def test_window_residuals_zero_on_consistent_data_and_bias_signature():
    w, a, dt, R, v, p = _synthetic()
    e_R, e_v, e_p, _ = losses.window_residuals(w, a, dt, R, v, p, 16)
    assert e_R.shape == (4, 16, 3)
    for e in (e_R, e_v, e_p):
        assert e.abs().max() < 1e-12
    # a gyro offset d integrates to e_R,k ~ d t_k; an accel offset c to e_v ~ R_i^T(R c) t ~ c t
    d = torch.tensor([1e-4, -2e-4, 3e-4], dtype=T)
    e_R, _, _, _ = losses.window_residuals(w + d, a, dt, R, v, p, 16)
    t = 0.005 * torch.arange(1, 17, dtype=T)
    torch.testing.assert_close(e_R[0], d * t[:, None], rtol=0.05, atol=1e-9)
    c = torch.tensor([0.01, 0.0, -0.02], dtype=T)
    _, e_v, e_p, _ = losses.window_residuals(w, a + c, dt, R, v, p, 16)
    assert torch.allclose(e_v[0, -1], c * 0.08, rtol=0.05, atol=2e-5)
    assert losses.velocity_position_loss(e_v, e_p).min() > 0


def test_nll_gradient_reaches_noise_densities():
    w, a, dt, R, v, p = _synthetic()
    log_psd = torch.full((2, 32, 6), -25.0, dtype=T, requires_grad=True)
    e_R, e_v, e_p, var = losses.window_residuals(w + 1e-3, a + 0.05, dt, R, v, p, 16,
                                                 torch.exp(log_psd))
    loss = losses.nll_loss(e_R, e_v, e_p, var).mean()
    loss.backward()
    # residuals far above the predicted noise: the loss wants larger densities
    assert (log_psd.grad.sum((0, 1)) < 0).all()


def test_decoupled_nll_keeps_velocity_errors_out_of_gyro_noise():
    """Accel offset only: e_R = 0, e_v, e_p large. The decoupled loss must give the gyro
    densities the gradient of the rotation NLL alone, and the accel densities that of
    the paper's full NLL; the full NLL would raise the gyro noise to explain e_v."""
    w, a, dt, R, v, p = _synthetic()

    def grads(loss_of):
        log_psd = torch.full((2, 32, 6), -12.0, dtype=T, requires_grad=True)
        e_R, e_v, e_p, var = losses.window_residuals(w, a + 0.2, dt, R, v, p, 16,
                                                     losses.decoupled_psd(torch.exp(log_psd)))
        loss_of(e_R, e_v, e_p, var).mean().backward()
        return log_psd.grad.sum((0, 1))

    dec = grads(losses.decoupled_nll_loss)
    full = grads(lambda e_R, e_v, e_p, var: losses.nll_loss(e_R, e_v, e_p, var[0]))
    rot = grads(lambda e_R, e_v, e_p, var: 0.5 * (e_R.pow(2) / var[0, ..., :3]
                                                  + torch.log(var[0, ..., :3])).sum(-1).mean(-1))
    torch.testing.assert_close(dec[:3], rot[:3])
    torch.testing.assert_close(dec[3:], full[3:])
    assert (dec[:3] > 0).all() and (full[:3] < 0).any()  # e_R = 0: only the full NLL inflates it


def test_start_state_covariance_is_carried_as_the_residuals_see_it():
    """``cov0`` of the GT start error [phi, v, p] propagates to J C0 J^T, J the exact
    Jacobian of the window residuals w.r.t. a perturbation of the start state."""
    w, a, dt, R, v, p = _synthetic(L=16)
    sig2 = torch.tensor([1.0, 2.0, 3.0, 0.5, 1.5, 2.5, 0.7, 0.2, 1.1], dtype=T)

    def residuals(d):
        R0 = R[:, 0] @ torch_so3.exp(d[:3])
        v0 = v[:, 0] + (R[:, 0] @ d[3:6, None])[..., 0]
        p0 = p[:, 0] + (R[:, 0] @ d[6:, None])[..., 0]
        e = losses.window_residuals(w, a, dt, torch.cat([R0[:, None], R[:, 1:]], 1),
                                    torch.cat([v0[:, None], v[:, 1:]], 1),
                                    torch.cat([p0[:, None], p[:, 1:]], 1), 16)[:3]
        return torch.cat(e, -1)  # (2, 16, 9)

    J = torch.func.jacfwd(residuals)(torch.zeros(9, dtype=T))  # (2, 16, 9, 9)
    pre = preintegrate(w, a, dt, torch.zeros(2, 16, 6, dtype=T), torch.diag(sig2))
    torch.testing.assert_close(pre.cov[:, 1:], J @ torch.diag(sig2) @ J.transpose(-1, -2))
    # the floor adds the end-state error on the diagonal of every sample
    glv = torch.log(sig2)
    _, _, _, var = losses.window_residuals(w, a, dt, R, v, p, 16, torch.zeros(2, 16, 6, dtype=T), glv)
    torch.testing.assert_close(var, torch.diagonal(pre.cov[:, 1:], dim1=-2, dim2=-1) + sig2)


@pytest.fixture(scope="module")
def tiny(euroc_root):
    seq = load_sequence(euroc_root / "V1_02_medium")
    k0 = int(np.searchsorted(seq.imu.t_ns, seq.gt.t_ns[0]))
    seq = replace(seq, imu=seq.imu.slice(0, k0 + 800))  # GT covers the last 4 s
    return [prepare(seq)]


def test_initial_bias_rule_and_chunks(tiny, euroc_root):
    q = tiny[0]
    b0 = initial_bias(q.imu, q.dataset)
    np.testing.assert_allclose(b0[:3], q.u[:200, :3].mean(0))  # first 1 s at 200 Hz
    assert np.all(b0[3:] == 0)
    assert np.all(initial_bias(q.imu, "tumvi") == 0)  # starts in motion: no static estimate
    ch = make_chunks(tiny, 160, 16, T)
    # GT covers samples >= 200; the first fully covered 16-window starts at 208, the last
    # at 800 + 144 (chunks start at 0, 160, .., 800; the one at 0 has none): 47 windows.
    assert list(ch.k0) == [160, 320, 480, 640, 800] and ch.valid.sum() == 47
    assert split("euroc", "train") == ["MH_03_medium", "MH_05_difficult", "V1_02_medium", "V2_01_easy"]


def test_resume_continues_exactly(tiny, tmp_path):
    from lbdu_gtsam.types import EUROC_NOISE

    # 80-sample stage-1 windows: GT covers only 4 s of the slice
    pre = replace(PRESETS["cpu-quick"], width=8, epochs=2, batch=20, noise_epochs=1,
                  noise_batch=4, noise_hidden=4, gyro_window=80, gyro_batch=4)
    kw = dict(stages=["gyro", "accel", "noise"], preset=pre, noise=EUROC_NOISE, dataset="euroc",
              seed=3, progress=False)
    straight = train(tiny, tmp_path / "a", **kw)
    train(tiny, tmp_path / "b", stop_after_epochs=3, **kw)  # interrupted inside stage 2
    resumed = train(tiny, tmp_path / "b", resume=True, **kw)
    sa, sb = straight.state_dict(), resumed.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    # training changed what each stage owns
    fresh = train(tiny, tmp_path / "c", **{**kw, "stages": []})
    for name in ("bias.f_g.out.weight", "bias.f_a.out.weight", "linear.c_g", "noise.d_g.2.weight"):
        assert not torch.equal(sa[name], fresh.state_dict()[name]), name
    assert (tmp_path / "a/config.json").is_file() and (tmp_path / "a/state_dict.pt").is_file()
    # the GT floor is a training parameter: resumed exactly, reported, not in the IMU model
    ca, cb = (torch.load(tmp_path / d / "checkpoint.pt", weights_only=True) for d in "ab")
    assert torch.equal(ca["gt_log_var"], cb["gt_log_var"])
    assert not torch.equal(ca["gt_log_var"], torch.tensor(GT_LOG_VAR0, dtype=T))
    assert set(load_model(tmp_path / "a").state_dict()) == set(fresh.state_dict())
    sigma = read_meta(tmp_path / "a")["gt_noise_sigma"]
    np.testing.assert_allclose(np.r_[sigma["phi"], sigma["v"], sigma["p"]],
                               np.exp(0.5 * ca["gt_log_var"].numpy()))
    # noise stage alone on top of a trained model's bias stages
    only = train(tiny, tmp_path / "d", **{**kw, "stages": ["noise"]}, init=tmp_path / "a")
    so = only.state_dict()
    for name in (k for k in sa if k.startswith(("bias.", "linear."))):
        assert torch.equal(sa[name], so[name]), name
    assert not torch.equal(so["noise.d_g.2.weight"], fresh.state_dict()["noise.d_g.2.weight"])


def test_stage_shapes():
    q = PRESETS["cpu-quick"]
    assert stage_shape("gyro", q) == (1000, 1000, 8, q.epochs)  # one 5 s window per chunk
    assert stage_shape("accel", q) == (16, 160, 20, q.epochs)
    assert stage_shape("noise", q) == (40, 40, 64, q.noise_epochs)
    p = PRESETS["paper"]
    assert stage_shape("gyro", p) == stage_shape("accel", p) == (16, 160, 100, 1600)


@pytest.mark.parametrize("scheme", ["zoh", "midpoint"])
def test_fit_linear_recovers_planted_calibration(scheme):
    """GT from true rates and specific forces integrated by ``scheme``; the IMU reads
    ``A^-1 (x - c)``: the Gauss-Newton fit under a model of that scheme must return
    ``A, c`` (rotation: nonlinear, accel: exact), so training integrates by its scheme."""
    n, r = 1201, np.random.default_rng(1)
    dt = 0.005
    tk = np.arange(n) * dt
    w = np.c_[0.8 * np.sin(1.3 * tk), 0.6 * np.cos(0.7 * tk + 1), 0.5 * np.sin(2.1 * tk + 2)]
    a = np.c_[np.sin(0.9 * tk), np.cos(1.7 * tk), 0.5 * np.sin(0.5 * tk)] + [0, 0, 9.81]
    T0 = torch.float64
    steps = torch.full((n - 1,), dt, dtype=T0)
    ws, as_ = interval_inputs(torch.as_tensor(w), torch.as_tensor(a), steps, scheme)
    R, v, p = predict(torch.eye(3, dtype=T0), torch.zeros(3, dtype=T0), torch.zeros(3, dtype=T0),
                      preintegrate(ws, as_, steps))
    A_g = np.eye(3) + 0.01 * r.normal(size=(3, 3))
    c_g = np.array([0.003, -0.02, 0.07])
    A_a = np.eye(3) + 0.02 * r.normal(size=(3, 3))
    c_a = np.array([0.1, -0.2, 0.05])
    u = np.c_[(w - c_g) @ np.linalg.inv(A_g).T, (a - c_a) @ np.linalg.inv(A_a).T]
    t_ns = (np.arange(n) * 5_000_000).astype(np.int64)
    q = TrainSeq("planted", t_ns, u, np.zeros((n, 12)), np.full(n - 1, dt), R.numpy(),
                 v.numpy(), p.numpy(), "sim", True)
    model = ImuModel(ModelConfig(integration=scheme))
    fit_linear(model, "gyro", make_chunks([q], 400, 400, T0), 400)
    lin = model.linear
    np.testing.assert_allclose(lin.A_g.detach().numpy(), A_g, atol=1e-7)
    np.testing.assert_allclose(lin.c_g.detach().numpy(), c_g, atol=1e-8)
    fit_linear(model, "accel", make_chunks([q], 160, 16, T0), 16)
    np.testing.assert_allclose(lin.A_a.detach().numpy(), A_a, atol=1e-7)
    np.testing.assert_allclose(lin.c_a.detach().numpy(), c_a, atol=1e-6)


SEG_S, SEG_N = 2.0, 400  # test bias segments: 2 s of 200 Hz samples


def _planted_bias_steps(A_g, c_g, A_a, c_a):
    """Three 2 s segments whose mean rate and specific force change from one to the next;
    the IMU reads ``A^-1 (x - c_s)``, ``c_s`` (3, 3) the offset of segment s. GT from the
    true values, as in the test above."""
    n, dt = 3 * SEG_N + 1, 0.005
    tk = np.arange(n) * dt
    s = np.minimum(np.arange(n) // SEG_N, 2)
    w = (np.array([[0.4, -0.3, 0.8], [-0.5, 0.6, -0.7], [0.2, 0.5, 0.9]])[s]
         + 0.3 * np.c_[np.sin(1.3 * tk), np.cos(2.7 * tk + 1), np.sin(2.1 * tk + 2)])
    a = (np.array([[1.0, -0.5, 9.0], [-1.5, 1.0, 9.5], [0.5, 1.5, 8.5]])[s]
         + np.c_[np.sin(2.9 * tk), np.cos(3.7 * tk), 0.5 * np.sin(2.5 * tk)])
    R, v, p = predict(torch.eye(3, dtype=T), torch.zeros(3, dtype=T), torch.zeros(3, dtype=T),
                      preintegrate(torch.as_tensor(w[:-1]), torch.as_tensor(a[:-1]),
                                   torch.full((n - 1,), dt, dtype=T)))
    u = np.c_[np.einsum("ij,kj->ki", np.linalg.inv(A_g), w - c_g[s]),
              np.einsum("ij,kj->ki", np.linalg.inv(A_a), a - c_a[s])]
    t_ns = (np.arange(n) * 5_000_000).astype(np.int64)
    q = TrainSeq("steps", t_ns, u, np.zeros((n, 12)), np.full(n - 1, dt), R.numpy(), v.numpy(),
                 p.numpy(), "sim", True)
    return q, w, a


def _plain_fit(x_true, x_meas):
    """The fit without the nuisance: ``x = A x~ + c`` by least squares on every sample."""
    beta = np.linalg.lstsq(np.c_[x_meas, np.ones(len(x_meas))], x_true, rcond=None)[0]
    return beta[:3].T


def _best_constant(model, stage, ch, n, c):
    """Whether ``c`` minimizes the stage's masked squared residuals over one constant
    offset with ``A`` held: the sum rises for a step of 1e-4 along each axis."""
    lin = model.linear

    def cost(cc):
        w = ch.u[..., :3] @ lin.A_g.T + (cc if stage == "gyro" else lin.c_g)
        a = ch.u[..., 3:] @ lin.A_a.T + (cc if stage == "accel" else lin.c_a)
        w, a = step_inputs(torch.cat([w, a], -1), ch.dt, model.cfg.integration)
        e_R, e_v, e_p, _ = losses.window_residuals(w, a, ch.dt, ch.R, ch.v, ch.p, n)
        e = e_R if stage == "gyro" else torch.cat([e_v, e_p], -1)
        return float((e.pow(2).sum((1, 2)) * ch.valid).sum())

    c = torch.as_tensor(c, dtype=T)
    with torch.no_grad():
        return all(cost(c + d * e) > cost(c) for e in torch.eye(3, dtype=T) for d in (1e-4, -1e-4))


def test_fit_linear_with_segment_bias_recovers_the_gyro_calibration_a_plain_fit_misses():
    """Planted gyro scale (+0.4 / -0.5 / +1.0 %) and misalignment (2-5 mrad), and a gyro
    bias that steps by 2-7e-2 rad/s from segment to segment while the mean rate changes:
    least squares with one constant offset takes the steps as scale and misalignment
    (errors of 3e-2), the fit with one offset per segment returns ``A_g`` and each
    segment's offset; ``c_g`` is the best single constant with that ``A_g``. The data are
    integrated with the zero-order hold, so the fit is exact under that scheme (under
    the midpoint rule a step across a bias step mixes two offsets)."""
    A_g = np.array([[1.004, -0.003, 0.002], [0.003, 0.995, -0.005], [-0.002, 0.005, 1.01]])
    c_g = np.array([[0.01, -0.02, 0.03], [-0.02, 0.01, -0.03], [0.015, 0.02, 0.04]])
    q, w, _ = _planted_bias_steps(A_g, c_g, np.eye(3), np.zeros((3, 3)))
    assert np.abs(_plain_fit(w[:-1], q.u[:-1, :3]) - A_g).max() > 2e-2
    model = ImuModel(ModelConfig(integration="zoh"))  # the data's scheme
    ch = make_chunks([q], 100, 100, T)
    fit = fit_linear(model, "gyro", ch, 100, segment_s=SEG_S)
    np.testing.assert_allclose(model.linear.A_g.detach().numpy(), A_g, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fit.segments, [[0, 0], [0, 1], [0, 2]])
    np.testing.assert_allclose(fit.segment_c, c_g, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fit.c, model.linear.c_g.detach().numpy(), rtol=0, atol=0)
    assert _best_constant(model, "gyro", ch, 100, fit.c)


def test_fit_linear_with_segment_bias_recovers_the_accel_calibration_a_plain_fit_misses():
    """The same for the accel part (scale 1-2 %, misalignment 3-6 mrad, offsets stepping by
    0.1-0.3 m/s^2), with a GT gap over the middle segment: it has no valid window, so no
    offset, and ``c_a`` is the window-weighted mean of the other two."""
    A_a = np.array([[1.01, 0.004, -0.003], [-0.004, 0.99, 0.006], [0.003, -0.006, 1.02]])
    c_a = np.array([[0.1, -0.2, 0.05], [-0.1, 0.1, -0.15], [0.2, 0.05, 0.1]])
    c_g = np.tile([0.01, -0.02, 0.03], (3, 1))  # constant: the accel stage holds c_g
    q, _, a = _planted_bias_steps(np.eye(3), c_g, A_a, c_a)
    assert np.abs(_plain_fit(a[:-1], q.u[:-1, 3:]) - A_a).max() > 5e-2
    gap = slice(SEG_N + 5, 2 * SEG_N - 5)
    q.R_WB[gap], q.v_WB[gap], q.p_WB[gap] = np.nan, np.nan, np.nan
    model = ImuModel(ModelConfig(integration="zoh"))  # the data's scheme
    with torch.no_grad():
        model.linear.c_g.copy_(torch.as_tensor(c_g[0]))
    ch = make_chunks([q], 160, 16, T)
    fit = fit_linear(model, "accel", ch, 16, segment_s=SEG_S)
    np.testing.assert_allclose(model.linear.A_a.detach().numpy(), A_a, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fit.segments, [[0, 0], [0, 2]])
    np.testing.assert_allclose(fit.segment_c, c_a[[0, 2]], rtol=0, atol=1e-9)
    assert _best_constant(model, "accel", ch, 16, fit.c)
    # Little rotation within 80 ms: each window's offset block is ~(its rows) I, so the
    # best constant is close to the mean over windows.
    seg = np.floor(ch.win_t0_s[ch.valid.numpy() > 0] / SEG_S).astype(int)
    n0, n2 = (seg == 0).sum(), (seg == 2).sum()
    np.testing.assert_allclose(fit.c, (n0 * c_a[0] + n2 * c_a[2]) / (n0 + n2), rtol=0, atol=3e-3)


def test_linear_input_is_what_every_learned_path_subtracts_the_bias_from(tiny, tmp_path):
    """ode_input='linear': with a zero ODE the learned correction is the Linear
    calibration minus b0 of the *calibrated* gyro at rest, in training's rollout, in
    open-loop integration and in the model the estimators bind."""
    from lbdu_gtsam.imu_model import bind, ode_measurements
    from lbdu_gtsam.model_dir import save_model
    from lbdu_gtsam.training.openloop import corrected_imu
    from lbdu_gtsam.training.trainer import new_model, rolled_bias
    from lbdu_gtsam.types import EUROC_NOISE, ImuSamples

    q = tiny[0]
    model = new_model(tiny, PRESETS["cpu-quick"], EUROC_NOISE, "euroc", ode_input="linear")
    with torch.no_grad():
        model.linear.A_g.copy_(torch.eye(3, dtype=T) + 0.01 * torch.arange(9, dtype=T).view(3, 3))
        model.linear.c_g.copy_(torch.tensor([0.01, -0.02, 0.03], dtype=T))
        model.linear.A_a.copy_(1.02 * torch.eye(3, dtype=T))
        model.linear.c_a.copy_(torch.tensor([0.1, 0.0, -0.1], dtype=T))
    A_g, c_g = model.linear.A_g.detach().numpy(), model.linear.c_g.detach().numpy()
    w_cal = q.u[:, :3] @ A_g.T + c_g
    a_cal = 1.02 * q.u[:, 3:] + [0.1, 0.0, -0.1]
    b0 = w_cal[:200].mean(0)  # first 1 s at rest, of the calibrated gyro
    m = ode_measurements(model, q.imu)
    np.testing.assert_allclose(m.gyro_radps, w_cal, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.accel_mps2, a_cal, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rolled_bias(model, tiny)[0], np.tile(np.r_[b0, 0, 0, 0], (len(q.u), 1)),
                               rtol=0, atol=1e-12)
    seq = type("S", (), {"imu": q.imu, "dataset": "euroc", "path": "tiny"})()
    w, a = corrected_imu(seq, "learned", model)
    np.testing.assert_allclose(w, w_cal - b0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, a_cal, rtol=0, atol=1e-12)
    save_model(model, tmp_path / "m")
    bound = bind(q.imu, tmp_path / "m", bias="learned", noise="fixed", noise_params=EUROC_NOISE)
    np.testing.assert_allclose(bound.imu.gyro_radps, w_cal, rtol=0, atol=1e-12)
    # the random-walk modes keep the raw samples; the paper's input keeps them too
    imu = q.imu
    raw = bind(imu, tmp_path / "m", bias="raw", noise="learned", noise_params=EUROC_NOISE)
    assert raw.imu is imu
    model.cfg.ode_input = "raw"
    assert ode_measurements(model, imu) is imu
    assert isinstance(m, ImuSamples)


def test_multi_horizon_stage3_starts_at_the_tuned_constants(tiny):
    """At the start of the multi-horizon stage 3 the net is the tuned constants: its
    densities are the tuned white ones at every sample (floored at the datasheet), and
    its loss equals the constant NLL of those constants (training.horizons), decoupled
    blocks summed: the per-sample path and the 12-constant path agree."""
    from lbdu_gtsam.training import horizons as hz
    from lbdu_gtsam.training.trainer import (block_horizon_sets, fit_tuned, horizon_loss,
                                             init_from_tuned, new_model, rolled_bias)
    from lbdu_gtsam.types import EUROC_NOISE

    hs = (0.2, 0.5, 1.0)
    model = new_model(tiny, PRESETS["cpu-quick"], EUROC_NOISE, "euroc")
    tuned = fit_tuned(model, tiny, EUROC_NOISE, hs)
    assert np.all(np.asarray(tuned["white_psd"]) >= EUROC_NOISE.white_psd() * (1 - 1e-12))
    assert np.all(np.asarray(tuned["walk_psd"]) >= EUROC_NOISE.walk_psd() * (1 - 1e-12))
    gt = torch.zeros(9, dtype=torch.float64)
    init_from_tuned(model, gt, tuned)
    u = torch.as_tensor(tiny[0].u)
    with torch.no_grad():
        psd = torch.exp(model.noise(u))
    np.testing.assert_allclose(psd.numpy(), np.tile(tuned["white_psd"], (len(u), 1)), rtol=1e-9)
    traj = rolled_bias(model, tiny)
    sets = block_horizon_sets(model, tiny, traj, hs)
    # the stage's own windows, read with constant densities, give the same tuned fit
    assert fit_tuned(model, tiny, EUROC_NOISE, hs, sets=[st.constant() for st in sets]) == tuned
    with torch.no_grad():
        net = horizon_loss(model, sets, [torch.arange(len(s)) for s in sets], [u], gt)
    log_theta = torch.log(torch.as_tensor(np.r_[tuned["white_psd"], tuned["walk_psd"],
                                                tuned["b0_var"], tuned["gt_var"]]))
    from lbdu_gtsam.training.trainer import horizon_windows
    const = []
    for h in hs:
        ch, w, a = horizon_windows(model, tiny, traj, h)
        const.append(hz.horizon_set(w, a, ch.dt.double(), ch.R.double(), ch.v.double(),
                                    ch.p.double(), ch.valid, h))
    want = (hz.multi_horizon_nll(const, log_theta, slice(0, 3))
            + hz.multi_horizon_nll(const, log_theta, slice(3, 9)))
    torch.testing.assert_close(net, want, rtol=1e-6, atol=0)


def test_every_preset_is_found_from_its_saved_record(tiny, tmp_path):
    """``meta.preset`` is the preset's JSON (tuples read back as lists, Enums as words):
    ``preset_named_by`` finds it again (what ``lbdu diagnose --retrain`` reads)."""
    from lbdu_gtsam.training.trainer import preset_named_by
    from lbdu_gtsam.types import EUROC_NOISE

    for p in PRESETS.values():
        assert preset_named_by(json.loads(json.dumps(asdict(p)))) == p
    train(tiny, tmp_path / "m", stages=["tuned"], preset=PRESETS["cpu-quick"], noise=EUROC_NOISE,
          dataset="euroc", progress=False)
    assert preset_named_by(read_meta(tmp_path / "m")["preset"]) == PRESETS["cpu-quick"]
    assert preset_named_by({"width": 1}) is None


def test_segment_walk_option_sets_the_net_walk(tiny, tmp_path):
    """``walk_fit='segments'``: the net's walk comes from the segment-step fit, recorded
    in ``meta.noise_walk``; 4 s of ground truth is one 20 s segment, so no step is seen
    and the walk stays at the datasheet floor (the default keeps the NLL's)."""
    from lbdu_gtsam.choices import WalkFit
    from lbdu_gtsam.imu_model import learned_walk_psd
    from lbdu_gtsam.types import EUROC_NOISE

    pre = replace(PRESETS["cpu-quick"], noise_epochs=1, noise_batch=8, noise_hidden=4,
                  noise_horizons_s=(0.2, 1.0), walk_fit=WalkFit.SEGMENTS)
    model = train(tiny, tmp_path / "s", stages=["noise"], preset=pre, noise=EUROC_NOISE,
                  dataset="euroc", progress=False)
    rec = read_meta(tmp_path / "s")["noise_walk"]
    assert rec["segment_steps"] == 0 and rec["horizon_s"] == 1.0
    np.testing.assert_allclose(learned_walk_psd(model), EUROC_NOISE.walk_psd(), rtol=1e-12)
    assert read_meta(tmp_path / "s")["tuned_noise"]["walk_fit"]["used"] == "segments"


def test_bench_times_the_multi_horizon_stage3_training_runs(tiny, tmp_path):
    """``lbdu bench train``'s ``horizons`` row: training's steps of the multi-horizon
    stage 3 (as many per epoch), its float64 every-sample reference at the same loss to
    1 % after the same steps, and the weighted ratios count only the stage 3 the preset
    trains (the paper's window-loss row, here 10x faster, is left out)."""
    from lbdu_gtsam.training import bench, trainer
    from lbdu_gtsam.types import EUROC_NOISE

    pre = replace(PRESETS["cpu-quick"], noise_epochs=1, noise_batch=8, noise_hidden=4,
                  noise_horizons_s=(0.2, 1.0))
    model = trainer.new_model(tiny, pre, EUROC_NOISE, "euroc")
    n_steps = 1 + (len(make_chunks(tiny, 40, 40, T).seq) - 1) // pre.noise_batch
    default = bench.time_horizons(model, tiny, pre, False, 2)
    ref = bench.time_horizons(bench.reference_form(model), tiny, pre, True, 2)
    assert default[4] == ref[4] == n_steps * pre.noise_epochs
    assert abs(default[3] / ref[3] - 1) < 0.01
    rows = [bench.StageTiming(s, k, 1, False, 100, w, w, 1.0, n, 0.0)
            for s, n in (("gyro", 1), ("accel", 1), ("noise", 100), (bench.HORIZONS, 1))
            for k, w in (("reference", 10.0 if s == "noise" else 2.0), ("default", 1.0))]
    ref_rows = {r.stage: r for r in rows if r.kernels == "reference"}
    assert bench.trained_stages(rows) == {"gyro", "accel", bench.HORIZONS}
    assert bench.weighted([r for r in rows if r.kernels == "default"], ref_rows) == (2.0, 2.0)


def test_early_stopping_holds_out_the_tail_and_ends_at_the_best_epoch(tiny, tmp_path):
    from lbdu_gtsam.training.trainer import tail_chunks
    from lbdu_gtsam.types import EUROC_NOISE

    pre = replace(PRESETS["cpu-quick"], width=8, epochs=6, lr=5e-2, noise_epochs=1,
                  noise_batch=4, noise_hidden=4, gyro_window=80, gyro_batch=4)
    # raw ODE input: the Linear fit, which sees every window, then moves no ODE input
    kw = dict(stages=["gyro"], preset=pre, noise=EUROC_NOISE, dataset="euroc", seed=3,
              progress=False, val_fraction=0.3, ode_input="raw")
    # a tail whose ground truth disagrees with the rest (rotated after its first sample)
    n, L = stage_shape("gyro", pre)[:2]
    ch = make_chunks(tiny, L, n, T)
    k_h = int(ch.k0[tail_chunks(ch, tiny, 0.3)].min())
    q = tiny[0]
    R_WB = q.R_WB.copy()
    R_WB[k_h + 1:] = R_WB[k_h + 1:] @ so3.exp(np.array([0.0, 0.0, -0.05]))
    bent = [replace(q, R_WB=R_WB)]
    train(tiny, tmp_path / "a", **kw)
    model = train(bent, tmp_path / "b", **kw)
    clean, hist = ([h for h in read_meta(tmp_path / d)["history"] if h["stage"] == "gyro"]
                   for d in "ab")
    # the tail takes no part in the steps: the same training losses, other held-out ones
    assert [h["ode"] for h in hist] == [h["ode"] for h in clean]
    assert all(h["val_ode"] > c["val_ode"] for h, c in zip(hist, clean))
    chosen = read_meta(tmp_path / "b")["early_stop"]["gyro"]
    assert chosen["epoch"] == 1 + int(np.argmin([h["val_ode"] for h in hist]))
    assert chosen["epoch"] < pre.epochs  # so the stage did go back to an earlier epoch
    # ... to its weights: those of a run that stops there
    short = train(bent, tmp_path / "c", **{**kw, "preset": replace(pre, epochs=chosen["epoch"])})
    for k, v in model.bias.f_g.state_dict().items():
        assert torch.equal(v, short.bias.f_g.state_dict()[k]), k
    # a run interrupted after the best epoch resumes to the same end
    train(bent, tmp_path / "r", stop_after_epochs=chosen["epoch"] + 1, **kw)
    resumed = train(bent, tmp_path / "r", resume=True, **kw)
    for k, v in model.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k


def test_tuned_noise_floor_fits_the_net_as_the_excess_over_the_tuned_constants(tiny, tmp_path):
    """``noise_floor='tuned'``: stage 3 floors the net at the tuned constants it fits
    first, in the model's config (a reload keeps it), and the net is the excess: what
    the estimators bind as 'learned' is the tuned constants plus the same net's
    unfloored densities, and stage 3 starts at 1 + EXCESS0 times the tuned constants."""
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.training.trainer import EXCESS0, fit_tuned, init_from_tuned, new_model
    from lbdu_gtsam.choices import NoiseFloor
    from lbdu_gtsam.types import EUROC_NOISE

    pre = replace(PRESETS["cpu-quick"], noise_epochs=2, noise_batch=8, noise_hidden=4,
                  noise_horizons_s=(0.2, 1.0))
    train(tiny, tmp_path / "t", stages=["noise"], preset=pre, noise=EUROC_NOISE,
          dataset="euroc", progress=False, noise_floor="tuned")
    model = load_model(tmp_path / "t")
    tuned = np.asarray(read_meta(tmp_path / "t")["tuned_noise"]["white_psd"])
    np.testing.assert_allclose(np.exp(model.cfg.noise_log_floor), tuned, rtol=1e-12)
    imu = tiny[0].imu
    learned = bind(imu, model, bias="raw", noise="learned", noise_params=EUROC_NOISE).noise_psd
    assert np.all(learned > tuned)
    model.noise.log_floor.fill_(-np.inf)                 # the same net, no floor
    excess = bind(imu, model, bias="raw", noise="learned", noise_params=EUROC_NOISE).noise_psd
    np.testing.assert_allclose(learned, tuned + excess, rtol=1e-12)
    assert np.ptp(excess / tuned, axis=0).max() > 1e-6   # it moved from its start
    # interrupted inside stage 3, resumed: the same model, floor included
    kw = dict(stages=["noise"], preset=pre, noise=EUROC_NOISE, dataset="euroc",
              progress=False, noise_floor="tuned")
    train(tiny, tmp_path / "r", stop_after_epochs=1, **kw)
    resumed = train(tiny, tmp_path / "r", resume=True, **kw)
    assert resumed.cfg.noise_log_floor == load_model(tmp_path / "t").cfg.noise_log_floor
    for k, v in load_model(tmp_path / "t").state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    fresh = new_model(tiny, pre, EUROC_NOISE, "euroc")
    init_from_tuned(fresh, torch.zeros(9, dtype=T), fit_tuned(fresh, tiny, EUROC_NOISE, (0.2, 1.0)),
                    NoiseFloor.TUNED)
    with torch.no_grad():
        start = torch.exp(fresh.noise(torch.as_tensor(tiny[0].u))).numpy()
    np.testing.assert_allclose(start, np.tile((1 + EXCESS0) * tuned, (len(start), 1)), rtol=1e-9)
    with pytest.raises(ValueError, match="multi-horizon"):
        train(tiny, tmp_path / "p", stages=["noise"], preset=PRESETS["paper"],
              noise=EUROC_NOISE, dataset="euroc", progress=False, noise_floor="tuned")


def test_the_linear_accel_fit_attenuates_on_short_windows():
    """The IMU reads the true specific force plus white noise (1 m/s^2 per sample, like a
    MAV's vibration); the body does not turn. Least squares with the measured force as
    the regressor shrinks ``A_a`` (errors in variables: the noise is a larger part of
    the regressor's variation the shorter the window): by 14-23 % on 80 ms windows here,
    which is why the accel fit uses ``Preset.linear_accel_window`` (1 s), where the
    shrinkage is a fifth of that or less."""
    n, dt, r = 12001, 0.005, np.random.default_rng(4)
    tk = np.arange(n) * dt
    f = np.c_[np.sin(1.9 * tk), np.cos(2.3 * tk + 1), 0.8 * np.sin(1.3 * tk + 2)] + [0, 0, 9.81]
    R, v, p = predict(torch.eye(3, dtype=T), torch.zeros(3, dtype=T), torch.zeros(3, dtype=T),
                      preintegrate(torch.zeros(n - 1, 3, dtype=T), torch.as_tensor(f[:-1]),
                                   torch.full((n - 1,), dt, dtype=T)))
    q = TrainSeq("vibrating", (np.arange(n) * 5_000_000).astype(np.int64),
                 np.c_[np.zeros((n, 3)), f + r.normal(size=f.shape)], np.zeros((n, 12)),
                 np.full(n - 1, dt), R.numpy(), v.numpy(), p.numpy(), "sim", True)
    shrink = {}
    for m in (16, PRESETS["cpu-quick"].linear_accel_window):
        model = ImuModel(ModelConfig(integration="zoh"))
        fit_linear(model, "accel", make_chunks([q], m, m, T), m, segment_s=float("inf"))
        shrink[m] = 1.0 - np.diag(model.linear.A_a.detach().numpy())
    assert np.all(shrink[16] > 0.08)
    assert np.all((0 < shrink[200]) & (shrink[200] < 0.2 * shrink[16]))
