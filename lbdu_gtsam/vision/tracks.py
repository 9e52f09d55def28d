"""``FeatureTracks``: the one visual-measurement type both estimators consume."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import check_increasing


@dataclass
class FeatureTracks:
    """Feature observations, one row per (frame, track).

    - ``frame_t_ns`` (F,) int64, strictly increasing camera stamps.
    - ``obs_frame`` (M,) index into ``frame_t_ns``; rows sorted by frame.
    - ``obs_track`` (M,) int64 track id, unique within a frame.
    - ``uv_px`` (M,2) distorted pixel coordinates (what a detector sees).
    - ``xy_norm`` (M,2) undistorted normalized coordinates ``(X/Z, Y/Z)`` in the camera frame.
    - ``obs_outlier`` (M,) bool or None: known deliberate outliers (simulated data
      only; None where nobody knows, e.g. a real front end).
    """

    frame_t_ns: np.ndarray
    obs_frame: np.ndarray
    obs_track: np.ndarray
    uv_px: np.ndarray
    xy_norm: np.ndarray
    obs_outlier: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.obs_frame)
        names = ["obs_track", "uv_px", "xy_norm"] + (["obs_outlier"] if self.obs_outlier is not None
                                                      else [])
        for name in names:
            if len(getattr(self, name)) != n:
                raise ValueError(f"FeatureTracks.{name} has {len(getattr(self, name))} rows, "
                                 f"expected {n}")

    @property
    def num_frames(self) -> int:
        return len(self.frame_t_ns)

    @property
    def num_obs(self) -> int:
        return len(self.obs_frame)

    def frame_slices(self) -> np.ndarray:
        """(F+1,) offsets: rows of frame i are ``offsets[i]:offsets[i+1]``."""
        return np.searchsorted(self.obs_frame, np.arange(self.num_frames + 1), side="left")

    def select(self, keep: np.ndarray) -> "FeatureTracks":
        """Rows where ``keep`` (M,) is true; frames are kept (possibly empty)."""
        return FeatureTracks(self.frame_t_ns, self.obs_frame[keep], self.obs_track[keep],
                             self.uv_px[keep], self.xy_norm[keep],
                             None if self.obs_outlier is None else self.obs_outlier[keep])

    def keep_frames(self, keep: np.ndarray) -> "FeatureTracks":
        """Only the frames where ``keep`` (F,) is true, with their rows; frames renumbered."""
        keep = np.asarray(keep, dtype=bool)
        new_index = np.cumsum(keep) - 1
        rows = keep[self.obs_frame]
        out = self.select(rows)
        out.frame_t_ns = self.frame_t_ns[keep]
        out.obs_frame = new_index[self.obs_frame[rows]]
        return out

    def track_lengths(self) -> dict[int, int]:
        """Observations per track id."""
        ids, counts = np.unique(self.obs_track, return_counts=True)
        return dict(zip(ids.tolist(), counts.tolist()))

    def summary(self) -> dict[str, float]:
        """Frames, observations, tracks, tracks per frame (mean/min/max), mean track length."""
        per_frame = np.diff(self.frame_slices())
        lengths = np.array(list(self.track_lengths().values()) or [0])
        return {"frames": self.num_frames, "observations": self.num_obs,
                "tracks": int(len(np.unique(self.obs_track))),
                "tracks_per_frame_mean": float(per_frame.mean()) if len(per_frame) else 0.0,
                "tracks_per_frame_min": int(per_frame.min()) if len(per_frame) else 0,
                "tracks_per_frame_max": int(per_frame.max()) if len(per_frame) else 0,
                "mean_track_length": float(lengths.mean())}

    def check(self, where: str | Path) -> None:
        """Raise :class:`DataError` naming ``where`` unless every invariant above holds."""
        def fail(field: str, what: str) -> None:
            raise DataError(where, what, field=field)

        for name, ndim in (("frame_t_ns", 1), ("obs_frame", 1), ("obs_track", 1),
                           ("uv_px", 2), ("xy_norm", 2)):
            a = np.asarray(getattr(self, name))
            if a.ndim != ndim or (ndim == 2 and a.shape[1] != 2):
                fail(name, f"expected shape {'(N,)' if ndim == 1 else '(N,2)'}, got {a.shape}")
        for name in ("frame_t_ns", "obs_frame", "obs_track"):
            if not np.issubdtype(np.asarray(getattr(self, name)).dtype, np.integer):
                fail(name, f"expected integers, got {np.asarray(getattr(self, name)).dtype}")
        check_increasing(where, self.frame_t_ns, field="frame_t_ns", item="frame")
        if self.num_obs:
            if self.obs_frame.min() < 0 or self.obs_frame.max() >= self.num_frames:
                fail("obs_frame", f"expected indices in [0, {self.num_frames})")
            if np.any(np.diff(self.obs_frame) < 0):
                fail("obs_frame", "expected rows sorted by frame")
            pairs = np.column_stack([self.obs_frame, self.obs_track])
            if len(np.unique(pairs, axis=0)) != self.num_obs:
                fail("obs_track", "expected each track id at most once per frame")
        for name in ("uv_px", "xy_norm"):
            if not np.all(np.isfinite(getattr(self, name))):
                fail(name, "expected finite values")
        if self.obs_outlier is not None and np.asarray(self.obs_outlier).dtype != bool:
            fail("obs_outlier", "expected booleans")
