"""Visual degradation protocols of the paper (Sec. V-C outage, V-D distortion).

Times are seconds relative to the sequence start ``t0_ns`` (see
:func:`lbdu_gtsam.types.seconds`); the IMU is never touched.

- **Outage** ``(start_s, duration_s)``: every camera frame with
  ``start_s <= t < start_s + duration_s`` is *dropped* (the camera messages are
  removed, as in the paper), so an estimator sees no frame at all and propagates
  on the IMU alone. A front end that lost its images for that long cannot keep
  its tracks, so a track seen on both sides gets a new id after the outage.
- **Distortion**: a horizontal pixel shift ramp (:class:`ShiftRamp`): from
  ``start_s`` on, every ``period_s`` a window of ``duration_s`` in which the
  image content moves right by ``max_px * (t - t_window) / duration_s``. On
  tracks it shifts ``uv_px`` and re-undistorts ``xy_norm``; on images,
  :func:`shift_image` does it with ``cv2.warpAffine`` before tracking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import CameraCalib, seconds
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.tracks import FeatureTracks


@dataclass(frozen=True)
class ShiftRamp:
    """Repeating horizontal shift ramp, s and px. Defaults: the paper's (Sec. V-D)."""

    start_s: float = 15.0
    duration_s: float = 5.0
    period_s: float = 15.0
    max_px: float = 10.0


PAPER_RAMP = ShiftRamp()


def pixel_shift_px(t_s: np.ndarray | float, ramp: ShiftRamp = PAPER_RAMP) -> np.ndarray:
    """Horizontal shift (px, +u = right) at times ``t_s`` (s from the sequence start).

    Paper ramp: 0 before 15 s, 5 px at 17.5 s, 0 from 20 s to 30 s, 5 px at 32.5 s.
    """
    t = np.asarray(t_s, dtype=np.float64)
    phase = np.mod(t - ramp.start_s, ramp.period_s)
    inside = (t >= ramp.start_s) & (phase < ramp.duration_s)
    return np.where(inside, ramp.max_px * phase / ramp.duration_s, 0.0)


def parse_outage(spec: str) -> tuple[float, float]:
    """``"START:DURATION"`` in seconds (e.g. ``"50:10"``) -> ``(50.0, 10.0)``."""
    parts = str(spec).split(":")
    try:
        start, duration = (float(p) for p in parts)
    except ValueError:
        raise DataError("--outage", f"expected START:DURATION in seconds (e.g. 50:10), "
                        f"got {spec!r}") from None
    if not (np.isfinite(start) and np.isfinite(duration)) or start < 0 or duration <= 0:
        raise DataError("--outage", f"expected START >= 0 and DURATION > 0, got {spec!r}")
    return start, duration


def parse_distortion(spec: str) -> ShiftRamp:
    """``"paper"`` or ``"START:DURATION:PERIOD:MAX_PX"`` -> :class:`ShiftRamp`."""
    if spec == "paper":
        return PAPER_RAMP
    try:
        start, duration, period, max_px = (float(p) for p in str(spec).split(":"))
    except ValueError:
        raise DataError("--distortion", f"expected 'paper' or START:DURATION:PERIOD:MAX_PX, "
                        f"got {spec!r}") from None
    if not (start >= 0 and 0 < duration <= period and np.isfinite(max_px)):
        raise DataError("--distortion", f"expected START >= 0, 0 < DURATION <= PERIOD, got {spec!r}")
    return ShiftRamp(start, duration, period, max_px)


def apply_outage(tracks: FeatureTracks, start_s: float, duration_s: float,
                 t0_ns: int) -> FeatureTracks:
    """Drop the frames in ``[start_s, start_s + duration_s)``; tracks spanning it are split."""
    t = seconds(tracks.frame_t_ns, t0_ns)
    inside = (t >= start_s) & (t < start_s + duration_s)
    if not np.any(inside):
        return tracks
    out = tracks.keep_frames(~inside)
    # Stamps increase, so the dropped frames are contiguous: the first frame after the
    # outage takes the index of the first dropped one.
    after = out.obs_frame >= int(np.argmax(inside))
    seen_before = np.isin(out.obs_track, out.obs_track[~after])
    resumed = after & seen_before
    if np.any(resumed):
        out.obs_track = out.obs_track.copy()
        out.obs_track[resumed] += int(tracks.obs_track.max()) + 1
    return out


def apply_distortion(tracks: FeatureTracks, calib: CameraCalib, t0_ns: int,
                     ramp: ShiftRamp = PAPER_RAMP) -> FeatureTracks:
    """Shift ``uv_px`` by the ramp and re-undistort ``xy_norm`` from the shifted pixels.

    Observations pushed outside the image are dropped, as a detector on the
    shifted image (black border from ``warpAffine``) would not see them.
    """
    t = seconds(tracks.frame_t_ns[tracks.obs_frame], t0_ns)
    uv = tracks.uv_px.copy()
    uv[:, 0] += pixel_shift_px(t, ramp)
    xy = camera.undistort(calib, uv)
    keep = camera.in_image(calib, uv) & np.isfinite(xy).all(axis=1)
    shifted = FeatureTracks(tracks.frame_t_ns, tracks.obs_frame, tracks.obs_track, uv, xy,
                            tracks.obs_outlier)
    return shifted.select(keep)


def apply_protocols(tracks: FeatureTracks, calib: CameraCalib, t0_ns: int,
                    outage: tuple[float, float] | str | None = None,
                    distortion: ShiftRamp | str | None = None) -> FeatureTracks:
    """Distortion (if any), then outage (if any); the two commute."""
    if distortion is not None:
        ramp = parse_distortion(distortion) if isinstance(distortion, str) else distortion
        tracks = apply_distortion(tracks, calib, t0_ns, ramp)
    if outage is not None:
        start_s, duration_s = parse_outage(outage) if isinstance(outage, str) else outage
        tracks = apply_outage(tracks, start_s, duration_s, t0_ns)
    return tracks


def shift_image(image: np.ndarray, shift_px: float) -> np.ndarray:
    """The image content moved right by ``shift_px`` (bilinear, black border)."""
    import cv2

    if shift_px == 0.0:
        return image
    M = np.array([[1.0, 0.0, shift_px], [0.0, 1.0, 0.0]])
    h, w = image.shape[:2]
    return cv2.warpAffine(image, M, (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
