"""Gaps in the IMU stream: find them, refuse them, or say how the estimators bridge them.

A gap is an interval between consecutive IMU samples longer than ``max_gap_s``
(default :data:`IMU_GAP_PERIODS` times the stream's median interval: 25 ms at
200 Hz). The shared EuRoC and TUM-VI sequences have none: their longest interval
is 5.000 ms (EuRoC) and 5.037 ms (TUM-VI, median 5.016 ms), 1.004 times the median.

``--imu-gaps error`` (default) stops with a :class:`~lbdu_gtsam.errors.DataError`
naming the first gap. ``--imu-gaps bridge`` lets the estimators go on: over a gap
the mean is carried by the last sample held, whatever the integration scheme
(:mod:`lbdu_gtsam.integration`: the densities below were set for it, and the midpoint
rule's mean across a gap, with its end sample turned by the mean rate over the whole
gap, made both estimators diverge on the test below) and the bias is held, but the
held sample says little about the motion over a long interval, so its noise density
is replaced by the
bridge's: an attitude random walk of :data:`BRIDGE_GYRO_PSD` and a velocity
random walk of :data:`BRIDGE_ACCEL_PSD` (white rate and acceleration errors),
i.e. after a gap of ``T`` s ``sigma_theta = 0.2 sqrt(T)`` rad and
``sigma_v = sqrt(T)`` m/s, ``sigma_p = sqrt(T^3 / 3)`` m: 0.14 rad, 0.71 m/s,
0.2 m for 0.5 s. The MSCKF uses these densities in its process noise (its
covariance grows by the unpropagated interval); the smoother in the preintegrated
IMU factor across the gap, which becomes a weak motion prior that vision
re-anchors. The values were set on MH_04 (0.5 s gap 20 s in, 40 s run, simulated
tracks) with the smoother's vision on distorted pixels: tighter densities (0.1,
0.5) and (0.05, 0.25) let the held sample pull the accel bias past its plausible
range (a window reset, 187 of them for the tighter), (0.1, 1.0) kept the smoother
at 4.4 times its gap-free APE; with these the MSCKF stays at 1.53 and the smoother
at 1.93 times their gap-free APE (``tests/test_imu_gaps.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam.choices import ImuGapMode
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import seconds

IMU_GAP_PERIODS = 5.0
BRIDGE_GYRO_PSD = 0.2 ** 2    # (rad/s)^2/Hz
BRIDGE_ACCEL_PSD = 1.0 ** 2   # (m/s^2)^2/Hz


@dataclass(frozen=True)
class ImuGapOptions:
    """``max_gap_s``: longest interval that is not a gap (None: ``IMU_GAP_PERIODS``
    times the median interval); ``mode``: what a gap does."""

    max_gap_s: float | None = None
    mode: ImuGapMode = ImuGapMode.ERROR

    def __post_init__(self) -> None:
        if self.max_gap_s is not None and not (np.isfinite(self.max_gap_s)
                                               and self.max_gap_s > 0):
            raise DataError("--max-imu-gap", f"expected a positive number of seconds, got "
                            f"{self.max_gap_s!r}")
        object.__setattr__(self, "mode", ImuGapMode.parse(self.mode, "--imu-gaps"))


@dataclass(frozen=True)
class ImuGap:
    """The interval after IMU sample ``k`` (stamp ``t_ns``), ``start_s`` s after the
    sequence start, ``length_s`` s long."""

    k: int
    t_ns: int
    start_s: float
    length_s: float

    def to_json(self) -> dict:
        return {"start_s": self.start_s, "length_s": self.length_s, "t_ns": self.t_ns}


def find_gaps(t_ns: np.ndarray, t0_ns: int, max_gap_s: float | None = None,
              span_ns: tuple[int, int] | None = None) -> list[ImuGap]:
    """The gaps of the stamps ``t_ns`` (N,) that overlap ``span_ns`` (all by default)."""
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) < 2:
        return []
    dt = np.diff(t)
    limit_ns = (IMU_GAP_PERIODS * float(np.median(dt)) if max_gap_s is None
                else max_gap_s * 1e9)
    hit = dt > limit_ns
    if span_ns is not None:
        hit &= (t[1:] > span_ns[0]) & (t[:-1] < span_ns[1])
    return [ImuGap(int(k), int(t[k]), float(seconds(t[k], t0_ns)), float(dt[k]) * 1e-9)
            for k in np.flatnonzero(hit)]


def check_gaps(t_ns: np.ndarray, t0_ns: int, opts: ImuGapOptions,
               span_ns: tuple[int, int] | None = None, bridgeable: bool = True
               ) -> list[ImuGap]:
    """The gaps to bridge; a :class:`DataError` naming the first one unless bridging
    (``bridgeable``: whether the message offers ``--imu-gaps bridge``)."""
    gaps = find_gaps(t_ns, t0_ns, opts.max_gap_s, span_ns)
    if gaps and opts.mode is not ImuGapMode.BRIDGE:
        g = gaps[0]
        limit = ("--max-imu-gap" if opts.max_gap_s is not None
                 else f"{IMU_GAP_PERIODS:g} x the median interval")
        raise DataError("IMU samples", f"{len(gaps)} gap(s) longer than {limit}; the first, "
                        f"{g.start_s:.3f} s after the sequence start (t_ns {g.t_ns}), lasts "
                        f"{g.length_s:.3f} s ("
                        + ("use --imu-gaps bridge to go on across gaps, or " if bridgeable
                           else "") + "raise --max-imu-gap)")
    return gaps


def bridge_psd(psd: np.ndarray) -> np.ndarray:
    """The (6,) [gyro, accel] noise densities over a bridged gap, for a sample's ``psd``."""
    return np.maximum(np.asarray(psd, dtype=float),
                      np.r_[np.full(3, BRIDGE_GYRO_PSD), np.full(3, BRIDGE_ACCEL_PSD)])
