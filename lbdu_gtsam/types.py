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
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError

GRAVITY_MPS2 = 9.81


def seconds(t_ns: np.ndarray | int, t0_ns: int) -> np.ndarray:
    """Float64 seconds of ``t_ns`` relative to ``t0_ns`` (integer subtraction first)."""
    return (np.asarray(t_ns, dtype=np.int64) - np.int64(t0_ns)).astype(np.float64) * 1e-9


def decimal_seconds_to_ns(text: str) -> int:
    """Decimal seconds (``"1403636579.7635555"``, ``"1.4e9"``) -> int ns, exactly as written.

    ``Decimal`` keeps every digit (a float64 holds ~16, stamps in s have up to 19);
    digits below 1 ns are rounded half-even. Raises ``ValueError`` for text that is
    not a finite number or does not fit int64 ns.
    """
    try:
        d = Decimal(text.strip())
    except InvalidOperation:
        raise ValueError(f"not a decimal number: {text!r}") from None
    if not d.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    ns = int((d * 1_000_000_000).to_integral_value())
    if not -2**63 <= ns < 2**63:
        raise ValueError(f"{text!r} s does not fit int64 ns")
    return ns


def median_rate_hz(t_ns: np.ndarray) -> float:
    """Rate, Hz, from the median stamp spacing (robust to dropouts); NaN below 2 stamps."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(t_ns) < 2:
        return float("nan")
    return 1e9 / float(np.median(np.diff(t_ns)))


def check_increasing(where: str | Path, t_ns: np.ndarray, *, lines: np.ndarray | None = None,
                     field: str | None = None, item: str = "row") -> None:
    """Raise :class:`DataError` at the first stamp that repeats or goes back in time.

    The error names ``lines[i]`` (1-based file lines) when given, else ``item i``
    (0-based, e.g. ``"message"`` for a bag topic).
    """
    t_ns = np.asarray(t_ns)
    dt = np.diff(t_ns)
    bad = np.nonzero(dt <= 0)[0]
    if not len(bad):
        return
    i = int(bad[0]) + 1
    kind = "repeats" if dt[i - 1] == 0 else "goes backwards from"
    what = (f"timestamp {int(t_ns[i])} {kind} the previous one {int(t_ns[i - 1])} "
            "(expected strictly increasing stamps)")
    if lines is None:
        what = f"{item} {i}: {what}"
    raise DataError(where, what, line=None if lines is None else int(lines[i]), field=field)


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
        return median_rate_hz(self.t_ns)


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

    def white_psd(self) -> np.ndarray:
        """(6,) white-noise PSDs ``[g, g, g, a, a, a]``: (rad/s)^2/Hz and (m/s^2)^2/Hz."""
        return np.r_[np.full(3, self.gyro_noise ** 2), np.full(3, self.accel_noise ** 2)]

    def walk_psd(self) -> np.ndarray:
        """(6,) bias random-walk PSDs ``[g, g, g, a, a, a]``: (rad/s^2)^2/Hz, (m/s^3)^2/Hz."""
        return np.r_[np.full(3, self.gyro_walk ** 2), np.full(3, self.accel_walk ** 2)]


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
        from lbdu_gtsam.choices import DistortionModel

        object.__setattr__(self, "distortion_model", DistortionModel.parse(
            self.distortion_model, "camera calibration", "distortion_model"))

    @property
    def K(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth body poses: ``p_WB`` (N,3) m, ``q_WB_wxyz`` (N,4); optional
    ``v_WB`` (N,3) m/s, ``b_g`` (N,3) rad/s, ``b_a`` (N,3) m/s^2.

    ``t_ns`` (N,) int64 must strictly increase (checked: interpolation and gap
    search rely on it). ``gap_threshold_s`` overrides the largest spacing
    interpolation may bridge (see :attr:`max_interp_gap_s`); mocap has dropouts of seconds.
    """

    t_ns: np.ndarray
    p_WB: np.ndarray
    q_WB_wxyz: np.ndarray
    v_WB: np.ndarray | None = None
    b_g: np.ndarray | None = None
    b_a: np.ndarray | None = None
    gap_threshold_s: float | None = None

    def __post_init__(self) -> None:
        where = "ground truth"
        t = np.asarray(self.t_ns)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise DataError(where, f"expected (N,) integer ns stamps, got {t.dtype} {t.shape}",
                            field="t_ns")
        check_increasing(where, t, field="t_ns")
        for name, width in (("p_WB", 3), ("q_WB_wxyz", 4), ("v_WB", 3), ("b_g", 3), ("b_a", 3)):
            x = getattr(self, name)
            if x is not None and np.shape(x) != (len(t), width):
                raise DataError(where, f"expected shape ({len(t)}, {width}) to match {len(t)} "
                                f"stamps, got {np.shape(x)}", field=name)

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
        return max(4.0 / median_rate_hz(self.t_ns), 0.01)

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
        # A sample's own stamp is always covered, also at either end of a gap.
        exact = (self.t_ns[j - 1] == t_ns) | (self.t_ns[j] == t_ns)
        return inside & ((span <= self.max_interp_gap_s) | exact)

    def interpolate(self, t_ns: np.ndarray, *, strict: bool = True) -> "GroundTruth":
        """Poses at ``t_ns``: slerp for rotation, linear for the vectors.

        Refuses to bridge a gap or extrapolate: with ``strict`` a query outside
        coverage raises :class:`DataError`; otherwise those rows are NaN. The result is
        a :class:`GroundTruth` at ``t_ns``, so the queries must strictly increase.
        At a sample's own stamp the sample is returned unchanged.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64)
        check_increasing("ground-truth query", t_ns, field="t_ns")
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
            y[at] = x[k[at]]
            y[~ok] = np.nan
            return y

        # Queries on a sample's stamp get that sample bit for bit (quaternion sign included).
        k = np.minimum(np.searchsorted(self.t_ns, t_ns), len(self) - 1)
        at = self.t_ns[k] == t_ns
        q = so3.slerp(self.q_WB_wxyz[i], self.q_WB_wxyz[j], alpha)
        q[at] = self.q_WB_wxyz[k[at]]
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
    imu_sensor: str | None = None  # the IMU's name: its yaml's comment, Kalibr rostopic, bag topic

    @property
    def t0_ns(self) -> int:
        """Reference stamp for float seconds: the first IMU sample."""
        return int(self.imu.t_ns[0])

    @property
    def duration_s(self) -> float:
        return float(seconds(self.imu.t_ns[-1], self.t0_ns))
