"""Write a simulated :class:`~lbdu_gtsam.types.Sequence` as an ASL (EuRoC-layout) folder.

Layout, so every reader and command works on it unchanged::

    mav0/imu0/data.csv                          EuRoC header and columns
    mav0/imu0/sensor.yaml                       ASL yaml: T_BS = I, rate, noise densities
    mav0/state_groundtruth_estimate0/data.csv   EuRoC's 17 columns (true v, b_w, b_a)
    mav0/cam0/timestamps.txt                    one int ns stamp per line
    mav0/cam0/sensor.yaml                       ASL camera yaml
    sim.yaml                                    generator settings (seed, preset, duration)
    effects.yaml                                only when effects are declared

Floats are written as Python's shortest round-trip repr, so they read back bit-exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from lbdu_gtsam.io.imu_checks import check_range
from lbdu_gtsam.types import CameraCalib, ImuNoise, Sequence

IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
             "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
             "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
             "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")
_DISTORTION_NAMES = {"radtan": "radial-tangential", "equidistant": "equidistant"}


def _write_table(path: Path, header: str, t_ns: np.ndarray, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = ",".join(["%d"] + ["%r"] * values.shape[1]) + "\n"
    with open(path, "w") as f:
        f.write(header + "\n")
        f.writelines(fmt % (t, *row) for t, row in zip(t_ns.tolist(), values.tolist()))


def _yaml_matrix(T: np.ndarray, indent: str = "  ") -> str:
    rows = [", ".join(repr(float(x)) for x in row) for row in T]
    body = (",\n" + indent + "       ").join(rows)
    return f"{indent}cols: 4\n{indent}rows: 4\n{indent}data: [{body}]\n"


def _list(x: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(v)) for v in x) + "]"


def imu_yaml(noise: ImuNoise, rate_hz: float, comment: str) -> str:
    """ASL ``imu0/sensor.yaml`` text (IMU = body frame)."""
    return ("%YAML:1.0\n"
            "sensor_type: imu\n"
            f"comment: {comment}\n\n"
            "# Sensor extrinsics wrt. the body-frame.\n"
            f"T_BS:\n{_yaml_matrix(np.eye(4))}"
            f"rate_hz: {rate_hz:g}\n\n"
            "# inertial sensor noise model parameters (static)\n"
            f"gyroscope_noise_density: {noise.gyro_noise!r}     # [ rad / s / sqrt(Hz) ]\n"
            f"gyroscope_random_walk: {noise.gyro_walk!r}       # [ rad / s^2 / sqrt(Hz) ]\n"
            f"accelerometer_noise_density: {noise.accel_noise!r}  # [ m / s^2 / sqrt(Hz) ]\n"
            f"accelerometer_random_walk: {noise.accel_walk!r}    # [ m / s^3 / sqrt(Hz) ]\n")


def camera_yaml(cam: CameraCalib, comment: str) -> str:
    """ASL ``cam0/sensor.yaml`` text; ``T_BS`` is the camera pose in the body frame."""
    return ("%YAML:1.0\n"
            "sensor_type: camera\n"
            f"comment: {comment}\n\n"
            "# Sensor extrinsics wrt. the body-frame.\n"
            f"T_BS:\n{_yaml_matrix(cam.T_BC)}\n"
            f"rate_hz: {cam.rate_hz:g}\n"
            f"resolution: [{cam.resolution[0]}, {cam.resolution[1]}]\n"
            "camera_model: pinhole\n"
            f"intrinsics: {_list(cam.intrinsics)} # fu, fv, cu, cv\n"
            f"distortion_model: {_DISTORTION_NAMES[cam.distortion_model]}\n"
            f"distortion_coefficients: {_list(cam.distortion)}\n")


def write_asl(out_dir: str | Path, seq: Sequence, *, imu_comment: str, cam_comment: str,
              sim_info: dict, declared_effects: list[dict] | None = None) -> Path:
    """Write ``seq`` (with ``gt`` carrying v, b_g, b_a, and ``calib``) under ``out_dir``.

    ``sim_info`` goes to ``sim.yaml``; ``declared_effects`` (a list of
    ``{name, value, units}``) to ``effects.yaml``, which is not written when ``None``.
    """
    out = Path(out_dir)
    # Nothing the reader would refuse is written (e.g. an effect planted a million times too big).
    check_range(f"simulated IMU of {seq.name}", seq.imu)
    mav0 = out / "mav0"
    gt = seq.gt
    _write_table(mav0 / "imu0" / "data.csv", IMU_HEADER, seq.imu.t_ns,
                 np.c_[seq.imu.gyro_radps, seq.imu.accel_mps2])
    _write_table(mav0 / "state_groundtruth_estimate0" / "data.csv", GT_HEADER, gt.t_ns,
                 np.c_[gt.p_WB, gt.q_WB_wxyz, gt.v_WB, gt.b_g, gt.b_a])
    (mav0 / "cam0").mkdir(parents=True, exist_ok=True)
    (mav0 / "cam0" / "timestamps.txt").write_text(
        "".join(f"{int(t)}\n" for t in seq.cam_t_ns))
    (mav0 / "cam0" / "sensor.yaml").write_text(camera_yaml(seq.calib, cam_comment))
    (mav0 / "imu0" / "sensor.yaml").write_text(
        imu_yaml(seq.noise, round(seq.imu.rate_hz), imu_comment))
    (out / "sim.yaml").write_text(yaml.safe_dump(sim_info, sort_keys=False))
    if declared_effects is not None:
        (out / "effects.yaml").write_text(
            yaml.safe_dump({"effects": declared_effects}, sort_keys=False))
    return out
