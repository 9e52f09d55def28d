"""Closed-form checks of association, alignment, APE/AOE, RPE/ROE and drift."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval.align import align, associate, nearest_pairs, umeyama
from lbdu_gtsam.eval.drift import DRIFT_FRACTIONS, plot_drift_boxplot, relative_drift
from lbdu_gtsam.eval.metrics import (absolute_errors, accumulated_path, evaluate,
                                     relative_errors, segment_pairs)
from lbdu_gtsam.types import GroundTruth


def Rz(a: float) -> np.ndarray:
    return so3.exp(np.array([0.0, 0.0, a]))


def random_traj(n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 3-D wiggly path with orientations that turn along it."""
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0)
    R = so3.exp(np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0))
    return p, R


def traj_gt(t_ns: np.ndarray, p: np.ndarray, R: np.ndarray) -> GroundTruth:
    return GroundTruth(np.asarray(t_ns, dtype=np.int64), p, so3.quat_from_matrix(R))


# --- alignment -------------------------------------------------------------------

def test_umeyama_recovers_rigid_and_similarity_transforms():
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 2.0, (50, 3))
    R = so3.exp(np.array([0.3, -1.2, 2.0]))
    t = np.array([4.0, -1.0, 0.5])
    for s, method in ((1.0, "se3"), (2.5, "sim3")):
        y = s * x @ R.T + t
        al = align(x, y, method)
        np.testing.assert_allclose(al.R, R, atol=1e-12)
        np.testing.assert_allclose(al.t, t, atol=1e-12)
        assert al.s == pytest.approx(s, rel=1e-12)
        assert al.method == method
        np.testing.assert_allclose(al.apply(x, np.eye(3)[None])[0], y, atol=1e-12)
        np.testing.assert_allclose(al.matrix[:3, :3], s * R, atol=1e-12)


def test_umeyama_returns_a_rotation_for_mirrored_points():
    # The best orthogonal map is a reflection; Umeyama's S keeps det(R) = +1.
    rng = np.random.default_rng(2)
    x = rng.normal(size=(40, 3))
    y = x * np.array([1.0, 1.0, -1.0])
    al = umeyama(x, y)
    assert np.linalg.det(al.R) == pytest.approx(1.0, abs=1e-12)


def test_umeyama_rejects_collinear_points():
    x = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(DataError, match="do not fix a rotation"):
        umeyama(x, x + 1.0)
    with pytest.raises(DataError):
        umeyama(x[:2], x[:2])


# --- association -----------------------------------------------------------------

def test_nearest_pairs_tolerance_ties_and_one_to_one():
    ms = 1_000_000
    t_a = np.array([0, 10, 14, 30, 100], dtype=np.int64) * ms
    t_b = np.array([2, 12, 20, 40], dtype=np.int64) * ms
    ia, ib = nearest_pairs(t_a, t_b, 5 * ms)
    # 0->2 (2 ms); 10 and 14 both want 12 (2 ms each): the earlier a keeps it on the tie;
    # 30 is 10 ms from 20 and 40 (beyond 5 ms); 100 is out of range.
    assert ia.tolist() == [0, 1] and ib.tolist() == [0, 1]
    ia, ib = nearest_pairs(np.array([15 * ms]), t_b, 10 * ms)
    assert ib.tolist() == [1]  # 12 is 3 ms away, 20 is 5 ms away
    ia, ib = nearest_pairs(np.array([16 * ms]), t_b, 10 * ms)
    assert ib.tolist() == [1]  # a tie (4 ms each way) goes to the earlier stamp, as evo
    ia, ib = nearest_pairs(np.array([11, 13], dtype=np.int64) * ms, t_b, 5 * ms)
    assert ia.tolist() == [0] and ib.tolist() == [1]  # one-to-one: 11 and 13 tie for 12


def test_associate_nearest_and_interp():
    p, R = random_traj(200)
    t_gt = np.arange(200, dtype=np.int64) * 5_000_000  # 200 Hz
    gt = traj_gt(t_gt, p, R)
    # Estimate at every 10th stamp, 1 ms late, plus stamps beyond the ground truth.
    t_est = np.r_[t_gt[::10] + 1_000_000, t_gt[-1] + 50_000_000]
    est = traj_gt(t_est, np.zeros((len(t_est), 3)), np.repeat(np.eye(3)[None], len(t_est), 0))
    e, g = associate(est, gt, method="nearest", max_diff_s=0.002)
    np.testing.assert_array_equal(e.t_ns, t_est[:-1])
    np.testing.assert_array_equal(g.t_ns, t_gt[::10])
    e, g = associate(est, gt, method="interp")
    np.testing.assert_array_equal(e.t_ns, t_est[:-1])
    np.testing.assert_allclose(g.p_WB, p[::10] + 0.2 * (p[1::10][:20] - p[::10]), atol=1e-12)
    with pytest.raises(DataError, match="association"):
        associate(traj_gt(t_est + 10**12, e.p_WB[:1].repeat(len(t_est), 0),
                          np.repeat(np.eye(3)[None], len(t_est), 0)), gt)


# --- absolute errors ---------------------------------------------------------------

def test_ape_aoe_of_identical_trajectory_is_zero():
    p, R = random_traj()
    for method in ("se3", "sim3", "none"):
        al = align(p, p, method)
        pa, Ra = al.apply(p, R)
        ab = absolute_errors(pa, Ra, p, R)
        assert ab.ape_m < 1e-12 and ab.aoe_deg < 1e-9 and ab.n == len(p)


def test_constant_offset_without_alignment():
    p, R = random_traj()
    off = np.array([0.3, -0.4, 1.2])
    ab = absolute_errors(p + off, R, p, R)
    assert ab.ape_m == pytest.approx(np.linalg.norm(off), rel=1e-12)
    assert ab.aoe_deg == pytest.approx(0.0, abs=1e-9)
    al = align(p + off, p, "se3")
    assert absolute_errors(*al.apply(p + off, R), p, R).ape_m < 1e-12


def test_yaw_rotated_copy_gives_known_aoe():
    p, R = random_traj()
    yaw = np.deg2rad(7.5)
    p_est, R_est = p @ Rz(yaw).T, Rz(yaw) @ R
    ab = absolute_errors(p_est, R_est, p, R)  # no alignment
    np.testing.assert_allclose(ab.rot_err_deg, 7.5, rtol=1e-10)
    assert ab.aoe_deg == pytest.approx(7.5, rel=1e-10)
    al = align(p_est, p, "se3")
    ab = absolute_errors(*al.apply(p_est, R_est), p, R)
    assert ab.ape_m < 1e-10 and ab.aoe_deg < 1e-7


# --- relative errors ---------------------------------------------------------------

def test_segment_pairs_first_index_reaching_delta():
    rng = np.random.default_rng(3)
    p = np.cumsum(rng.uniform(0.0, 0.2, (120, 3)), axis=0)
    cum = accumulated_path(p)
    i, j = segment_pairs(p, 1.5)
    for a in range(len(p)):  # brute force, independent of searchsorted
        later = [b for b in range(a, len(p)) if cum[b] - cum[a] >= 1.5 - 1e-12]
        if later:
            assert a in i and j[list(i).index(a)] == later[0]
        else:
            assert a not in i


def test_rpe_of_straight_line_with_scale_error():
    # 0.125 m steps along y (exact in binary): segments of 1 m are exactly 8 steps.
    n, k = 81, 0.04
    p_gt = (np.arange(n) * 0.125)[:, None] * np.array([0.0, 1.0, 0.0])
    R = np.repeat(Rz(0.6)[None], n, 0)
    rel = relative_errors((1.0 + k) * p_gt, R, p_gt, R, 1.0)
    assert rel.n == n - 8
    np.testing.assert_array_equal(rel.j - rel.i, 8)
    np.testing.assert_allclose(rel.trans_err_m, k * 1.0, rtol=1e-12)
    assert rel.rpe_m == pytest.approx(k, rel=1e-12)
    assert rel.roe_deg == pytest.approx(0.0, abs=1e-9)


def test_roe_of_constant_yaw_rate_error():
    # The estimate turns by w rad per metre while the ground truth keeps its heading:
    # ROE = w d, and the body-frame increment is rotated by the yaw at the start.
    n, w, d = 81, 0.05, 1.0
    s = np.arange(n) * 0.125
    p = s[:, None] * np.array([1.0, 0.0, 0.0])
    R_gt = np.repeat(np.eye(3)[None], n, 0)
    R_est = so3.exp(np.outer(w * s, [0.0, 0.0, 1.0]))
    rel = relative_errors(p, R_est, p, R_gt, d)
    np.testing.assert_allclose(rel.rot_err_deg, np.rad2deg(w * d), rtol=1e-10)
    np.testing.assert_allclose(rel.trans_err_m, 2 * d * np.abs(np.sin(w * s[rel.i] / 2)),
                               rtol=1e-9, atol=1e-14)


def test_rpe_is_nan_without_a_long_enough_segment():
    p = np.c_[np.linspace(0.0, 0.5, 6), np.zeros(6), np.zeros(6)]
    R = np.repeat(np.eye(3)[None], 6, 0)
    rel = relative_errors(p, R, p, R, 1.0)
    assert rel.n == 0 and np.isnan(rel.rpe_m) and np.isnan(rel.roe_deg)


def test_evaluate_sim3_removes_scale_from_ape_and_rpe():
    p, R = random_traj(400, seed=5)
    t = np.arange(400, dtype=np.int64) * 50_000_000
    T = so3.exp(np.array([0.1, 0.2, -0.3]))
    est = traj_gt(t, 0.8 * p @ T.T + 3.0, T @ R)
    ev = evaluate(est, traj_gt(t, p, R), align_method="sim3", delta_m=0.5)
    assert ev.absolute.ape_m < 1e-10 and ev.absolute.aoe_deg < 1e-7
    assert ev.relative.rpe_m < 1e-10 and ev.relative.roe_deg < 1e-7
    assert ev.alignment.s == pytest.approx(1 / 0.8, rel=1e-12)
    assert ev.n_associated == 400
    ev = evaluate(est, traj_gt(t, p, R), align_method="se3", delta_m=0.5)
    assert ev.relative.rpe_m > 0.01  # SE(3) keeps the 20 % scale error


# --- drift -------------------------------------------------------------------------

def test_drift_percentages_of_a_scale_error():
    # 10 m straight line in 0.125 m steps: sub-trajectories of 0.25/0.5/0.75/1 m
    # are 2/4/6/8 steps, and a 3 % scale error is 3 % drift on every one.
    n, k = 81, 0.03
    p = np.c_[np.arange(n) * 0.125, np.zeros(n), np.zeros(n)]
    R = np.repeat(np.eye(3)[None], n, 0)
    res = relative_drift((1.0 + k) * p, R, p, R)
    assert [r.fraction for r in res] == list(DRIFT_FRACTIONS)
    np.testing.assert_allclose([r.length_m for r in res], [0.25, 0.5, 0.75, 1.0], rtol=1e-12)
    assert [len(r.drift_pct) for r in res] == [n - 2, n - 4, n - 6, n - 8]
    for r in res:
        np.testing.assert_allclose(r.drift_pct, 3.0, rtol=1e-10)
        assert r.mean_pct == pytest.approx(3.0, rel=1e-10)


def test_drift_of_an_offset_end():
    # Only the last pose is off by 0.1 m: the segments ending there have 0.1 m / d drift.
    n = 81
    p = np.c_[np.arange(n) * 0.125, np.zeros(n), np.zeros(n)]
    R = np.repeat(np.eye(3)[None], n, 0)
    p_est = p.copy()
    p_est[-1, 1] += 0.1
    (r,) = relative_drift(p_est, R, p, R, fractions=(0.1,))
    assert r.length_m == pytest.approx(1.0)
    expected = np.zeros(n - 8)
    expected[-1] = 10.0
    np.testing.assert_allclose(r.drift_pct, expected, atol=1e-10)


def test_drift_boxplot_writes_an_image(tmp_path):
    import matplotlib.image

    p, R = random_traj(300)
    res = relative_drift(p + 0.01 * np.sin(np.arange(300))[:, None], R, p, R)
    out = plot_drift_boxplot({"a": res, "b": res}, tmp_path / "drift.png", title="test")
    img = matplotlib.image.imread(out)
    assert img.shape[0] > 100 and img.shape[1] > 100
    with pytest.raises(ValueError, match="other fractions"):
        plot_drift_boxplot({"a": res, "b": res[:2]}, tmp_path / "x.png")
    # Same fractions, slightly different metres (a keyframe-rate estimate): plotted.
    res_b = relative_drift(p[::4], R[::4], p[::4], R[::4])
    assert plot_drift_boxplot({"a": res, "b": res_b}, tmp_path / "y.png").is_file()


def test_non_finite_estimate_is_a_clear_error_not_an_svd_failure() -> None:
    t = np.arange(20, dtype=np.int64) * 50_000_000
    p = np.c_[np.linspace(0, 5, 20), np.sin(np.linspace(0, 3, 20)), np.zeros(20)]
    q = np.tile([1.0, 0, 0, 0], (20, 1))
    gt = GroundTruth(t, p, q)
    p_bad = p.copy()
    p_bad[7] = np.nan
    with pytest.raises(DataError, match=r"non-finite pose at t=350000000 ns \(1 of 20"):
        evaluate(GroundTruth(t, p_bad, q), gt)
