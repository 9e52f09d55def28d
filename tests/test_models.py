"""Learned models: bias ODE (torch vs the estimators' numpy path), uncertainty net, model dir."""

import json

import numpy as np
import pytest
import torch

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.imu_model import LearnedBiasDynamics, bind, bind_raw, fixed_noise_psd, imu_inputs
from lbdu_gtsam.model_dir import load_model, save_model
from lbdu_gtsam.models import ImuModel, ModelConfig, bias_jacobian
from lbdu_gtsam.types import EUROC_NOISE, TUMVI_NOISE, ImuSamples

torch.set_num_threads(1)
LOG_PSD0 = np.log([EUROC_NOISE.gyro_noise ** 2] * 3 + [EUROC_NOISE.accel_noise ** 2] * 3).tolist()


def _imu(n=120, seed=0):
    r = np.random.default_rng(seed)
    t_ns = 1_000_000_000 + np.cumsum(r.integers(4_900_000, 5_100_000, n)).astype(np.int64)
    return ImuSamples(t_ns, 0.3 * r.normal(size=(n, 3)) + [0.0, 0.02, 0.08],
                      r.normal(size=(n, 3)) + [0.0, 0.0, 9.81])


def _model(trained=False, seed=0):
    torch.manual_seed(seed)
    # rates 100x the physical default so 0.6 s of rollout moves the bias measurably
    m = ImuModel(ModelConfig(width=16, in_mean=[0.0] * 6 + [0.0] * 6,
                             in_std=[0.3] * 3 + [1.0] * 3 + [50.0] * 6, noise_hidden=8,
                             rate_scale=(1e-3, 1e-2), noise_log_psd0=LOG_PSD0))
    if trained:  # what training does: the zero-initialized last layers move
        with torch.no_grad():
            for p in m.parameters():
                p.add_(0.3 * torch.randn_like(p))
    return m.eval()


def test_zero_initialized_ode_keeps_bias_constant():
    m, imu = _model(), _imu()
    b0 = np.array([-0.002, 0.02, 0.078, 0.1, -0.05, 0.2])
    s = torch.as_tensor(imu_inputs(imu))[None]
    dt = torch.as_tensor(np.diff(imu.t_ns) * 1e-9)[None]
    b, f = m.bias.rollout(torch.as_tensor(b0)[None], s[:, :-1], dt)
    assert torch.equal(b[0], torch.as_tensor(b0).expand(len(imu) - 1, 6))
    assert torch.equal(f, torch.zeros_like(f))
    traj = LearnedBiasDynamics(m, imu).trajectory(b0)
    np.testing.assert_array_equal(traj, np.tile(b0, (len(imu), 1)))


def test_numpy_step_matches_torch_and_jacobians():
    m, imu = _model(trained=True), _imu()
    dyn = LearnedBiasDynamics(m, imu)
    s = torch.as_tensor(imu_inputs(imu))
    r = np.random.default_rng(5)
    for k in (0, 7, 60, 119):
        b = np.r_[0.05 * r.normal(size=3), 0.2 * r.normal(size=3)]
        f_np, F_np = dyn.rate(k, b)
        bt = torch.as_tensor(b)
        f_t = m.bias(bt, s[k]).detach().numpy()
        np.testing.assert_allclose(f_np, f_t, rtol=1e-12, atol=1e-18)
        assert np.abs(f_t).max() > 1e-5  # a non-trivial field
        J = bias_jacobian(m.bias, bt, s[k]).detach().numpy()
        np.testing.assert_allclose(F_np, J, rtol=1e-10, atol=1e-16)
        assert np.abs(J[:3, 3:]).max() == 0 and np.abs(J[3:, :3]).max() == 0  # f_g reads b_g only
        h = 1e-6
        fd = np.stack([(dyn.rate(k, b + h * e, jac=False)[0] - dyn.rate(k, b - h * e, jac=False)[0])
                       / (2 * h) for e in np.eye(6)], 1)
        np.testing.assert_allclose(F_np, fd, rtol=1e-6, atol=1e-10)
        b1, F1 = dyn.step(k, b, 0.005)
        np.testing.assert_allclose(b1, b + 0.005 * f_np, rtol=0, atol=1e-18)


def test_numpy_trajectory_matches_torch_rollout():
    m, imu = _model(trained=True), _imu()
    b0 = np.array([0.0, 0.02, 0.08, 0.0, 0.1, 0.0])
    s = torch.as_tensor(imu_inputs(imu))[None]
    dt = torch.as_tensor(np.diff(imu.t_ns) * 1e-9)[None]
    with torch.no_grad():
        b, _ = m.bias.rollout(torch.as_tensor(b0)[None], s[:, :-1], dt)
    traj = LearnedBiasDynamics(m, imu).trajectory(b0)
    np.testing.assert_allclose(traj[:-1], b[0].numpy(), rtol=1e-12, atol=1e-15)
    assert np.abs(traj[-1] - b0).max() > 1e-6


def test_uncertainty_untrained_is_fixed_and_causal():
    imu = _imu()
    u = torch.as_tensor(np.c_[imu.gyro_radps, imu.accel_mps2])
    psd = np.exp(_model().noise(u).detach().numpy())
    np.testing.assert_allclose(psd, fixed_noise_psd(EUROC_NOISE, len(imu)), rtol=1e-12)
    net = _model(trained=True).noise
    out = net(u).detach()
    u2 = u.clone()
    u2[50:] += torch.randn_like(u2[50:])
    out2 = net(u2).detach()
    assert torch.equal(out[:50], out2[:50])
    assert not torch.allclose(out[50:], out2[50:])
    # chunked evaluation equals one pass
    torch.testing.assert_close(net(u, chunk=7).detach(), out)


def test_default_config_is_the_fixed_noise_model():
    imu = _imu()
    u = torch.as_tensor(np.c_[imu.gyro_radps, imu.accel_mps2])
    for cfg, sheet in ((ModelConfig(), EUROC_NOISE), (ModelConfig(dataset="tumvi"), TUMVI_NOISE)):
        with torch.no_grad():
            psd = np.exp(ImuModel(cfg).noise(u).numpy())
        np.testing.assert_allclose(psd, fixed_noise_psd(sheet, len(imu)), rtol=1e-12)
    with pytest.raises(ValueError, match="noise_log_psd0"):
        ModelConfig(dataset="sim")


def test_bound_dt_is_computed_once():
    imu = _imu()
    bound = bind_raw(imu, EUROC_NOISE)
    np.testing.assert_allclose(bound.dt_s, np.diff(imu.t_ns) * 1e-9, rtol=1e-12)
    assert bound.dt_s is bound.dt_s  # an attribute, not a per-call np.diff over the stream


def test_model_dir_round_trip_and_bind(tmp_path):
    m, imu = _model(trained=True), _imu()
    save_model(m, tmp_path / "run", {"note": "test"})
    assert json.loads((tmp_path / "run/config.json").read_text())["meta"]["note"] == "test"
    m2 = load_model(tmp_path / "run")
    for (k, a), (_, b) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert torch.equal(a, b), k
    bound = bind(imu, tmp_path / "run", bias="learned", noise="learned", noise_params=EUROC_NOISE)
    b = np.r_[0.0, 0.02, 0.08, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(bound.step(3, b)[0], LearnedBiasDynamics(m, imu).step(3, b, bound.dt_s[3])[0])
    assert bound.noise_psd.shape == (len(imu), 6) and np.all(bound.noise_psd > 0)
    raw = bind(imu, None, bias="raw", noise="fixed", noise_params=EUROC_NOISE)
    ref = bind_raw(imu, EUROC_NOISE)
    np.testing.assert_array_equal(raw.noise_psd, ref.noise_psd)
    np.testing.assert_array_equal(raw.bias_walk_psd, bound.bias_walk_psd)
    mixed = bind(imu, m, bias="raw", noise="learned", noise_params=EUROC_NOISE)
    assert np.array_equal(mixed.step(0, b)[0], b)
    with pytest.raises(ValueError):
        bind(imu, None, bias="learned", noise="fixed", noise_params=EUROC_NOISE)


def test_bad_model_dir_is_data_error(tmp_path):
    with pytest.raises(DataError, match="config.json missing"):
        load_model(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(DataError, match="line 1"):
        load_model(tmp_path)
    save_model(_model(), tmp_path / "ok")
    cfg = json.loads((tmp_path / "ok/config.json").read_text())
    cfg["model"]["width"] = 8
    (tmp_path / "ok/config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="do not match"):
        load_model(tmp_path / "ok")


def test_noise_stride_holds_the_causal_densities_of_each_anchor(tmp_path):
    """``noise_stride`` s: sample k takes the every-sample net's output at k - k mod s;
    causal; a directory saved before the option loads as every sample."""
    from lbdu_gtsam.imu_model import learned_noise_psd

    every, imu = _model(trained=True), _imu()
    u = torch.as_tensor(np.c_[imu.gyro_radps, imu.accel_mps2])
    held = ImuModel(ModelConfig(**{**every.cfg.to_json(), "noise_stride": 5}))
    held.load_state_dict(every.state_dict())
    with torch.no_grad():
        out, ref = held.noise(u), every.noise(u)
    k = torch.arange(len(u))
    torch.testing.assert_close(out, ref[k - k % 5], rtol=0, atol=1e-13)
    np.testing.assert_allclose(learned_noise_psd(held, imu), np.exp(out.numpy()), rtol=1e-12)
    u2 = u.clone()
    u2[52:] += 1.0
    with torch.no_grad():
        assert torch.equal(held.noise(u2)[:52], out[:52])
    save_model(every, tmp_path / "old")
    doc = json.loads((tmp_path / "old/config.json").read_text())
    doc["model"].pop("noise_stride")
    (tmp_path / "old/config.json").write_text(json.dumps(doc))
    old = load_model(tmp_path / "old")
    assert old.cfg.noise_stride == 1
    np.testing.assert_array_equal(learned_noise_psd(old, imu), learned_noise_psd(every, imu))
    doc["model"]["noise_stride"] = 0
    (tmp_path / "old/config.json").write_text(json.dumps(doc))
    with pytest.raises(DataError, match="noise_stride"):
        load_model(tmp_path / "old")
