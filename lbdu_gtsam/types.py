"""Typed containers for sensor data, with frames and units in the names.

Time is kept as int64 nanoseconds (``t_ns``), the datasets' own clock, so nothing
is lost; float seconds are always *relative* to a reference stamp ``t0_ns``
(see :func:`seconds`), exact to the nanosecond for spans up to about 100 days.

Frames: ``W`` world (gravity along -z), ``B`` body = IMU, ``C`` camera.
``R_WB`` rotates body vectors into the world frame, ``p_WB`` is the body origin
in world coordinates, ``T_BC`` is the camera pose in the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError

GRAVITY_MPS2 = 9.81


def seconds(t_ns: np.ndarray | int, t0_ns: int) -> np.ndarray:
    """Float64 seconds of ``t_ns`` relative to ``t0_ns`` (integer subtraction first)."""
    return (np.asarray(t_ns, dtype=np.int64) - np.int64(t0_ns)).astype(np.float64) * 1e-9


@dataclass(frozen=True)
class ImuSamples:
    """Raw IMU samples. ``gyro_radps`` (N,3) rad/s, ``accel_mps2`` (N,3) m/s^2, body frame."""

    t_ns: np.ndarray
    gyro_radps: np.ndarray
    accel_mps2: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def slice(self, i0: int, i1: int) -> "ImuSamples":
        return ImuSamples(self.t_ns[i0:i1], self.gyro_radps[i0:i1], self.accel_mps2[i0:i1])

    @property
    def rate_hz(self) -> float:
        return 1e9 / float(np.median(np.diff(self.t_ns))) if len(self) > 1 else float("nan")


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (datasheet form).

    gyro_noise rad/s/sqrt(Hz), accel_noise m/s^2/sqrt(Hz), gyro_walk rad/s^2/sqrt(Hz),
    accel_walk m/s^3/sqrt(Hz).
    """

    gyro_noise: float
    accel_noise: float
    gyro_walk: float
    accel_walk: float


EUROC_NOISE = ImuNoise(1.70e-4, 2.00e-3, 1.94e-5, 3.00e-3)
TUMVI_NOISE = ImuNoise(1.60e-4, 2.80e-3, 2.20e-5, 8.60e-4)


@dataclass(frozen=True)
class CameraCalib:
    """Pinhole camera with ``radtan`` ([k1,k2,p1,p2]) or ``equidistant`` ([k1..k4]) distortion.

    ``intrinsics`` = [fx, fy, cx, cy] in px, ``resolution`` = (width, height) px,
    ``T_BC`` (4,4) the camera pose in the body frame.
    """

    intrinsics: np.ndarray
    distortion_model: str
    distortion: np.ndarray
    resolution: tuple[int, int]
    T_BC: np.ndarray
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        if self.distortion_model not in ("radtan", "equidistant"):
            raise ValueError(f"distortion_model must be 'radtan' or 'equidistant', "
                             f"got {self.distortion_model!r}")

    @property
    def K(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth body poses: ``p_WB`` (N,3) m, ``q_WB_wxyz`` (N,4); optional
    ``v_WB`` (N,3) m/s, ``b_g`` (N,3) rad/s, ``b_a`` (N,3) m/s^2.

    ``gap_threshold_s`` overrides the largest spacing interpolation may bridge
    (see :attr:`max_interp_gap_s`); mocap has dropouts of seconds.
    """

    t_ns: np.ndarray
    p_WB: np.ndarray
    q_WB_wxyz: np.ndarray
    v_WB: np.ndarray | None = None
    b_g: np.ndarray | None = None
    b_a: np.ndarray | None = None
    gap_threshold_s: float | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def R_WB(self) -> np.ndarray:
        return so3.quat_to_matrix(self.q_WB_wxyz)

    @property
    def max_interp_gap_s(self) -> float:
        """Largest stamp spacing that interpolation may bridge, s.

        Default: 4x the median spacing (20 ms at 200 Hz, 33 ms for 120 Hz mocap,
        200 ms for a 20 Hz re-estimate), at least 10 ms.
        """
        if self.gap_threshold_s is not None:
            return self.gap_threshold_s
        if len(self) < 2:
            return 0.0
        return max(4.0 * float(np.median(np.diff(self.t_ns))) * 1e-9, 0.01)

    def gaps(self) -> list[tuple[int, int]]:
        """``(t_start_ns, t_end_ns)`` of every spacing larger than :attr:`max_interp_gap_s`."""
        dt = np.diff(self.t_ns)
        idx = np.nonzero(dt * 1e-9 > self.max_interp_gap_s)[0]
        return [(int(self.t_ns[i]), int(self.t_ns[i + 1])) for i in idx]

    def covered(self, t_ns: np.ndarray) -> np.ndarray:
        """Boolean mask: which query stamps can be interpolated (inside, not in a gap)."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        inside = (t_ns >= self.t_ns[0]) & (t_ns <= self.t_ns[-1])
        j = np.clip(np.searchsorted(self.t_ns, t_ns, side="right"), 1, len(self) - 1)
        span = (self.t_ns[j] - self.t_ns[j - 1]) * 1e-9
        exact = self.t_ns[j - 1] == t_ns
        return inside & ((span <= self.max_interp_gap_s) | exact)

    def interpolate(self, t_ns: np.ndarray, *, strict: bool = True) -> "GroundTruth":
        """Poses at ``t_ns``: slerp for rotation, linear for the vectors.

        Refuses to bridge a gap or extrapolate: with ``strict`` a query outside
        coverage raises :class:`DataError`; otherwise those rows are NaN.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64)
        ok = self.covered(t_ns)
        if strict and not np.all(ok):
            bad = int(t_ns[np.argmin(ok)])
            raise DataError("ground truth", f"no pose at t={bad} ns: outside the ground-truth "
                            f"span [{self.t_ns[0]}, {self.t_ns[-1]}] or inside a gap longer "
                            f"than {self.max_interp_gap_s:.3f} s")
        j = np.clip(np.searchsorted(self.t_ns, t_ns, side="right"), 1, len(self) - 1)
        i = j - 1
        # Integer differences first: no precision loss on 1e18 ns stamps.
        alpha = ((t_ns - self.t_ns[i]).astype(np.float64)
                 / (self.t_ns[j] - self.t_ns[i]).astype(np.float64))
        alpha = np.clip(alpha, 0.0, 1.0)

        def lerp(x: np.ndarray | None) -> np.ndarray | None:
            if x is None:
                return None
            y = x[i] + alpha[:, None] * (x[j] - x[i])
            y[~ok] = np.nan
            return y

        q = so3.slerp(self.q_WB_wxyz[i], self.q_WB_wxyz[j], alpha)
        q[~ok] = np.nan
        return GroundTruth(t_ns, lerp(self.p_WB), q, lerp(self.v_WB), lerp(self.b_g),
                           lerp(self.b_a), self.gap_threshold_s)


@dataclass
class Sequence:
    """One recording: IMU, optional ground truth, camera stamps, images and calibration."""

    name: str
    path: Path
    imu: ImuSamples
    noise: ImuNoise
    gt: GroundTruth | None = None
    cam_t_ns: np.ndarray | None = None
    image_paths: list[Path] | None = None
    calib: CameraCalib | None = None
    dataset: str = "unknown"  # 'euroc', 'tumvi', 'sim', 'bag', ...
    notes: list[str] = field(default_factory=list)

    @property
    def t0_ns(self) -> int:
        """Reference stamp for float seconds: the first IMU sample."""
        return int(self.imu.t_ns[0])

    @property
    def duration_s(self) -> float:
        return float(seconds(self.imu.t_ns[-1], self.t0_ns))
