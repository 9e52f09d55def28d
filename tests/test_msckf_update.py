"""MSCKF visual-update pieces against numeric derivatives and closed-form cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lbdu_gtsam import so3
from lbdu_gtsam.msckf import update as upd
from lbdu_gtsam.sim.presets import EUROC_CAM0, TUMVI_CAM0
from lbdu_gtsam.vision import camera


def _views(rng, m=5):
    R_WB = so3.exp(rng.normal(0, 0.2, (m, 3)))
    p_WB = np.c_[np.linspace(0, 0.5, m), rng.normal(0, 0.05, (m, 2))]
    T_BC = np.eye(4)
    T_BC[:3, :3] = so3.exp(np.array([0.1, -0.2, 0.05]))
    T_BC[:3, 3] = [0.05, -0.02, 0.01]
    R_WC, p_WC = upd.camera_poses(R_WB, p_WB, T_BC)
    p_W = p_WC[0] + R_WC[0] @ np.array([0.3, -0.2, 4.0])
    P_C = np.einsum("mji,mj->mi", R_WC, p_W - p_WC)
    xy = P_C[:, :2] / P_C[:, 2:]
    return R_WB, p_WB, T_BC, p_W, xy


def _batch(*arrays):
    return tuple(a[None] for a in arrays)


def _dense(H_x):
    """Per-view clone blocks (m,2,6) as the full (2m,6m) Jacobian, view i on clone i."""
    from scipy.linalg import block_diag
    return block_diag(*H_x)


def test_triangulation_recovers_the_landmark_from_exact_views():
    R_WB, p_WB, T_BC, p_W, xy = _views(np.random.default_rng(0))
    est, ok = upd.triangulate(*_batch(*upd.camera_poses(R_WB, p_WB, T_BC), xy))
    assert ok[0]
    np.testing.assert_allclose(est[0], p_W, atol=1e-9)


def test_padded_views_change_nothing():
    """A batch of features seen 3, 4 and 5 times, padded to 5 slots with garbage
    that ``valid`` masks out, gives what each feature gives alone."""
    rng = np.random.default_rng(7)
    feats = [_views(rng, m) for m in (3, 4, 5)]
    R_WB = np.stack([np.concatenate([f[0], so3.exp(rng.normal(size=(5 - len(f[0]), 3)))])
                     for f in feats])
    p_WB = np.stack([np.concatenate([f[1], rng.normal(size=(5 - len(f[1]), 3))]) for f in feats])
    xy = np.stack([np.concatenate([f[4] + 1e-3 * rng.normal(size=f[4].shape),
                                   rng.normal(size=(5 - len(f[4]), 2))]) for f in feats])
    valid = np.arange(5) < np.array([3, 4, 5])[:, None]
    T_BC = feats[0][2]
    p_W, ok = upd.triangulate(*upd.camera_poses(R_WB, p_WB, T_BC), xy, valid)
    assert ok.all()
    r, H_x, H_f, ok_j = upd.feature_jacobians(R_WB, p_WB, T_BC, p_W, xy, valid)
    W = np.broadcast_to(np.eye(2) * valid[..., None, None], (3, 5, 2, 2))
    r_o, H_o = upd.nullspace_project(*upd.whiten(W, r, H_x, H_f))
    for f, m in enumerate((3, 4, 5)):
        sl = np.s_[f:f + 1, :m]
        p1, _ = upd.triangulate(*upd.camera_poses(R_WB[sl], p_WB[sl], T_BC), xy[sl])
        np.testing.assert_allclose(p_W[f], p1[0], atol=1e-9)
        r1, Hx1, Hf1, _ = upd.feature_jacobians(R_WB[sl], p_WB[sl], T_BC, p1, xy[sl])
        r1o, H1o = upd.nullspace_project(r1, Hx1, Hf1)
        k = 2 * m - 3
        # Same information and residual statistic; the padding's rows are exact zeros.
        np.testing.assert_allclose(H_o[f, :k, :6 * m].T @ H_o[f, :k, :6 * m],
                                   H1o[0].T @ H1o[0], atol=1e-9)
        np.testing.assert_allclose(H_o[f, :k, :6 * m].T @ r_o[f, :k], H1o[0].T @ r1o[0],
                                   atol=1e-9)
        assert np.all(H_o[f, k:] == 0) and np.all(r_o[f, k:] == 0)
        assert np.all(H_o[f, :, 6 * m:] == 0)


def test_triangulation_refuses_views_without_parallax():
    R_WB, _, T_BC, _, _ = _views(np.random.default_rng(1))
    p_WB = np.zeros((5, 3))
    R_WB[:] = R_WB[0]
    xy = np.tile([0.1, 0.2], (5, 1))
    _, ok = upd.triangulate(*_batch(*upd.camera_poses(R_WB, p_WB, T_BC), xy))
    assert not ok[0]


def test_feature_jacobians_match_numeric_derivatives():
    R_WB, p_WB, T_BC, p_W, xy = _views(np.random.default_rng(2))

    def jac(R, p, pw):
        r, H_x, H_f, ok = upd.feature_jacobians(R[None], p[None], T_BC, pw[None], xy[None])
        assert ok[0]
        return r[0], H_x[0], H_f[0]

    r0, H_x, H_f = jac(R_WB, p_WB, p_W)
    H_x = _dense(H_x)
    np.testing.assert_allclose(r0, 0.0, atol=1e-12)
    eps = 1e-6
    m = len(xy)
    for i in range(m):
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            R, p = R_WB.copy(), p_WB.copy()
            R[i] = R[i] @ so3.exp(d[:3])   # right (local) rotation error
            p[i] = p[i] + d[3:]
            # r = z - h(x): dr/dx = -H.
            np.testing.assert_allclose(-(jac(R, p, p_W)[0] - r0) / eps, H_x[:, 6 * i + j],
                                       atol=1e-6)
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        np.testing.assert_allclose(-(jac(R_WB, p_WB, p_W + d)[0] - r0) / eps, H_f[:, j],
                                   atol=1e-6)


@pytest.mark.parametrize("calib", [EUROC_CAM0, TUMVI_CAM0], ids=["radtan", "equidistant"])
def test_distort_jacobian_matches_numeric_derivatives(calib):
    """Over the whole image (fisheye edge included) and at the principal point."""
    rng = np.random.default_rng(8)
    w, h = calib.resolution
    uv = np.r_[np.c_[rng.uniform(5, w - 5, 200), rng.uniform(5, h - 5, 200)],
               [calib.intrinsics[2:]]]
    xy = camera.undistort(calib, uv)
    J = camera.distort_jacobian(calib, xy)
    eps = 1e-7
    for j in range(2):
        d = np.zeros(2)
        d[j] = eps
        num = (camera.distort(calib, xy + d) - camera.distort(calib, xy - d)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, j], num, atol=1e-4 * calib.intrinsics[0])


def test_whitening_makes_undistorted_pixel_noise_unit():
    """Pixel noise sigma at a fisheye edge, undistorted: whitened by D / sigma it is
    unit-covariance (Monte Carlo, first order), while sigma / fx is far off there."""
    calib, sigma = TUMVI_CAM0, 0.5
    rng = np.random.default_rng(9)
    uv0 = np.array([[60.0, 257.0]])      # 195 px out: 3.6x sigma / fx radially
    xy0 = camera.undistort(calib, uv0)
    xy = camera.undistort(calib, uv0 + sigma * rng.standard_normal((20000, 2)))
    W = camera.distort_jacobian(calib, xy0)[0] / sigma
    e = (xy - xy0) @ W.T
    np.testing.assert_allclose(np.cov(e.T), np.eye(2), atol=0.05)
    iso = (xy - xy0) * calib.intrinsics[0] / sigma
    assert np.linalg.eigvalsh(np.cov(iso.T)).max() > 9.0


def test_nullspace_projection_removes_the_landmark_and_keeps_noise_white():
    rng = np.random.default_rng(3)
    H_f = rng.normal(size=(10, 3))
    blocks = rng.normal(size=(5, 2, 6))   # 5 views, each on its own clone
    r = rng.normal(size=10)
    r_o, H_o = upd.nullspace_project(*_batch(r, blocks, H_f))
    r_o, H_o = r_o[0], H_o[0]
    assert H_o.shape == (7, 30)
    # The residual component explained by any landmark change is gone.
    r2, _ = upd.nullspace_project(*_batch(r + H_f @ rng.normal(size=3), blocks, H_f))
    np.testing.assert_allclose(r2[0], r_o, atol=1e-12)
    # Rows are an orthonormal basis of the null space: the Gram matrix of the
    # information is preserved: H_o^T H_o = H_x^T (I - H_f H_f^+) H_x.
    H_x = _dense(blocks)
    proj = np.eye(10) - H_f @ np.linalg.pinv(H_f)
    np.testing.assert_allclose(H_o.T @ H_o, H_x.T @ proj @ H_x, atol=1e-10)


def test_compression_keeps_the_information():
    rng = np.random.default_rng(4)
    H = rng.normal(size=(40, 9))
    r = rng.normal(size=40)
    r_c, H_c = upd.compress(r, H)
    assert H_c.shape == (9, 9)
    np.testing.assert_allclose(H_c.T @ H_c, H.T @ H, atol=1e-10)
    np.testing.assert_allclose(H_c.T @ r_c, H.T @ r, atol=1e-10)


def _random_update(seed: int, n: int, h_cols: int):
    """An SPD covariance (n,n), a Jacobian (4, h_cols) and a residual (4,)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    return A @ A.T + np.eye(n), rng.normal(size=(4, h_cols)), rng.normal(size=4)


def test_ekf_update_matches_the_textbook_gain():
    P, H, r = _random_update(5, 6, 6)
    var = 0.3
    dx, P_new = upd.ekf_update(P, H, r, var)
    S = H @ P @ H.T + var * np.eye(4)
    K = P @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(dx, K @ r, atol=1e-12)
    np.testing.assert_allclose(P_new, (np.eye(6) - K @ H) @ P, atol=1e-12)


def test_chi2_statistic_matches_the_dense_formula():
    rng = np.random.default_rng(6)
    A = rng.normal(size=(8, 8))
    P = A @ A.T
    H = rng.normal(size=(3, 5, 8))
    r = rng.normal(size=(3, 5))
    stat = upd.chi2_statistic(r, H, P)
    for f in range(3):
        S = H[f] @ P @ H[f].T + np.eye(5)
        assert stat[f] == pytest.approx(r[f] @ np.linalg.inv(S) @ r[f], rel=1e-10)


def test_ekf_update_on_a_column_block_equals_the_zero_padded_one():
    P, H, r = _random_update(10, 9, 3)
    H_full = np.zeros((4, 9))
    H_full[:, 3:6] = H
    for a, b in zip(upd.ekf_update(P, H, r, 0.3, cols=slice(3, 6)),
                    upd.ekf_update(P, H_full, r, 0.3)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dof", [1, 5, 17])
def test_chi2_threshold_is_the_95_percent_quantile(dof):
    assert upd.chi2_95(dof) == pytest.approx(chi2.ppf(0.95, dof))
