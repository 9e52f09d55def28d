"""Splitting a residual between the IMU and two ground truths (``--second-gt``).

Closed forms: the three-cornered hat of independent series recovers each variance;
in a simulation whose two references carry planted orientation errors (Gauss-Markov
in the body frame, the second also rotated by a planted body rotation), the IMU's
share equals the datasheet claim the simulator used, while the chi^2 against one
reference alone reads several times overconfident.
"""

import dataclasses

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.diagnose import stats
from lbdu_gtsam.diagnose.pipeline import Options, diagnose
from lbdu_gtsam.sim.simulate import simulate


def test_hat_recovers_the_variances_of_independent_series():
    rng = np.random.default_rng(0)
    n = 20000
    sd_e, sd_a, sd_b = np.array([1.0, 2.0, 0.5]), np.array([2.0, 1.0, 1.0]), np.array([0.5, 0.5, 3])
    e = rng.normal(0, sd_e, (n, 3))
    r_a, r_b = e + rng.normal(0, sd_a, (n, 3)), e + rng.normal(0, sd_b, (n, 3))
    h = stats.three_cornered_hat(r_a, r_b)
    # The sd of a product of correlated normals: var(r_a) var(r_b) + cov^2.
    va, vb = sd_e**2 + sd_a**2, sd_e**2 + sd_b**2
    se = np.sqrt(va * vb + sd_e**4) / np.sqrt(n)
    np.testing.assert_allclose(h.se_sensor, se, rtol=0.1)
    assert np.all(np.abs(h.var_sensor - sd_e**2) < 4 * se)
    assert np.all(np.abs(h.var_ref_a - sd_a**2) < 4 * np.sqrt(2 * va**2 / n) + 4 * se)
    assert np.all(np.abs(h.var_ref_b - sd_b**2) < 4 * np.sqrt(2 * vb**2 / n) + 4 * se)


TAU_S = 1.0   # correlation time of the references' orientation error


def _with_orientation_error(gt, sd: float, rng, R_12=np.eye(3)):
    """``gt`` with a body-frame orientation error, a stationary Gauss-Markov process of
    ``sd`` rad per axis and correlation time :data:`TAU_S` (an estimated ground truth's
    error: correlated over seconds, bounded), then the body rotated by ``R_12``."""
    phi = np.exp(-np.median(np.diff(gt.t_ns)) * 1e-9 / TAU_S)
    x = np.zeros((len(gt.t_ns), 3))
    x[0] = rng.normal(0, sd, 3)
    kicks = rng.normal(0, sd * np.sqrt(1 - phi**2), x.shape)
    for k in range(1, len(x)):
        x[k] = phi * x[k - 1] + kicks[k]
    R = gt.R_WB @ so3.exp(x) @ R_12
    return dataclasses.replace(gt, q_WB_wxyz=so3.quat_from_matrix(R))


def test_imu_share_matches_the_claim_when_both_references_are_noisy():
    seq = simulate(preset="euroc-like", duration_s=60, seed=3, bias=False)
    rng = np.random.default_rng(1)
    # Over 0.2 s windows each reference's relative-rotation error has the sd
    # sd * sqrt(2 (1 - exp(-0.2 / TAU_S))) = 1.5e-4 rad, twice the IMU's
    # (1.7e-4 rad/sqrt(s) * sqrt(0.2)).
    step = 1.5e-4 / np.sqrt(2 * (1 - np.exp(-0.2 / TAU_S)))
    R_12 = so3.exp(np.array([0.01, -0.005, 0.02]))
    primary = dataclasses.replace(seq, gt=_with_orientation_error(seq.gt, step, rng))
    second = _with_orientation_error(seq.gt, step, rng, R_12)
    opts = Options(candidates=("gyro_scale",), stat_windows_s=(0.2,), horizons_s=(1.0,))
    d = diagnose([primary], opts=opts, second_gt={seq.name: second})
    row = next(r for r in d.json["reference_split"] if r["window_s"] == 0.2)
    rot = np.array(row["second_body_rotation_mrad"][seq.name]) * 1e-3
    np.testing.assert_allclose(rot, so3.log(R_12), atol=1e-3)
    R = row["blocks"]["R"]
    assert 0.6 < R["imu_over_claim"] < 1.5           # the IMU is as the datasheet says
    assert R["primary_over_claim"] > 3.0             # one reference alone: "overconfident"
    ref_sd = np.array(R["sigma_primary_ref"])
    assert np.all((ref_sd > 1.0e-4) & (ref_sd < 2.2e-4))
    assert any("split off" in c for c in d.json["claims"])
