"""Camera models against OpenCV and GTSAM, which implement the same models independently."""

from __future__ import annotations

import cv2
import gtsam
import numpy as np
import pytest

from lbdu_gtsam.sim.presets import EUROC_CAM0 as EUROC
from lbdu_gtsam.sim.presets import TUMVI_CAM0 as TUMVI
from lbdu_gtsam.types import CameraCalib
from lbdu_gtsam.vision import camera


def _pixel_grid(calib: CameraCalib, step: int = 8) -> np.ndarray:
    w, h = calib.resolution
    u, v = np.meshgrid(np.arange(0, w, step, dtype=float), np.arange(0, h, step, dtype=float))
    return np.column_stack([u.ravel(), v.ravel()]) + 0.37  # off the integer lattice


def _gtsam_camera(calib: CameraCalib, pose: gtsam.Pose3):
    fx, fy, cx, cy = calib.intrinsics
    if calib.distortion_model == "radtan":
        return gtsam.PinholeCameraCal3DS2(pose, gtsam.Cal3DS2(fx, fy, 0.0, cx, cy, *calib.distortion))
    return gtsam.PinholeCameraCal3Fisheye(pose, gtsam.Cal3Fisheye(fx, fy, 0.0, cx, cy,
                                                                  *calib.distortion))


def _points_in_view(calib: CameraCalib, n: int, rng: np.random.Generator) -> np.ndarray:
    """Camera-frame points that project inside the image (from pixels with a preimage)."""
    w, h = calib.resolution
    xy = camera.undistort(calib, rng.uniform([0, 0], [w - 1, h - 1], (n, 2)))
    xy = xy[np.isfinite(xy).all(axis=1)]
    return np.column_stack([xy, np.ones(len(xy))]) * rng.uniform(0.5, 20.0, (len(xy), 1))


@pytest.mark.parametrize("calib", [EUROC, TUMVI], ids=["radtan", "equidistant"])
def test_undistort_round_trip_over_the_image(calib):
    uv = _pixel_grid(calib)
    xy = camera.undistort(calib, uv)
    ok = np.isfinite(xy).all(axis=1)
    if calib.distortion_model == "radtan":
        assert ok.all()
    else:
        # Fisheye corners look beyond 90 degrees: no (X/Z, Y/Z) exists there. The inscribed
        # disc must all be invertible.
        r = np.hypot(*(uv - calib.intrinsics[2:]).T)
        assert ok[r < 250].all() and ok.mean() > 0.8
    assert np.abs(camera.distort(calib, xy[ok]) - uv[ok]).max() < 1e-6


@pytest.mark.parametrize("calib", [EUROC, TUMVI], ids=["radtan", "equidistant"])
def test_project_matches_gtsam_and_opencv(calib):
    rng = np.random.default_rng(3)
    X_C = _points_in_view(calib, 2000, rng)
    uv = camera.project(calib, X_C)

    cam = _gtsam_camera(calib, gtsam.Pose3())
    uv_gtsam = np.array([cam.project(X) for X in X_C])
    assert np.abs(uv - uv_gtsam).max() < 1e-6

    if calib.distortion_model == "radtan":
        uv_cv, _ = cv2.projectPoints(X_C, np.zeros(3), np.zeros(3), calib.K, calib.distortion)
    else:
        uv_cv, _ = cv2.fisheye.projectPoints(X_C[:, None, :], np.zeros(3), np.zeros(3), calib.K,
                                             calib.distortion)
    assert np.abs(uv - uv_cv.reshape(-1, 2)).max() < 1e-6


def test_undistort_matches_opencv_iterative():
    uv = _pixel_grid(EUROC)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    xy_cv = cv2.undistortPoints(uv[:, None, :], EUROC.K, EUROC.distortion,
                                criteria=crit).reshape(-1, 2)
    assert np.abs(camera.undistort(EUROC, uv) - xy_cv).max() * EUROC.intrinsics[0] < 1e-6


def test_points_behind_the_camera_are_nan():
    uv = camera.project(EUROC, np.array([[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.1, 0.2, 1.0]]))
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


def test_in_image_border():
    uv = np.array([[5.0, 100.0], [10.0, 100.0], [741.0, 469.0], [742.0, 100.0], [np.nan, 1.0]])
    assert camera.in_image(EUROC, uv, border_px=10).tolist() == [False, True, True, False, False]
