"""``FeatureTracks``: the one visual-measurement type both estimators consume."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FeatureTracks:
    """Feature observations, one row per (frame, track).

    - ``frame_t_ns`` (F,) int64, strictly increasing camera stamps.
    - ``obs_frame`` (M,) index into ``frame_t_ns``; rows sorted by frame.
    - ``obs_track`` (M,) int64 track id, unique within a frame.
    - ``uv_px`` (M,2) distorted pixel coordinates (what a detector sees).
    - ``xy_norm`` (M,2) undistorted normalized coordinates ``(X/Z, Y/Z)`` in the camera frame.
    """

    frame_t_ns: np.ndarray
    obs_frame: np.ndarray
    obs_track: np.ndarray
    uv_px: np.ndarray
    xy_norm: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.obs_frame)
        for name in ("obs_track", "uv_px", "xy_norm"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"FeatureTracks.{name} has {len(getattr(self, name))} rows, "
                                 f"expected {n}")

    @property
    def num_frames(self) -> int:
        return len(self.frame_t_ns)

    def frame_slices(self) -> np.ndarray:
        """(F+1,) offsets: rows of frame i are ``offsets[i]:offsets[i+1]``."""
        return np.searchsorted(self.obs_frame, np.arange(self.num_frames + 1), side="left")

    def select(self, keep: np.ndarray) -> "FeatureTracks":
        """Rows where ``keep`` (M,) is true; frames are kept (possibly empty)."""
        return FeatureTracks(self.frame_t_ns, self.obs_frame[keep], self.obs_track[keep],
                             self.uv_px[keep], self.xy_norm[keep])
