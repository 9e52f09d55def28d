"""Rest detection from feature motion, shared by the MSCKF and the smoother.

At rest the features do not move in the image, so they have no parallax: the
vision factors are degenerate and the estimate would drift on the IMU alone.
Both estimators then apply a zero-velocity constraint, with the settings of
:class:`RestOptions`. The test: the median displacement of the features seen in
two frames (``RestOptions.frames`` apart) is below
``max(RestOptions.disparity_px, 2 sigma_px)``. Pixel noise alone moves a static
feature by a median of ``sqrt(2) sqrt(2 ln 2) sigma_px = 1.67 sigma_px`` (the
norm of the difference of two noisy positions, Rayleigh distributed), while
motion accumulates over the frames.

Displacements are measured on undistorted normalized coordinates ``xy_norm`` and
stated in pixels through ``fx`` (so radtan and equidistant cameras share one test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam.vision.tracks import FeatureTracks


@dataclass(frozen=True)
class RestOptions:
    """Rest test and zero-velocity constraint, one set for both estimators.

    ``frames``: frames between the two compared; ``disparity_px``: floor of the
    threshold in px (0: rest detection off); ``min_tracks``: tracks seen in both
    frames needed to call rest; ``sigma_mps``: std (m/s) of the ``v = 0`` constraint.
    ``problem.options.rest`` (:class:`~lbdu_gtsam.options.EstimatorOptions`).
    """

    frames: int = 5
    disparity_px: float = 0.5
    min_tracks: int = 10
    sigma_mps: float = 0.01

    @property
    def enabled(self) -> bool:
        return self.disparity_px > 0


def rest_threshold_px(sigma_px: float, min_disparity_px: float) -> float:
    """The median displacement (px) below which the camera is taken to be at rest."""
    return max(min_disparity_px, 2.0 * sigma_px)


def at_rest(xy_then: np.ndarray, xy_now: np.ndarray, fx: float, *, sigma_px: float,
            rest: RestOptions = RestOptions()) -> bool:
    """Whether the features (rows matched by track: ``xy_then[i]`` and ``xy_now[i]``
    are one track, (N,2) normalized coordinates) moved by a median of less than
    :func:`rest_threshold_px` pixels, over at least ``rest.min_tracks`` tracks."""
    xy_then, xy_now = np.asarray(xy_then, dtype=float), np.asarray(xy_now, dtype=float)
    if len(xy_now) < rest.min_tracks or not len(xy_now):
        return False
    d = np.hypot(xy_now[:, 0] - xy_then[:, 0], xy_now[:, 1] - xy_then[:, 1])
    return float(np.median(d)) * fx < rest_threshold_px(sigma_px, rest.disparity_px)


def matched_observations(tracks: FeatureTracks, frame_then: int, frame_now: int,
                         offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(xy_then, xy_now)`` (N,2) normalized coordinates of the tracks seen in both
    frames (indices into ``tracks.frame_t_ns``), matched by track id.
    ``offsets``: ``tracks.frame_slices()``, when the caller already has it."""
    if offsets is None:
        offsets = tracks.frame_slices()
    a = slice(int(offsets[frame_then]), int(offsets[frame_then + 1]))
    b = slice(int(offsets[frame_now]), int(offsets[frame_now + 1]))
    _, ia, ib = np.intersect1d(tracks.obs_track[a], tracks.obs_track[b], assume_unique=True,
                               return_indices=True)
    return tracks.xy_norm[a][ia], tracks.xy_norm[b][ib]


def rest_frames(tracks: FeatureTracks, fx: float, *, sigma_px: float = 1.0,
                rest: RestOptions = RestOptions()) -> np.ndarray:
    """(F,) bool: frame ``f`` is at rest by :func:`at_rest` against frame
    ``f - rest.frames`` (False for the first ``rest.frames`` frames, which have no
    such frame). Causal: frame ``f``'s answer uses only frames up to ``f``."""
    offsets = tracks.frame_slices()
    out = np.zeros(tracks.num_frames, dtype=bool)
    for f in range(rest.frames, tracks.num_frames):
        xy_then, xy_now = matched_observations(tracks, f - rest.frames, f, offsets)
        out[f] = at_rest(xy_then, xy_now, fx, sigma_px=sigma_px, rest=rest)
    return out
