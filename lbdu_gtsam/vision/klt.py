"""KLT front end on real images (OpenCV).

Per frame: pyramidal Lucas-Kanade from the previous image, a forward-backward
check (track back and require the start point again), RANSAC on the fundamental
matrix of the *undistorted* points (scaled by fx to pixel units, so the
threshold is in px) to drop tracks that break epipolar geometry, then
Shi-Tomasi corners (``goodFeaturesToTrack``) away from the surviving tracks
when fewer than ``redetect_below * max_features`` are left. The distortion
protocol, if given, shifts each image (``warpAffine``) before tracking.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.progress import progress
from lbdu_gtsam.types import CameraCalib, seconds
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.protocols import ShiftRamp, pixel_shift_px, shift_image
from lbdu_gtsam.vision.tracks import FeatureTracks


@dataclass(frozen=True)
class KltConfig:
    """Front-end settings (px unless stated)."""

    max_features: int = 150
    redetect_below: float = 0.9      # detect when fewer than this fraction of max_features
    min_distance_px: float = 20.0    # between corners, and from existing tracks
    quality_level: float = 0.01
    block_size: int = 7
    win_size: int = 21
    pyramid_levels: int = 3
    fb_max_px: float = 0.5           # forward-backward round-trip error
    ransac_px: float = 1.0           # epipolar distance, undistorted px
    ransac_confidence: float = 0.999
    border_px: float = 8.0
    seed: int = 0                    # OpenCV's RNG (RANSAC), for reproducible runs


class KltTracker:
    """Stateful tracker; :meth:`run` processes a sequence of image files.

    ``frame_time_s`` holds the front end's time per frame (after reading the file),
    s; ``read_time_s`` the image decoding time.
    """

    def __init__(self, calib: CameraCalib, config: KltConfig | None = None,
                 distortion: ShiftRamp | None = None, t0_ns: int | None = None) -> None:
        self.calib = calib
        self.cfg = config or KltConfig()
        self.distortion = distortion
        self.t0_ns = t0_ns
        self.frame_time_s: list[float] = []
        self.read_time_s: list[float] = []
        self._prev: np.ndarray | None = None
        self._ids = np.zeros(0, dtype=np.int64)
        self._pts = np.zeros((0, 2), dtype=np.float32)
        self._next_id = 0

    def run(self, image_paths: list[Path], t_ns: np.ndarray) -> FeatureTracks:
        """Track through ``image_paths`` (stamps ``t_ns``, int64 ns)."""
        import cv2

        t_ns = np.asarray(t_ns, dtype=np.int64)
        if len(image_paths) != len(t_ns):
            raise DataError("KLT input", f"{len(image_paths)} images but {len(t_ns)} stamps")
        if self.t0_ns is None:
            self.t0_ns = int(t_ns[0])
        cv2.setRNGSeed(self.cfg.seed)
        frames, ids, uvs = [], [], []
        for k, (path, t) in enumerate(progress(zip(image_paths, t_ns), "KLT: images",
                                                total=len(t_ns), unit="image")):
            t_read = time.perf_counter()
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise DataError(path, "cannot read as an image")
            w, h = self.calib.resolution
            if image.shape != (h, w):
                raise DataError(path, f"image is {image.shape[1]}x{image.shape[0]}, expected "
                                f"{w}x{h} from the calibration")
            t_track = time.perf_counter()
            i, uv = self.track(image, int(t))
            self.frame_time_s.append(time.perf_counter() - t_track)
            self.read_time_s.append(t_track - t_read)
            frames.append(np.full(len(i), k, dtype=np.int64))
            ids.append(i)
            uvs.append(uv)
        uv = np.concatenate(uvs).astype(np.float64).reshape(-1, 2)
        return FeatureTracks(t_ns, np.concatenate(frames), np.concatenate(ids), uv,
                             camera.undistort(self.calib, uv))

    def track(self, image: np.ndarray, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """One grayscale frame -> (track ids, pixels (N,2)) seen in it."""
        import cv2

        cfg = self.cfg
        if self.distortion is not None:
            image = shift_image(image, float(pixel_shift_px(seconds(t_ns, self.t0_ns),
                                                            self.distortion)))
        if self._prev is not None and len(self._pts):
            lk = dict(winSize=(cfg.win_size, cfg.win_size), maxLevel=cfg.pyramid_levels - 1,
                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
            p0 = self._pts.reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev, image, p0, None, **lk)
            p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(image, self._prev, p1, None, **lk)
            p1, p0b = p1.reshape(-1, 2), p0b.reshape(-1, 2)
            fb = np.linalg.norm(p0b - self._pts, axis=1)
            ok = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < cfg.fb_max_px)
            ok &= camera.in_image(self.calib, p1, cfg.border_px)
            ok[ok] &= self._epipolar_inliers(self._pts[ok], p1[ok])
            self._ids, self._pts = self._ids[ok], p1[ok].astype(np.float32)
        if len(self._pts) < cfg.redetect_below * cfg.max_features:
            self._detect(image)
        self._prev = image
        return self._ids.copy(), self._pts.copy()

    def _epipolar_inliers(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        import cv2

        ok = np.ones(len(p0), dtype=bool)
        if len(p0) < 8:
            return ok
        fx = float(self.calib.intrinsics[0])
        x0 = camera.undistort(self.calib, p0) * fx
        x1 = camera.undistort(self.calib, p1) * fx
        finite = np.isfinite(x0).all(axis=1) & np.isfinite(x1).all(axis=1)
        ok &= finite
        if finite.sum() < 8:
            return ok
        _, mask = cv2.findFundamentalMat(x0[finite], x1[finite], cv2.FM_RANSAC,
                                         self.cfg.ransac_px, self.cfg.ransac_confidence)
        if mask is not None:  # None: RANSAC found no model; keep the LK result
            ok[finite] = mask.ravel().astype(bool)
        return ok

    def _detect(self, image: np.ndarray) -> None:
        import cv2

        cfg = self.cfg
        mask = np.zeros_like(image)
        b = int(np.ceil(cfg.border_px))
        h, w = mask.shape
        mask[b:h - b, b:w - b] = 255  # not [b:-b]: empty for b = 0
        for u, v in self._pts:
            cv2.circle(mask, (int(round(u)), int(round(v))), int(cfg.min_distance_px), 0, -1)
        need = cfg.max_features - len(self._pts)
        corners = cv2.goodFeaturesToTrack(image, need, cfg.quality_level, cfg.min_distance_px,
                                          mask=mask, blockSize=cfg.block_size)
        if corners is None:
            return
        corners = corners.reshape(-1, 2).astype(np.float32)
        self._pts = np.concatenate([self._pts, corners])
        self._ids = np.concatenate([self._ids, self._next_id + np.arange(len(corners))])
        self._next_id += len(corners)


def track_klt(image_paths: list[Path], t_ns: np.ndarray, calib: CameraCalib,
              config: KltConfig | None = None, distortion: ShiftRamp | None = None,
              t0_ns: int | None = None) -> FeatureTracks:
    """KLT tracks through the images; ``distortion`` ramp times are from ``t0_ns``
    (default: the first image; pass ``Sequence.t0_ns`` to match the other sources).
    Use :class:`KltTracker` directly for the per-frame timing."""
    return KltTracker(calib, config, distortion, t0_ns).run(image_paths, t_ns)
