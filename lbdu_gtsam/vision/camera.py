"""Pinhole camera models: radial-tangential (EuRoC) and equidistant (TUM-VI).

Coordinates: ``X_C`` (N,3) m, points in the camera frame (z forward);
``xy_norm`` (N,2) undistorted normalized coordinates ``(X/Z, Y/Z)``;
``uv_px`` (N,2) distorted pixels. The models are the ones Kalibr and the
datasets use: ``radtan`` = OpenCV's k1,k2,p1,p2 (GTSAM ``Cal3DS2``), ``equidistant``
= Kannala-Brandt k1..k4 on the angle (OpenCV ``fisheye``, GTSAM ``Cal3Fisheye``).

Undistortion is Newton's method on the closed-form distortion, so that
``distort(undistort(uv))`` returns ``uv`` to far below 1e-6 px; a pixel that
has no preimage (outside the model's invertible region) comes back NaN.
"""

from __future__ import annotations

import numpy as np

from lbdu_gtsam.types import CameraCalib

_NEWTON_ITERS = 30
_NEWTON_TOL = 1e-13  # normalized units: about 5e-11 px at fx = 458


def project(calib: CameraCalib, X_C: np.ndarray) -> np.ndarray:
    """Pixels (N,2) of camera-frame points ``X_C`` (N,3); NaN where z <= 0."""
    X_C = np.asarray(X_C, dtype=np.float64).reshape(-1, 3)
    z = X_C[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.where(z > 0, X_C[:, :2] / z, np.nan)
    return distort(calib, xy)


def distort(calib: CameraCalib, xy_norm: np.ndarray) -> np.ndarray:
    """Distorted pixels (N,2) of undistorted normalized coordinates (N,2)."""
    xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
    if calib.distortion_model == "radtan":
        xy_d = _radtan(calib.distortion, xy)[0]
    else:
        r = np.hypot(xy[:, 0], xy[:, 1])
        theta = np.arctan(r)
        theta_d = _equidistant(calib.distortion, theta)[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 1e-12, theta_d / r, 1.0)
        xy_d = xy * scale[:, None]
    return _to_px(calib, xy_d)


def distort_jacobian(calib: CameraCalib, xy_norm: np.ndarray) -> np.ndarray:
    """``d uv_px / d xy_norm`` (N,2,2) at undistorted normalized coordinates (N,2).

    Its inverse maps pixel noise into normalized coordinates: the covariance of
    ``undistort(uv)`` is ``J^-1 Sigma_px J^-T`` to first order.
    """
    xy = np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2)
    if calib.distortion_model == "radtan":
        J = _radtan(calib.distortion, xy)[1]
    else:
        # xy_d = s(r) xy with s = theta_d(atan r) / r: J = s I + (s'(r) / r) xy xy^T.
        r = np.hypot(xy[:, 0], xy[:, 1])
        theta_d, dtheta_d = _equidistant(calib.distortion, np.arctan(r))
        small = r < 1e-6   # s -> 1, s'/r * xy xy^T = O(r^2): the identity
        rs = np.where(small, 1.0, r)
        s = np.where(small, 1.0, theta_d / rs)
        ds_r = np.where(small, 0.0, (dtheta_d / (1.0 + rs * rs) - s) / (rs * rs))
        J = s[:, None, None] * np.eye(2) + ds_r[:, None, None] * xy[:, :, None] * xy[:, None, :]
    fx, fy = calib.intrinsics[:2]
    return np.array([[fx], [fy]]) * J


def undistort(calib: CameraCalib, uv_px: np.ndarray) -> np.ndarray:
    """Undistorted normalized coordinates (N,2) of distorted pixels (N,2).

    NaN rows: NaN input, or Newton did not converge (no preimage).
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    fx, fy, cx, cy = calib.intrinsics
    xy_d = np.column_stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy])
    if calib.distortion_model == "radtan":
        return _undistort_radtan(calib.distortion, xy_d)
    return _undistort_equidistant(calib.distortion, xy_d)


def in_image(calib: CameraCalib, uv_px: np.ndarray, border_px: float = 0.0) -> np.ndarray:
    """Boolean (N,): pixel inside the image, at least ``border_px`` from every edge."""
    w, h = calib.resolution
    u, v = uv_px[:, 0], uv_px[:, 1]
    with np.errstate(invalid="ignore"):
        return ((u >= border_px) & (u <= w - 1 - border_px)
                & (v >= border_px) & (v <= h - 1 - border_px))


def _to_px(calib: CameraCalib, xy_d: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = calib.intrinsics
    return np.column_stack([fx * xy_d[:, 0] + cx, fy * xy_d[:, 1] + cy])


def _radtan(coeffs: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted normalized coordinates (N,2) and their Jacobian (N,2,2) wrt ``xy``."""
    k1, k2, p1, p2 = (float(c) for c in coeffs[:4])
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    rad = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    drad = 2.0 * k1 + 4.0 * k2 * r2  # d rad / d(x, y) = drad * (x, y)
    J = np.empty((len(xy), 2, 2))
    J[:, 0, 0] = rad + drad * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    J[:, 0, 1] = drad * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    J[:, 1, 0] = drad * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    J[:, 1, 1] = rad + drad * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    return np.column_stack([xd, yd]), J


def _equidistant(coeffs: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted angle ``theta_d(theta)`` and its derivative."""
    k1, k2, k3, k4 = (float(c) for c in coeffs[:4])
    t2 = theta * theta
    poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    return theta * poly, dpoly


def _undistort_radtan(coeffs: np.ndarray, xy_d: np.ndarray) -> np.ndarray:
    xy = xy_d.copy()
    for _ in range(_NEWTON_ITERS):
        f, J = _radtan(coeffs, xy)
        r = f - xy_d
        # Closed-form 2x2 solve: a singular Jacobian gives a non-finite row, not an exception.
        with np.errstate(invalid="ignore", divide="ignore"):
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            step = np.column_stack([J[:, 1, 1] * r[:, 0] - J[:, 0, 1] * r[:, 1],
                                    J[:, 0, 0] * r[:, 1] - J[:, 1, 0] * r[:, 0]]) / det[:, None]
        xy -= step
        with np.errstate(invalid="ignore"):
            done = ~np.isfinite(step).all(axis=1) | (np.abs(step).max(axis=1) < _NEWTON_TOL)
        if np.all(done):
            break
    with np.errstate(invalid="ignore"):
        ok = np.abs(_radtan(coeffs, xy)[0] - xy_d).max(axis=1) < 1e-10
    xy[~ok] = np.nan
    return xy


def _undistort_equidistant(coeffs: np.ndarray, xy_d: np.ndarray) -> np.ndarray:
    r_d = np.hypot(xy_d[:, 0], xy_d[:, 1])
    theta = r_d.copy()
    for _ in range(_NEWTON_ITERS):
        f, df = _equidistant(coeffs, theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = (f - r_d) / df
        theta -= step
        if np.all(~np.isfinite(step) | (np.abs(step) < _NEWTON_TOL)):
            break
    with np.errstate(invalid="ignore"):
        ok = (np.abs(_equidistant(coeffs, theta)[0] - r_d) < 1e-10) & (theta >= 0) \
            & (theta < np.pi / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(r_d > 1e-12, np.tan(theta) / r_d, 1.0)
    xy = xy_d * scale[:, None]
    xy[~ok] = np.nan
    return xy
