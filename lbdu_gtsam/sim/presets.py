"""Simulator presets: a room and motion style, an IMU, a camera.

``euroc-like``: a multirotor in an 8 x 8 x 4 m Vicon room; ADIS16448 noise
densities and LSBs; EuRoC cam0 (752x480, radial-tangential, EuRoC's ``T_BS``).
``tumvi-like``: a hand-carried rig in a smaller room; BMI160 densities; TUM-VI
cam0 (512x512, equidistant), ``T_BC = inv(T_cam_imu)`` of TUM-VI's Kalibr chain.
TUM-VI's exported IMU stream is calibrated (scaled), so it has no LSB grid and
the tumvi-like preset does not quantize.

The bias-law gains are fixed per preset (a device), so runs with different seeds
share the dynamics a model can learn and differ in motion, turn-on bias and noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam import se3
from lbdu_gtsam.sim.imu_errors import BiasDynamics
from lbdu_gtsam.sim.trajectory import RoomSpec
from lbdu_gtsam.types import EUROC_NOISE, TUMVI_NOISE, CameraCalib, ImuNoise

IMU_RATE_HZ = 200
CAM_EVERY = 10  # camera at 20 Hz on every 10th IMU stamp, as EuRoC's are aligned
T0_NS = 1_700_000_000_000_000_000  # first stamp: a dataset-like epoch time (2023-11-14)


@dataclass(frozen=True)
class Preset:
    """Everything a run draws from besides its seed.

    ``gyro_lsb_radps``/``accel_lsb_mps2``: quantization steps, ``None`` = none.
    """

    name: str
    room: RoomSpec
    noise: ImuNoise
    bias: BiasDynamics
    camera: CameraCalib
    gyro_lsb_radps: float | None
    accel_lsb_mps2: float | None
    imu_comment: str


_EUROC_T_BC = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])
_TUMVI_T_CI = np.array([
    [-0.9995250378696743, 0.029615343885863205, -0.008522328211654736, 0.04727988224914392],
    [0.0075019185074052044, -0.03439736061393144, -0.9993800792498829, -0.047443232143367084],
    [-0.02989013031643309, -0.998969345370175, 0.03415885127385616, -0.0681999605066297],
    [0.0, 0.0, 0.0, 1.0]])

# The datasets' published cam0 calibrations (EuRoC sensor.yaml; TUM-VI Kalibr chain,
# T_BC = inv(T_cam_imu)); tests use them as realistic cameras too.
EUROC_CAM0 = CameraCalib(np.array([458.654, 457.296, 367.215, 248.375]), "radtan",
                         np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]),
                         (752, 480), _EUROC_T_BC, 20.0)
TUMVI_CAM0 = CameraCalib(np.array([190.97847715128717, 190.9733070521226, 254.93170605935475,
                                   256.8974428996504]), "equidistant",
                         np.array([0.0034823894022493434, 0.0007150348452162257,
                                   -0.0020532361418706202, 0.00020293673591811182]),
                         (512, 512), se3.inverse(_TUMVI_T_CI), 20.0)

EUROC_LIKE = Preset(
    name="euroc-like",
    room=RoomSpec(lo=(-3.5, -3.5, 0.4), hi=(3.5, 3.5, 3.2), attitude="multirotor", knot_s=0.5,
                  step_m=((0.0, 0.05), (0.25, 0.6), (0.7, 1.2)), yaw_step_rad=(0.05, 0.25, 0.5),
                  phase_weights=(0.25, 0.45, 0.3), phase_knots=(3, 10)),
    noise=EUROC_NOISE,
    # Gains on [|w|, |f|-g, d|w|/dt, d|f|/dt]; with tau they keep the motion-driven
    # part within a few 1e-3 rad/s and a few 1e-2 m/s^2 (checked in tests/test_sim.py).
    bias=BiasDynamics(
        tau_g_s=40.0, tau_a_s=60.0,
        A_g=np.array([[2.0e-4, -1.0e-4, 1.5e-3, -5.0e-4],
                      [-1.5e-4, 0.8e-4, -1.0e-3, 4.0e-4],
                      [1.0e-4, 1.2e-4, 2.0e-3, -3.0e-4]]),
        A_a=np.array([[1.0e-3, 2.0e-3, 5.0e-3, 1.0e-2],
                      [-8.0e-4, -1.5e-3, -4.0e-3, 8.0e-3],
                      [6.0e-4, 2.5e-3, 3.0e-3, -1.2e-2]]),
        turn_on_g=(2e-3, 2e-2), turn_on_a=(1e-2, 1e-1)),
    camera=EUROC_CAM0,
    gyro_lsb_radps=np.deg2rad(0.04),  # ADIS16448: 0.04 deg/s per LSB
    accel_lsb_mps2=0.00817221,  # the grid of EuRoC's accel values (0.833 mg)
    imu_comment="simulated ADIS16448-like IMU",
)

TUMVI_LIKE = Preset(
    name="tumvi-like",
    room=RoomSpec(lo=(-2.0, -2.0, 0.8), hi=(2.0, 2.0, 2.0), attitude="handheld", knot_s=0.4,
                  step_m=((0.0, 0.03), (0.1, 0.3), (0.3, 0.6)), yaw_step_rad=(0.05, 0.3, 0.7),
                  phase_weights=(0.2, 0.5, 0.3), phase_knots=(3, 10),
                  tilt_step_rad=0.3, tilt_max_rad=0.6),
    noise=TUMVI_NOISE,
    bias=BiasDynamics(
        tau_g_s=40.0, tau_a_s=60.0,
        A_g=np.array([[1.5e-4, 1.0e-4, -1.2e-3, 3.0e-4],
                      [1.0e-4, -1.2e-4, 1.5e-3, -4.0e-4],
                      [-2.0e-4, 0.6e-4, 1.0e-3, 2.0e-4]]),
        A_a=np.array([[-1.0e-3, 1.5e-3, 4.0e-3, -8.0e-3],
                      [7.0e-4, -2.0e-3, -3.0e-3, 1.0e-2],
                      [5.0e-4, 1.0e-3, 5.0e-3, 6.0e-3]]),
        turn_on_g=(1e-3, 1.5e-2), turn_on_a=(1e-2, 1.0e-1)),
    camera=TUMVI_CAM0,
    gyro_lsb_radps=None,
    accel_lsb_mps2=None,
    imu_comment="simulated BMI160-like IMU",
)

PRESETS: dict[str, Preset] = {p.name: p for p in (EUROC_LIKE, TUMVI_LIKE)}
