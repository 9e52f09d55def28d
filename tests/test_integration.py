"""The integration schemes (:mod:`lbdu_gtsam.integration`): numpy against torch, the
midpoint rule and the zero-order hold against closed forms (with their error orders),
the scheme recorded in a model directory, and the flag reaching the estimators."""

import json
import warnings

import numpy as np
import pytest
import torch

from lbdu_gtsam import so3
from lbdu_gtsam.choices import Integration
from lbdu_gtsam.integration import interval_inputs, interval_psd
from lbdu_gtsam.preintegration import preintegrate

torch.set_num_threads(1)
MID, ZOH = Integration.MIDPOINT, Integration.ZOH
AXIS = np.array([0.48, -0.6, 0.64])  # unit


def test_numpy_and_torch_agree_and_zoh_holds_the_start_sample():
    r = np.random.default_rng(0)
    w, a = r.normal(size=(2, 7, 3)), r.normal(size=(2, 7, 3)) + [0, 0, 9.8]
    dt = np.full((2, 6), 0.005) * (1 + 0.1 * r.random((2, 6)))
    psd = np.exp(r.normal(size=(2, 7, 6)))
    for scheme in Integration:
        wn, an = interval_inputs(w, a, dt, scheme)
        wt, at = interval_inputs(*(torch.as_tensor(x) for x in (w, a, dt)), scheme)
        np.testing.assert_allclose(wt.numpy(), wn, rtol=0, atol=1e-15)
        np.testing.assert_allclose(at.numpy(), an, rtol=0, atol=1e-14)
        np.testing.assert_allclose(interval_psd(torch.as_tensor(psd), scheme).numpy(),
                                   interval_psd(psd, scheme), rtol=1e-15)
    wz, az = interval_inputs(w, a, dt, ZOH)
    assert np.array_equal(wz, w[:, :-1]) and np.array_equal(az, a[:, :-1])
    # midpoint: the mean gyro, the mean of the accels in the step's start frame; the mean psd
    wm, am = interval_inputs(w, a, dt, MID)
    np.testing.assert_allclose(wm[1, 2], 0.5 * (w[1, 2] + w[1, 3]))
    R_step = so3.exp(wm[1, 2] * dt[1, 2])
    np.testing.assert_allclose(am[1, 2], 0.5 * (a[1, 2] + R_step @ a[1, 3]), atol=1e-14)
    np.testing.assert_allclose(interval_psd(psd, MID)[0, 4], 0.5 * (psd[0, 4] + psd[0, 5]))


def _rotation_error(n: int, scheme: Integration, T: float = 2.0, w0: float = 0.3,
                    alpha: float = 1.5) -> float:
    """Attitude error after ``T`` s under a constant angular acceleration about a fixed
    axis, ``w(t) = (w0 + alpha t) n``: the exact angle is ``w0 T + alpha T^2 / 2``."""
    t = np.linspace(0.0, T, n + 1)
    w = (w0 + alpha * t)[:, None] * AXIS
    dt = np.diff(t)
    ws, a_s = interval_inputs(w, np.zeros_like(w), dt, scheme)
    pre = preintegrate(torch.as_tensor(ws), torch.as_tensor(a_s), torch.as_tensor(dt))
    exact = so3.exp((w0 * T + 0.5 * alpha * T * T) * AXIS)
    return float(np.linalg.norm(so3.log(exact.T @ pre.dR[-1].numpy())))


def test_constant_angular_acceleration_midpoint_exact_zoh_lags_half_a_sample():
    T, alpha = 2.0, 1.5
    for n in (200, 400):
        # zero-order hold: the rate held from each step's start, alpha T dt / 2 behind
        assert _rotation_error(n, ZOH) == pytest.approx(0.5 * alpha * T * (T / n), rel=1e-6)
        # midpoint: the trapezoid of a linear rate is exact (round-off)
        assert _rotation_error(n, MID) < 1e-12


def _velocity_error(n: int, scheme: Integration, T: float = 2.0, omega: float = 2.0) -> float:
    """Velocity error after ``T`` s turning at ``omega`` about z with a constant body
    specific force ``f`` (no gravity term: the preintegrated ``dv``), against
    ``int_0^T Exp(omega t z) f dt`` in closed form."""
    f = np.array([1.0, 0.5, -0.2])
    t = np.linspace(0.0, T, n + 1)
    w = np.tile([0.0, 0.0, omega], (n + 1, 1))
    ws, a_s = interval_inputs(w, np.tile(f, (n + 1, 1)), np.diff(t), scheme)
    pre = preintegrate(torch.as_tensor(ws), torch.as_tensor(a_s), torch.as_tensor(np.diff(t)))
    s, c = np.sin(omega * T), np.cos(omega * T)
    exact = np.array([(s * f[0] + (c - 1) * f[1]) / omega, ((1 - c) * f[0] + s * f[1]) / omega,
                      f[2] * T])
    return float(np.linalg.norm(pre.dv[-1].numpy() - exact))


def test_rotating_specific_force_error_orders():
    """Halving the step halves the zero-order hold's error (first order) and quarters
    the midpoint rule's (second order)."""
    z = [_velocity_error(n, ZOH) for n in (100, 200, 400)]
    m = [_velocity_error(n, MID) for n in (100, 200, 400)]
    for e in (z, m):
        assert e[0] > e[1] > e[2] > 0
    assert z[0] / z[1] == pytest.approx(2.0, rel=0.02) and z[1] / z[2] == pytest.approx(2.0, rel=0.02)
    assert m[0] / m[1] == pytest.approx(4.0, rel=0.02) and m[1] / m[2] == pytest.approx(4.0, rel=0.02)
    assert m[0] < 0.01 * z[0]


def test_msckf_propagation_integrates_with_the_bound_scheme():
    """The filter's propagation under each scheme against the closed form of a
    constant angular acceleration; the zero-order hold's lag, exactly, shows the
    scheme reached it."""
    from lbdu_gtsam.estimator import EstimationProblem, InitialState
    from lbdu_gtsam.imu_model import bind_raw
    from lbdu_gtsam.msckf.filter import _Propagator, _Timer
    from lbdu_gtsam.msckf.state import MsckfState
    from lbdu_gtsam.types import EUROC_NOISE, ImuSamples, Sequence

    n, alpha, T = 400, 1.5, 2.0
    t_ns = np.arange(n + 1, dtype=np.int64) * 5_000_000
    w = (alpha * t_ns * 1e-9)[:, None] * AXIS
    imu = ImuSamples(t_ns, w, np.tile([0.0, 0.0, 9.81], (n + 1, 1)))
    seq = Sequence("accel", None, imu, EUROC_NOISE, None, dataset="sim")
    errors = {}
    for scheme in Integration:
        x0 = InitialState(int(t_ns[0]), np.eye(3), np.zeros(3), np.zeros(3), np.zeros(6))
        problem = EstimationProblem(seq, bind_raw(imu, EUROC_NOISE, scheme), None, x0)
        state = MsckfState(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(6), np.eye(15) * 1e-4)
        _Propagator(problem, state, _Timer()).to(int(t_ns[-1]))
        exact = so3.exp(0.5 * alpha * T * T * AXIS)
        errors[scheme] = np.linalg.norm(so3.log(exact.T @ state.R_WB))
    assert errors[ZOH] == pytest.approx(0.5 * alpha * T * T / n, rel=1e-6)
    assert errors[MID] < 1e-12


def _model_dir(tmp_path, scheme: Integration | None):
    from lbdu_gtsam.model_dir import save_model
    from lbdu_gtsam.models import ImuModel, ModelConfig

    cfg = ModelConfig(width=8, noise_hidden=4) if scheme is None else ModelConfig(
        width=8, noise_hidden=4, integration=scheme)
    path = save_model(ImuModel(cfg), tmp_path / f"model_{scheme}")
    if scheme is None:   # a directory from before the field
        doc = json.loads((path / "config.json").read_text())
        del doc["model"]["integration"]
        (path / "config.json").write_text(json.dumps(doc))
    return path


def test_old_model_directory_loads_as_zoh_and_a_contradicting_flag_warns_once(tmp_path):
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.model_dir import IntegrationWarning, load_model, read_integration
    from lbdu_gtsam.types import EUROC_NOISE, ImuSamples

    old, new = _model_dir(tmp_path, None), _model_dir(tmp_path, MID)
    assert read_integration(old) is ZOH and load_model(old).cfg.integration is ZOH
    assert read_integration(new) is MID and load_model(new).cfg.integration is MID
    t = np.arange(50, dtype=np.int64) * 5_000_000
    imu = ImuSamples(t, np.zeros((50, 3)), np.tile([0.0, 0.0, 9.81], (50, 1)))
    kw = dict(bias="learned", noise="learned", noise_params=EUROC_NOISE)
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # the model's own scheme: no warning
        assert bind(imu, old, **kw).integration is ZOH
        assert bind(imu, new, **kw).integration is MID
        assert bind(imu, None, bias="raw", noise="fixed", noise_params=EUROC_NOISE
                    ).integration is MID
    with pytest.warns(IntegrationWarning, match="trained with --integration zoh.*"
                      "--integration midpoint"):
        assert bind(imu, old, integration="midpoint", **kw).integration is MID
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # once per model and scheme
        assert bind(imu, old, integration="midpoint", **kw).integration is MID


def test_integration_flag_reaches_the_estimators_problem(tmp_path):
    from lbdu_gtsam.cli import build_parser
    from lbdu_gtsam.cli.run import FLAG_KEYS
    from lbdu_gtsam.config import load_run_file, run_file_of, to_run_config
    from lbdu_gtsam.runner import build_problem
    from lbdu_gtsam.sim.simulate import simulate

    data = tmp_path / "seq"
    simulate(data, duration_s=4.0, seed=1)
    old = _model_dir(tmp_path, None)
    cases = [([], MID), (["--integration", "zoh"], ZOH), (["--model", str(old)], ZOH),
             (["--model", str(old), "--integration", "midpoint"], MID)]
    for extra, want in cases:
        args = build_parser().parse_args(["run", "--data", str(data), "--vision", "none",
                                          "--out", str(tmp_path / "o"), *extra])
        cfg = to_run_config(load_run_file(None, {k: getattr(args, n) for n, k in FLAG_KEYS.items()}))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem, _ = build_problem(cfg)
        assert problem.model.integration is want, extra
        # the saved run file repeats it
        assert run_file_of(cfg).imu.integration == cfg.integration
