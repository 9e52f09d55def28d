"""The multi-horizon NLL's covariance with the bias error (training/horizons.py) against
closed forms, the 9-state preintegration covariance and a brute-force 15-state
propagation; its minimizer against planted densities at rest and along a simulated
trajectory."""

import numpy as np
import pytest
import torch

from lbdu_gtsam.choices import Integration
from lbdu_gtsam.integration import interval_psd
from lbdu_gtsam.preintegration import preintegrate
from lbdu_gtsam.training import horizons as hz
from lbdu_gtsam.types import GRAVITY_MPS2

torch.set_num_threads(1)
DT = 0.005


def _theta(white=0.0, walk=0.0, b0=0.0, gt=0.0) -> torch.Tensor:
    th = torch.zeros(hz.N_THETA, dtype=torch.float64)
    th[hz.WHITE], th[hz.WALK], th[hz.B0], th[hz.GT] = white, walk, b0, gt
    return th


def test_rest_rotation_variance_closed_form():
    n = 400
    T = n * DT
    w = torch.zeros(1, n, 3, dtype=torch.float64)
    a = torch.zeros_like(w)
    dt = torch.full((1, n), DT, dtype=torch.float64)
    sig2, sb2, q = 1e-6, 4e-6, 1e-8
    var = torch.diagonal((hz.covariance_basis(w, a, dt) @ _theta(sig2, q, sb2))[0])
    m = np.arange(n)
    exact = sig2 * T + sb2 * T ** 2 + q * DT ** 3 * np.sum(m ** 2)
    np.testing.assert_allclose(var[:3].numpy(), exact, rtol=1e-12)
    assert abs(q * DT ** 3 * np.sum(m ** 2) / (q * T ** 3 / 3) - 1) < 4 / n  # -> q T^3/3


def _motion(M, n, seed):
    g = torch.Generator().manual_seed(seed)
    w = 0.8 * torch.randn(M, n, 3, generator=g, dtype=torch.float64)
    a = torch.tensor([0.0, 0.0, GRAVITY_MPS2], dtype=torch.float64) + \
        2.0 * torch.randn(M, n, 3, generator=g, dtype=torch.float64)
    dt = DT * (1 + 0.1 * torch.rand(M, n, generator=g, dtype=torch.float64))
    return w, a, dt


def test_basis_equals_9_state_covariance_without_bias_terms():
    w, a, dt = _motion(3, 60, 0)
    white = torch.tensor([1e-6, 2e-6, 3e-6, 1e-4, 2e-4, 3e-4], dtype=torch.float64)
    gt = torch.linspace(1e-6, 9e-6, 9, dtype=torch.float64)
    cov = hz.covariance_basis(w, a, dt) @ _theta(white=white, gt=gt)
    pre = preintegrate(w, a, dt, white.expand(3, 60, 6), torch.diag(gt), scan=False)
    torch.testing.assert_close(cov, pre.cov[:, -1] + torch.diag(gt), rtol=1e-9, atol=1e-18)


def test_basis_equals_brute_force_15_state_propagation():
    w, a, dt = _motion(2, 50, 1)
    g = torch.Generator().manual_seed(2)
    th = torch.exp(torch.randn(hz.N_THETA, generator=g, dtype=torch.float64) - 8)
    A, B = hz.bias_error_transition(w, a, dt)
    S = torch.diag(torch.cat([th[hz.GT], th[hz.B0]])).expand(2, 15, 15)
    G = torch.zeros(15, 6, dtype=torch.float64)
    G[9:] = torch.eye(6)
    for k in range(50):
        h = dt[:, k, None, None]
        S = (A[:, k] @ S @ A[:, k].mT + B[:, k] @ torch.diag(th[hz.WHITE]) @ B[:, k].mT / h
             + G @ torch.diag(th[hz.WALK]) @ G.T * h)
    ref = S[:, :9, :9] + torch.diag(th[hz.GT])
    torch.testing.assert_close(hz.covariance_basis(w, a, dt) @ th, ref, rtol=1e-9, atol=1e-18)


def _planted_errors(M, n, white, walk, b0, rng, dt=DT):
    """(M, n, 6) measurement errors: white noise, a per-window start bias error, a walk."""
    noise = rng.standard_normal((M, n, 6)) * np.sqrt(white / dt)
    steps = rng.standard_normal((M, n, 6)) * np.sqrt(walk * dt)
    walked = np.concatenate([np.zeros((M, 1, 6)), np.cumsum(steps, 1)[:, :-1]], 1)
    return noise + rng.standard_normal((M, 1, 6)) * np.sqrt(b0) + walked


# Each term dominates somewhere in 0.2-5 s (white up to ~1 s, the start error from
# there, the walk from ~3 s), so that the three are identifiable.
PLANTED = dict(white=np.r_[[1e-6] * 3, [1e-3] * 3], walk=np.r_[[1e-6] * 3, [1e-3] * 3],
               b0=np.r_[[1e-6] * 3, [1e-3] * 3])
GT_VAR = np.r_[[1e-12] * 9]


# Tolerances (log ratio to the planted value): per axis, and on the geometric mean of the
# three axes of a sensor; the scatter over seeds of these data sizes is about half of them.
# Along a turning flight the start error of one gyro axis came out 0.3x for one of the
# two seeds tried (3, 4; the axes mix); the per-axis bound on it is loose for that reason.
TOL_AXIS = {"white": np.log(1.25), "walk": np.log(2.5), "b0": np.log(4.0)}
TOL_MEAN = {"white": np.log(1.12), "walk": np.log(1.6), "b0": np.log(1.6)}


def _check_recovered(fit):
    for name in ("white", "walk", "b0"):
        log_ratio = np.log(getattr(fit, name) / PLANTED[name])
        assert np.all(np.abs(log_ratio) < TOL_AXIS[name]), (name, np.exp(log_ratio))
        means = log_ratio.reshape(2, 3).mean(1)
        assert np.all(np.abs(means) < TOL_MEAN[name]), (name, np.exp(means))


def test_nll_minimizer_recovers_planted_values_at_rest():
    """At rest (R = I, v = p = 0): the measured inputs are gravity plus the planted
    errors (100 Hz); the fit starts 10x off and recovers white noise, walk and start error."""
    rng = np.random.default_rng(0)
    sets, dt = [], 0.01
    for h in (0.2, 1.0, 5.0):
        n, M = int(round(h / dt)), {0.2: 1500, 1.0: 400, 5.0: 200}[h]
        err = torch.as_tensor(_planted_errors(M, n, rng=rng, dt=dt, **PLANTED))
        a = err[..., 3:] + torch.tensor([0.0, 0.0, GRAVITY_MPS2], dtype=torch.float64)
        R = torch.eye(3, dtype=torch.float64).expand(M, n + 1, 3, 3)
        zeros = torch.zeros(M, n + 1, 3, dtype=torch.float64)
        sets.append(hz.horizon_set(err[..., :3], a, torch.full((M, n), dt, dtype=torch.float64),
                                   R, zeros, zeros, torch.ones(M), h))
    theta0 = np.r_[PLANTED["white"] * 10, PLANTED["walk"] / 10, PLANTED["b0"] * 10, GT_VAR * 10]
    fit = hz.fit_variances(sets, theta0)
    _check_recovered(fit)


def _sim_sets(duration_s: float, seed: int):
    """Windows along a simulated flight, each with its own planted errors, window starts
    every ``stride`` s (the errors are independent). The reference states are the
    noise-free samples integrated from the simulator's start state, so that the
    residuals hold the planted errors only (not the sampling's half-step lag, which
    the GT floor takes on real data)."""
    from lbdu_gtsam.preintegration import predict
    from lbdu_gtsam.sim import simulate
    from lbdu_gtsam.training.data import prepare

    q = prepare(simulate(None, "euroc-like", duration_s, seed, noise=False, bias=False,
                         quantize=False))
    rng = np.random.default_rng(seed)
    sets = []
    for h, stride in ((0.2, 0.2), (1.0, 0.25), (5.0, 0.5)):
        n, step = int(round(h / DT)), int(round(stride / DT))
        k0 = np.arange(0, len(q.dt) - n, step)
        idx = k0[:, None] + np.arange(n)
        u, dt = torch.as_tensor(q.u[idx]), torch.as_tensor(q.dt[idx])
        R, v, p = predict(torch.as_tensor(q.R_WB[k0]), torch.as_tensor(q.v_WB[k0]),
                          torch.as_tensor(q.p_WB[k0]),
                          preintegrate(u[..., :3], u[..., 3:], dt))
        u = u + torch.as_tensor(_planted_errors(len(k0), n, rng=rng, **PLANTED))
        sets.append(hz.horizon_set(u[..., :3], u[..., 3:], dt, R, v, p, torch.ones(len(k0)), h))
    return sets


def test_fit_recovers_planted_densities_along_a_simulated_flight():
    sets = _sim_sets(110.0, 3)
    theta0 = np.r_[PLANTED["white"] / 10, PLANTED["walk"] * 10, PLANTED["b0"] / 10, GT_VAR * 10]
    _check_recovered(hz.fit_variances(sets, theta0))


@pytest.mark.parametrize("scheme", list(Integration))
def test_block_basis_equals_per_sample_propagation(scheme):
    """Densities held per block (the net's stride, blocks not aligned to the window):
    ``white . psd_blocks`` equals preintegration's own 9-state covariance with the
    per-step densities ``step_psd`` mixes from the samples' blocks."""
    M, n, nb = 3, 37, 6
    w, a, dt = _motion(M, n, 3)
    g = torch.Generator().manual_seed(4)
    block = (torch.arange(n + 1) + 3).div(8, rounding_mode="floor").expand(M, n + 1).clone()
    block[1] = (torch.arange(n + 1) + 5).div(8, rounding_mode="floor")
    psd_blocks = torch.exp(torch.randn(M, nb, 6, generator=g, dtype=torch.float64) - 10)
    basis, white, J = hz.block_basis(w, a, dt, block, nb, scheme)
    cov = torch.einsum("mcbj,mbj->mc", white, psd_blocks).view(M, 9, 9)
    sample_psd = torch.take_along_dim(psd_blocks, block[..., None], 1)       # (M, n+1, 6)
    pre = preintegrate(w, a, dt, interval_psd(sample_psd, scheme), scan=False)
    torch.testing.assert_close(cov, pre.cov[:, -1], rtol=1e-9, atol=1e-20)
    # the basis is covariance_basis' own, from the same pass (the tuned fit reads it)
    assert torch.equal(basis, hz.covariance_basis(w, a, dt))


def test_net_nll_with_constant_densities_is_the_constant_nll():
    """The net's multi-horizon NLL at a density constant over samples equals
    :func:`multi_horizon_nll` of the constants, decoupled blocks summed."""
    M, n, nb = 4, 40, 5
    w, a, dt = _motion(M, n, 5)
    rng = np.random.default_rng(0)
    e = torch.as_tensor(rng.standard_normal((M, 9)) * 1e-3)
    valid = torch.ones(M, dtype=torch.float64)
    block = torch.arange(n + 1).div(9, rounding_mode="floor").expand(M, n + 1)
    basis, white, J = hz.block_basis(w, a, dt, block, nb, Integration.MIDPOINT)
    bs = hz.BlockHorizonSet(0.2, e, white.float(), basis, J, valid, np.zeros(M, int),
                            torch.zeros(M, nb, dtype=torch.long), np.zeros(M))
    cs = hz.HorizonSet(0.2, e, hz.covariance_basis(w, a, dt), valid)
    assert torch.equal(bs.constant().basis, cs.basis)
    log_theta = torch.log(_theta(white=torch.tensor([1e-6] * 3 + [1e-4] * 3, dtype=torch.float64),
                                 walk=1e-8, b0=1e-6, gt=1e-7))
    lp = log_theta[hz.WHITE].expand(M, nb, 6)
    net = hz.net_horizon_nll([bs], [torch.arange(M)], [lp], log_theta)
    const = (hz.multi_horizon_nll([cs], log_theta, slice(0, 3))
             + hz.multi_horizon_nll([cs], log_theta, slice(3, 9)))
    torch.testing.assert_close(net, const, rtol=1e-6, atol=0)  # float32 white columns
