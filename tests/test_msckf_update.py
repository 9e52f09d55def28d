"""MSCKF visual-update pieces against numeric derivatives and closed-form cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lbdu_gtsam import so3
from lbdu_gtsam.msckf import update as upd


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


def test_triangulation_recovers_the_landmark_from_exact_views():
    R_WB, p_WB, T_BC, p_W, xy = _views(np.random.default_rng(0))
    est = upd.triangulate(*upd.camera_poses(R_WB, p_WB, T_BC), xy)
    np.testing.assert_allclose(est, p_W, atol=1e-9)


def test_triangulation_refuses_views_without_parallax():
    R_WB, _, T_BC, _, _ = _views(np.random.default_rng(1))
    p_WB = np.zeros((5, 3))
    R_WB[:] = R_WB[0]
    xy = np.tile([0.1, 0.2], (5, 1))
    assert upd.triangulate(*upd.camera_poses(R_WB, p_WB, T_BC), xy) is None


def test_feature_jacobians_match_numeric_derivatives():
    R_WB, p_WB, T_BC, p_W, xy = _views(np.random.default_rng(2))
    r0, H_x, H_f = upd.feature_jacobians(R_WB, p_WB, T_BC, p_W, xy)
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
            r = upd.feature_jacobians(R, p, T_BC, p_W, xy)[0]
            # r = z - h(x): dr/dx = -H.
            np.testing.assert_allclose(-(r - r0) / eps, H_x[:, 6 * i + j], atol=1e-6)
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        r = upd.feature_jacobians(R_WB, p_WB, T_BC, p_W + d, xy)[0]
        np.testing.assert_allclose(-(r - r0) / eps, H_f[:, j], atol=1e-6)


def test_nullspace_projection_removes_the_landmark_and_keeps_noise_white():
    rng = np.random.default_rng(3)
    H_f = rng.normal(size=(10, 3))
    H_x = rng.normal(size=(10, 12))
    r = rng.normal(size=10)
    r_o, H_o = upd.nullspace_project(r, H_x, H_f)
    assert H_o.shape == (7, 12)
    # The residual component explained by any landmark change is gone.
    r2, _ = upd.nullspace_project(r + H_f @ rng.normal(size=3), H_x, H_f)
    np.testing.assert_allclose(r2, r_o, atol=1e-12)
    # Rows are an orthonormal basis of the null space: the Gram matrix of the
    # information is preserved: H_o^T H_o = H_x^T (I - H_f H_f^+) H_x.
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


def test_ekf_update_matches_the_textbook_gain():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + np.eye(6)
    H = rng.normal(size=(4, 6))
    r = rng.normal(size=4)
    var = 0.3
    dx, P_new = upd.ekf_update(P, H, r, var)
    S = H @ P @ H.T + var * np.eye(4)
    K = P @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(dx, K @ r, atol=1e-12)
    np.testing.assert_allclose(P_new, (np.eye(6) - K @ H) @ P, atol=1e-12)


@pytest.mark.parametrize("dof", [1, 5, 17])
def test_chi2_threshold_is_the_95_percent_quantile(dof):
    assert upd.chi2_95(dof) == pytest.approx(chi2.ppf(0.95, dof))
