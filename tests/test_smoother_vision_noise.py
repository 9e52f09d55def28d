"""The smoother's vision noise against the MSCKF's per-observation whitening.

The MSCKF whitens each observation in undistorted normalized coordinates with
``D / sigma_px`` (``D = d uv / d xy``, our camera model); the smoother's smart factors
are on distorted pixels with GTSAM's model of the same calibration and an isotropic
``sigma_px``. On one feature seen from several clones both must give the same
information on the poses (the landmark eliminated: the MSCKF by its left null space,
the smart factor by its Schur complement / SVD), and the same whitened residual.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from scipy.linalg import block_diag

from lbdu_gtsam import so3
from lbdu_gtsam.msckf import update as upd
from lbdu_gtsam.msckf.filter import _whitener
from lbdu_gtsam.sim.presets import EUROC_CAM0, TUMVI_CAM0
from lbdu_gtsam.smoother.graph import GraphOptions, SmartCamera
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.rig import EstimatorCamera

SIGMA_PX = 0.7


def _feature(calib, rng, m=4):
    """Body poses (m), a landmark near the image edge seen by all, its exact pixels."""
    T_BC = calib.T_BC
    R_WB = so3.exp(rng.normal(0, 0.05, (m, 3)))
    p_WB = np.c_[np.linspace(0, 0.3, m), rng.normal(0, 0.03, (m, 2))]
    R_WC, p_WC = upd.camera_poses(R_WB, p_WB, T_BC)
    # Far from the centre, where the distortion matters most.
    uv0 = np.array(calib.resolution) * np.array([0.2, 0.75])
    p_W = p_WC[0] + R_WC[0] @ np.r_[camera.undistort(calib, uv0[None])[0], 1.0] * 4.0
    P_C = np.einsum("mji,mj->mi", R_WC, p_W - p_WC)
    uv = camera.project(calib, P_C)
    assert camera.in_image(calib, uv).all()
    return R_WB, p_WB, uv


def _smart(cam: SmartCamera, R_WB, p_WB, uv):
    """The smart factor's whitened linear system ``(A (2m-3, 6m), b)`` on the body poses,
    columns in GTSAM's Pose3 tangent ``[omega_B, v_B]`` per pose."""
    vals = gtsam.Values()
    for i in range(len(R_WB)):
        vals.insert(X(i), gtsam.Pose3(gtsam.Rot3(R_WB[i]), p_WB[i]))
    z, usable = cam.measure(camera.undistort(cam.camera.calib, uv))
    assert usable.all()
    f = cam.smart(list(enumerate(z)))
    g = gtsam.GaussianFactorGraph()
    g.push_back(f.linearize(vals))
    A, b = g.jacobian(gtsam.Ordering([X(i) for i in range(len(R_WB))]))
    return A, b, 2.0 * f.error(vals)


def _msckf(est_cam: EstimatorCamera, R_WB, p_WB, xy):
    """The MSCKF's projected, whitened ``(H_o, r_o)`` for the views ``xy`` (undistorted
    normalized), its clone columns ``[dtheta, dp_W]`` mapped to GTSAM's ``[omega_B, v_B]``
    (``dp_W = R_WB v_B``)."""
    W = _whitener(est_cam)(xy)
    batch = (R_WB[None], p_WB[None], xy[None])
    p_W, ok = upd.triangulate(*upd.camera_poses(R_WB[None], p_WB[None], est_cam.T_BC), xy[None])
    assert ok[0]
    r, H_x, H_f, ok = upd.feature_jacobians(*batch[:2], est_cam.T_BC, p_W, batch[2])
    r, H_x, H_f = upd.whiten(W[None], r, H_x, H_f)
    r_o, H_o = upd.nullspace_project(r, H_x, H_f)
    to_gtsam = block_diag(*[block_diag(np.eye(3), R) for R in R_WB])
    return H_o[0] @ to_gtsam, r_o[0]


@pytest.mark.parametrize("calib", [EUROC_CAM0, TUMVI_CAM0], ids=["radtan", "equidistant"])
def test_smart_factor_information_is_the_msckf_whitening(calib):
    rng = np.random.default_rng(3)
    est_cam = EstimatorCamera(calib.T_BC, float(calib.intrinsics[0]), calib, SIGMA_PX)
    cam = SmartCamera(est_cam, GraphOptions())
    R_WB, p_WB, uv = _feature(calib, rng)
    A, b, chi2 = _smart(cam, R_WB, p_WB, uv)
    xy = camera.undistort(calib, uv)
    H, r = _msckf(est_cam, R_WB, p_WB, xy)
    info_s, info_m = A.T @ A, H.T @ H
    scale = np.abs(info_m).max()
    np.testing.assert_allclose(info_s, info_m, atol=1e-7 * scale)
    assert chi2 < 1e-8 and np.abs(b).max() < 1e-4 and np.abs(r).max() < 1e-6
    # The smoother's former noise, isotropic sigma_px / fx on normalized coordinates
    # (the MSCKF's whitener for a distortion-free pinhole of fx), is far from it here.
    pinhole = EstimatorCamera(calib.T_BC, float(calib.intrinsics[0]), None, SIGMA_PX)
    H_iso, _ = _msckf(pinhole, R_WB, p_WB, xy)
    assert np.abs(H_iso.T @ H_iso - info_m).max() > 0.05 * scale


@pytest.mark.parametrize("calib", [EUROC_CAM0, TUMVI_CAM0], ids=["radtan", "equidistant"])
def test_noisy_whitened_residuals_agree(calib):
    """With pixel noise the two whitened, landmark-free residuals agree to first order
    (the distortion's curvature over a pixel and the two triangulations differ)."""
    rng = np.random.default_rng(5)
    est_cam = EstimatorCamera(calib.T_BC, float(calib.intrinsics[0]), calib, SIGMA_PX)
    cam = SmartCamera(est_cam, GraphOptions())
    R_WB, p_WB, uv = _feature(calib, rng, m=6)
    uv = uv + rng.normal(0, SIGMA_PX, uv.shape)
    A, b, chi2 = _smart(cam, R_WB, p_WB, uv)
    H, r = _msckf(est_cam, R_WB, p_WB, camera.undistort(calib, uv))
    # Each is an orthonormal basis of the same residual space: compare invariants.
    assert b @ b == pytest.approx(r @ r, rel=2e-2)
    np.testing.assert_allclose(A.T @ b, H.T @ r, atol=2e-2 * np.linalg.norm(H.T @ r))
    assert chi2 >= b @ b - 1e-9   # the triangulated point's error: at least the projected


@pytest.mark.parametrize("calib, x_out",
                         [(EUROC_CAM0, 2.0), (TUMVI_CAM0, np.tan(np.deg2rad(89.99)))],
                         ids=["radtan", "equidistant"])
def test_observations_gtsam_cannot_undistort_are_left_out(calib, x_out):
    """A pixel GTSAM's ``calibrate`` does not converge on (a radtan point far outside the
    image, a fisheye ray within 0.1 deg of 90 deg) would throw in the smart factor's
    triangulation, inside the smoother update: ``measure`` flags it, and only it."""
    cam = SmartCamera(EstimatorCamera(calib.T_BC, float(calib.intrinsics[0]), calib, 1.0),
                      GraphOptions())
    xy = np.array([[0.0, 0.0], [0.3, -0.2], [0.6, 0.4], [x_out, 0.0]])
    uv, usable = cam.measure(xy)
    np.testing.assert_allclose(uv, camera.distort(calib, xy), atol=1e-9)
    assert usable.tolist() == [True, True, True, False]
    with pytest.raises(RuntimeError):
        cam.K.calibrate(uv[3])


def test_refined_landmarks_bring_the_error_towards_the_projected_residual():
    """``2 error`` at the smart factor's point is at least the point-free ``|b|^2``, with
    equality at the reprojection optimum. Off axis in the fisheye GTSAM's DLT point is far
    from it; the refined one (``refine_landmarks``) much closer."""
    calib = TUMVI_CAM0
    est_cam = EstimatorCamera(calib.T_BC, float(calib.intrinsics[0]), calib, 1.0)
    excess = {}
    for refine in (False, True):
        cam = SmartCamera(est_cam, GraphOptions(refine_landmarks=refine))
        total = 0.0
        for seed in range(20):
            rng = np.random.default_rng(seed)
            R_WB, p_WB, uv = _feature(calib, rng, m=6)
            _, b, chi2 = _smart(cam, R_WB, p_WB, uv + rng.normal(0, 1.0, uv.shape))
            assert chi2 >= b @ b - 1e-9
            total += chi2 - b @ b
        excess[refine] = total
    assert excess[True] < 0.75 * excess[False], excess
