"""The segment-step walk estimate (training/segment_walk.py) against planted walks."""

import numpy as np
import torch

from lbdu_gtsam.training.segment_walk import segment_biases, walk_from_steps


def _planted(q: np.ndarray, sigma: float, n_seq: int, n_seg: int, rng):
    """1 s windows over n_seq sequences of n_seg 20 s segments: e = J b(t) + n, b a
    random walk of densities q (6,), white noise sigma on each of the 9 rows; J random
    but for preintegration's structure (rotation rows: near a multiple of the identity on
    the gyro bias, free of the accel bias)."""
    per = 20 * n_seg
    M = n_seq * per
    J = torch.as_tensor(rng.standard_normal((M, 9, 6)))
    J[:, :3, 3:] = 0.0   # as in preintegration: no accel bias in the rotation,
    J[:, :3, :3] = torch.eye(3) + 0.2 * J[:, :3, :3]   # and ~ -T J_r on the gyro's
    steps = rng.standard_normal((n_seq, per, 6)) * np.sqrt(q)          # 1 s steps
    b = np.cumsum(steps, 1).reshape(M, 6)
    e = (J @ torch.as_tensor(b)[..., None])[..., 0] + sigma * torch.as_tensor(
        rng.standard_normal((M, 9)))
    C = (sigma ** 2 * torch.eye(9, dtype=torch.float64)).expand(M, 9, 9)
    seq = np.repeat(np.arange(n_seq), per)
    t0 = np.tile(np.arange(per, dtype=float), n_seq)
    return e, J, C, torch.ones(M, dtype=torch.float64), seq, t0


def test_recovers_planted_walk_beside_white_noise():
    rng = np.random.default_rng(0)
    # gyro walks (rad/s^2)^2/Hz far below the accel ones (m/s^3)^2/Hz, as on EuRoC
    q = np.array([1e-9, 4e-9, 2.5e-10, 1e-6, 3e-6, 5e-7])
    sb = segment_biases(*_planted(q, 1e-4, 4, 400, rng))
    assert len(sb.db) == 1600
    est, steps = walk_from_steps(sb)
    assert steps == 4 * 399                        # no step across sequences
    np.testing.assert_allclose(est, q, rtol=0.12)


def test_no_walk_reads_zero_within_its_sampling_error():
    """Steps no larger than the estimates' own errors: the estimate is 0 within four
    standard errors of the moment estimate (``sqrt(2 / N) * 2 se^2`` for N steps), far
    below the ``1.5 / T * 2 se^2`` it would read without subtracting them."""
    rng = np.random.default_rng(1)
    sb = segment_biases(*_planted(np.zeros(6), 1e-2, 2, 300, rng))
    est, steps = walk_from_steps(sb)
    se2 = np.mean(np.diagonal(sb.cov, axis1=1, axis2=2), 0)
    assert np.all(est < 4 * 1.5 / 20 * np.sqrt(2 / steps) * 2 * se2)
