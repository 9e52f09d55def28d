"""Camera and IMU calibration files: ASL ``sensor.yaml`` and Kalibr chains.

Both are YAML with OpenCV's ``%YAML:1.0`` directive on the first line, which
PyYAML rejects (it knows only 1.1/1.2), so that line is dropped before parsing.

Frames: ``T_BC`` is the camera pose in the body (= IMU) frame, mapping camera
coordinates to body coordinates. ASL's ``T_BS`` is the sensor pose in the body
frame; Kalibr's ``T_cam_imu`` maps IMU to camera coordinates, so
``T_BC = inv(T_cam_imu)``; OpenVINS-style chains give ``T_imu_cam = T_BC`` directly.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lbdu_gtsam import se3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.csv_table import read_text
from lbdu_gtsam.io.imu_checks import DEFAULT_SPEC, ImuSpec
from lbdu_gtsam.types import CameraCalib, ImuNoise

_DISTORTION = {"radial-tangential": "radtan", "radtan": "radtan",
               "equidistant": "equidistant", "equi": "equidistant"}
_NOISE_KEYS = {"gyro_noise": "gyroscope_noise_density",
               "accel_noise": "accelerometer_noise_density",
               "gyro_walk": "gyroscope_random_walk", "accel_walk": "accelerometer_random_walk"}


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads OpenCV's ``!!opencv-matrix`` as a plain mapping."""


_Loader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                        lambda loader, node: loader.construct_mapping(node, deep=True))


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Parse a YAML mapping, tolerating a leading ``%YAML:1.0`` line."""
    path = Path(path)
    text = read_text(path)
    # OpenCV writes "%YAML:1.0" (colon, not space); PyYAML refuses it as a directive.
    text = re.sub(r"\A%YAML[^\n]*\n", "\n", text)  # keeps the line numbers
    try:
        doc = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise DataError(path, f"invalid YAML: {problem}", line=line) from None
    if not isinstance(doc, dict):
        raise DataError(path, "expected a YAML mapping of calibration fields")
    return doc


def _get(doc: dict, key: str, path: Path, what: str) -> Any:
    if key not in doc:
        raise DataError(path, f"missing (expected {what})", field=key)
    return doc[key]


def _section(doc: dict, key: str, path: Path) -> dict:
    """The mapping ``doc[key]`` (a Kalibr ``cam0:`` / ``imu0:`` block)."""
    c = _get(doc, key, path, f"the '{key}' section")
    if not isinstance(c, dict):
        raise DataError(path, "expected a mapping", field=key)
    return c


def _floats(value: Any, n: int | None, path: Path, field: str, what: str,
            ndim: int | None = None) -> np.ndarray:
    """``n`` finite numbers; with ``ndim``, in an array of that many dimensions (0: a scalar)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an int beyond float range
        raise DataError(path, f"expected {what}, got {value!r}", field=field) from None
    if ((n is not None and a.size != n) or (ndim is not None and a.ndim != ndim)
            or not np.all(np.isfinite(a))):
        raise DataError(path, f"expected {what}, got {value!r}", field=field)
    return a


def _matrix4(value: Any, path: Path, field: str) -> np.ndarray:
    if isinstance(value, dict):  # ASL / OpenCV form {rows, cols, data}
        value = value.get("data")
    T = _floats(value, 16, path, field, "a 4x4 matrix (16 numbers)").reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise DataError(path, "expected a rigid transform (orthonormal rotation, last row "
                        "0 0 0 1)", field=field)
    return T


def _camera(doc: dict, path: Path, T_BC: np.ndarray, dist_key: str,
            rate_hz: float | None) -> CameraCalib:
    model = _get(doc, "camera_model", path, "'pinhole'")
    if model != "pinhole":
        raise DataError(path, f"camera_model {model!r} not supported (expected 'pinhole')",
                        field="camera_model")
    dm = _get(doc, "distortion_model", path, "'radial-tangential'/'radtan' or 'equidistant'")
    if not isinstance(dm, str) or dm not in _DISTORTION:
        raise DataError(path, f"distortion_model {dm!r} not supported (expected "
                        "'radial-tangential'/'radtan' or 'equidistant')", field="distortion_model")
    intr = _floats(_get(doc, "intrinsics", path, "[fx, fy, cx, cy]"), 4, path, "intrinsics",
                   "[fx, fy, cx, cy] in px", ndim=1)
    dist = _floats(_get(doc, dist_key, path, "4 distortion coefficients"), 4, path, dist_key,
                   "4 distortion coefficients", ndim=1)
    res = _floats(_get(doc, "resolution", path, "[width, height]"), 2, path, "resolution",
                  "[width, height] in px", ndim=1)
    return CameraCalib(intr, _DISTORTION[dm], dist, (int(res[0]), int(res[1])), T_BC, rate_hz)


def read_asl_camera_yaml(path: str | Path, T_BI: np.ndarray | None = None) -> CameraCalib:
    """ASL ``cam0/sensor.yaml``. ``T_BI``: the IMU's own ``T_BS`` when not identity.

    The body frame here is the IMU, so the camera pose is ``T_IC = inv(T_BI) T_BS``.
    """
    path = Path(path)
    doc = read_yaml(path)
    T_BS = _matrix4(_get(doc, "T_BS", path, "the camera pose in the body frame"), path, "T_BS")
    T_IC = T_BS if T_BI is None else se3.inverse(T_BI) @ T_BS
    rate = doc.get("rate_hz")
    rate = (float(_floats(rate, 1, path, "rate_hz", "a rate in Hz", ndim=0))
            if rate is not None else None)
    return _camera(doc, path, T_IC, "distortion_coefficients", rate)


def read_asl_imu_yaml(path: str | Path) -> tuple[ImuNoise, np.ndarray]:
    """ASL ``imu0/sensor.yaml``: noise densities and ``T_BS`` (identity for EuRoC)."""
    path = Path(path)
    doc = read_yaml(path)
    T_BS = _matrix4(doc["T_BS"], path, "T_BS") if "T_BS" in doc else np.eye(4)
    return _noise(doc, path), T_BS


def _noise(doc: dict, path: Path) -> ImuNoise:
    vals = {}
    for name, key in _NOISE_KEYS.items():
        v = _floats(_get(doc, key, path, "a noise density"), 1, path, key,
                    "a positive noise density", ndim=0)
        if v <= 0:
            raise DataError(path, f"expected a positive noise density, got {float(v)}", field=key)
        vals[name] = float(v)
    return ImuNoise(**vals)


def read_kalibr_camchain(path: str | Path, cam: str = "cam0") -> CameraCalib:
    """Kalibr ``*camchain*.yaml`` (``T_cam_imu``) or OpenVINS form (``T_imu_cam``)."""
    path = Path(path)
    doc = read_yaml(path)
    c = _section(doc, cam, path)
    if "T_cam_imu" in c:
        T_BC = se3.inverse(_matrix4(c["T_cam_imu"], path, f"{cam}.T_cam_imu"))
    elif "T_imu_cam" in c:
        T_BC = _matrix4(c["T_imu_cam"], path, f"{cam}.T_imu_cam")
    else:
        raise DataError(path, "missing (expected T_cam_imu, IMU to camera, or T_imu_cam)",
                        field=f"{cam}.T_cam_imu")
    return _camera(c, path, T_BC, "distortion_coeffs", None)


def _positive(doc: dict, key: str, path: Path, field: str, what: str) -> float | None:
    if doc.get(key) is None:
        return None
    v = float(_floats(doc[key], 1, path, field, what))
    if v <= 0:
        raise DataError(path, f"expected {what}, got {v}", field=field)
    return v


def read_imu_spec(path: str | Path, imu: str | None = None) -> ImuSpec:
    """Rate, ranges and sensor name of an IMU yaml: ASL ``sensor.yaml`` (``imu=None``:
    ``rate_hz``, ``comment``) or the ``imu`` block of a Kalibr chain (``update_rate``,
    ``rostopic``). Ranges (optional in both): ``gyroscope_range`` rad/s,
    ``accelerometer_range`` m/s^2; absent keys keep the defaults."""
    path = Path(path)
    doc = read_yaml(path)
    pre = ""
    if imu is not None:
        doc, pre = _section(doc, imu, path), f"{imu}."
    rate_key, name_key = ("update_rate", "rostopic") if imu is not None else ("rate_hz", "comment")
    rate = _positive(doc, rate_key, path, pre + rate_key, "a positive rate in Hz")
    gyro = _positive(doc, "gyroscope_range", path, pre + "gyroscope_range",
                     "a positive gyro range in rad/s")
    accel = _positive(doc, "accelerometer_range", path, pre + "accelerometer_range",
                      "a positive accel range in m/s^2")
    name = doc.get(name_key)
    stated = [k for k, v in (("gyroscope_range", gyro), ("accelerometer_range", accel)) if v]
    range_source = ("default" if not stated else path.name if len(stated) == 2
                    else f"{path.name} ({stated[0]}; the other range default)")
    return ImuSpec(gyro or DEFAULT_SPEC.gyro_range_radps, accel or DEFAULT_SPEC.accel_range_mps2,
                   range_source, rate, str(name) if name is not None else None, path.name)


def read_kalibr_imu(path: str | Path, imu: str = "imu0") -> ImuNoise:
    """Kalibr ``*imu*.yaml``: the four noise densities of ``imu0``."""
    path = Path(path)
    doc = read_yaml(path)
    return _noise(_section(doc, imu, path), path)
