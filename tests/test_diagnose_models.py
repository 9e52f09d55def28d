"""``lbdu diagnose --model``: residuals under a model directory's Linear calibration and
learned bias/noise (:mod:`lbdu_gtsam.diagnose.bindings`)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from lbdu_gtsam import so3
from lbdu_gtsam.diagnose.bindings import ModelBinding
from lbdu_gtsam.diagnose.pipeline import _whiten
from lbdu_gtsam.diagnose.residuals import RawInputs, gt_at_imu, window_residuals, window_starts
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.model_dir import save_model
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.training.data import initial_bias
from lbdu_gtsam.types import EUROC_NOISE, GRAVITY_MPS2, GroundTruth, ImuSamples, Sequence


@pytest.fixture(scope="module")
def seq():
    return simulate(None, "euroc-like", duration_s=12.0, seed=5)


def residuals(seq, model, length, bias=None):
    gt = gt_at_imu(seq)
    starts = window_starts(gt.ok, length)
    return window_residuals(seq, gt, starts, length, model, bias=bias)


def test_untrained_learned_model_is_the_raw_model_with_the_rule_b0(seq, tmp_path):
    d = save_model(ImuModel(ModelConfig(dataset="euroc")), tmp_path / "m")
    learned = ModelBinding(d, "learned")(seq)
    b0 = initial_bias(seq.imu, seq.dataset)
    assert np.abs(b0).max() > 1e-3  # the simulator's turn-on bias: a real offset is tested
    for L in (40, 200):
        a = residuals(seq, learned, L)
        raw = residuals(seq, RawInputs(EUROC_NOISE), L, bias=np.tile(b0, (len(a.starts), 1)))
        np.testing.assert_allclose(a.r, raw.r, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a.cov, raw.cov, rtol=1e-9, atol=1e-9 * np.abs(raw.cov).max())
        np.testing.assert_allclose(_whiten(a.r, a.cov), _whiten(raw.r, raw.cov), rtol=1e-7,
                                   atol=1e-9)


def at_rest_sequence(w_B, a_B, seconds=2.0):
    """GT at rest at the origin (identity attitude) while the IMU reads constant
    ``w_B`` rad/s and ``a_B`` m/s^2; dataset 'unknown', so the b0 rule gives 0."""
    t = 10**18 + np.arange(int(seconds * 200) + 1, dtype=np.int64) * 5_000_000
    n = len(t)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    gt = GroundTruth(t, np.zeros((n, 3)), q, v_WB=np.zeros((n, 3)))
    imu = ImuSamples(t, np.tile(w_B, (n, 1)), np.tile(a_B, (n, 1)))
    return Sequence("rest", Path("<memory>"), imu, EUROC_NOISE, gt=gt)


def integral_of_rotation(w, T):
    """``int_0^T exp(hat(w) t) dt`` (Rodrigues integrated term by term)."""
    th, W = np.linalg.norm(w), so3.hat(w)
    return (T * np.eye(3) + (1 - np.cos(th * T)) / th ** 2 * W
            + (th * T - np.sin(th * T)) / th ** 3 * W @ W)


@pytest.mark.parametrize("mode", ["linear", "learned"])
def test_planted_linear_calibration_changes_residuals_as_the_closed_form(mode, tmp_path):
    w, a = np.array([0.0, 0.0, 0.4]), np.array([0.0, 0.0, GRAVITY_MPS2])
    seq = at_rest_sequence(w, a)
    model = ImuModel(ModelConfig(dataset="euroc", ode_input="linear"))
    A_g = np.array([[1.02, 0.01, 0.03], [-0.02, 0.99, 0.05], [0.01, -0.04, 1.01]])
    c_g = np.array([1e-3, -2e-3, 5e-3])
    with torch.no_grad():
        model.linear.A_g.copy_(torch.as_tensor(A_g))
        model.linear.c_g.copy_(torch.as_tensor(c_g))
    d = save_model(model, tmp_path / "m")
    L = 100
    T = L / 200.0
    r = residuals(seq, ModelBinding(d, mode)(seq), L).r
    w_c = A_g @ w + c_g  # constant calibrated rate: R(t) = exp(hat(w_c) t), GT stays put
    assert np.abs(w_c - w).max() > 1e-2
    np.testing.assert_allclose(r[:, :3], np.tile(w_c * T, (len(r), 1)), rtol=1e-9)
    e_v = integral_of_rotation(w_c, T) @ a - np.array([0, 0, GRAVITY_MPS2]) * T
    # The integrator's midpoint rule is exact to O(dt^2): T |a| (|w| dt)^2 / 24 bounds it.
    tol = T * GRAVITY_MPS2 * (np.linalg.norm(w_c) / 200.0) ** 2 / 24
    np.testing.assert_allclose(r[:, 3:6], np.tile(e_v, (len(r), 1)), rtol=0, atol=tol)
    assert np.abs(e_v).max() > 1e3 * tol
    raw = residuals(seq, RawInputs(EUROC_NOISE), L).r
    np.testing.assert_allclose(raw[:, :3], np.tile(w * T, (len(r), 1)), rtol=1e-9)


def test_stretch_of_a_sequence_starts_from_the_full_sequences_rolled_bias(seq, tmp_path):
    d = save_model(ImuModel(ModelConfig(dataset="euroc")), tmp_path / "m")
    half = Sequence(**{**seq.__dict__, "imu": seq.imu.slice(1200, len(seq.imu))})
    # Untrained ODE: the full sequence's bias stays at its b0 (the rest rule at its start);
    # the stretch, which does not start at rest, must use that, not the rule on itself.
    b0_full, b0_half = initial_bias(seq.imu, seq.dataset), initial_bias(half.imu, seq.dataset)
    assert np.abs(b0_full - b0_half).max() > 1e-2
    for binding, b0 in ((ModelBinding(d, "learned", [seq]), b0_full),
                        (ModelBinding(d, "learned"), b0_half)):
        got = residuals(half, binding(half), 100)
        want = residuals(half, RawInputs(EUROC_NOISE), 100, np.tile(b0, (len(got.r), 1)))
        np.testing.assert_allclose(got.r, want.r, rtol=1e-9, atol=1e-12)


def test_modes_needing_a_model_refuse_without_one():
    with pytest.raises(DataError, match="needs --model"):
        ModelBinding(None, "learned")
    with pytest.raises(DataError, match="expected one of"):
        ModelBinding(None, "fancy")
