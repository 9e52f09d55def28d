"""``lbdu features show``: the tracks seen in one frame, with short trails of where
each was in the frames before, drawn over the camera image where there is one.

Pixels are the tracks' ``uv_px`` (distorted, what the detector saw), so they land on
the raw image. Figures are ``matplotlib.figure.Figure`` objects (Agg), no pyplot state.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.vision.tracks import FeatureTracks

DPI = 100


@dataclass(frozen=True)
class FrameTracks:
    """Frame ``frame`` of a track set: current pixels ``uv_px`` (N,2) of its ``track_ids``,
    ``trails`` (one (L_i,2) array per track, oldest first, ending at the current pixel),
    ``outlier`` (N,) bool or None where nobody knows."""

    frame: int
    t_ns: int
    track_ids: np.ndarray
    uv_px: np.ndarray
    trails: list[np.ndarray]
    outlier: np.ndarray | None


def frame_tracks(tracks: FeatureTracks, frame: int, trail: int, where: str | Path) -> FrameTracks:
    """The tracks of ``frame`` with their positions over up to ``trail`` frames before it."""
    if not 0 <= frame < tracks.num_frames:
        raise DataError("--frame", f"frame {frame} is out of range: {where} has "
                        f"{tracks.num_frames} frames, expected 0..{tracks.num_frames - 1}")
    if trail < 0:
        raise DataError("--trail", f"expected a number of frames >= 0, got {trail}")
    now = tracks.obs_frame == frame
    ids = tracks.obs_track[now]
    window = (tracks.obs_frame >= frame - trail) & (tracks.obs_frame <= frame) & \
        np.isin(tracks.obs_track, ids)
    # Rows sorted by track, then frame: each track's trail is one contiguous run.
    rows = np.nonzero(window)[0]
    rows = rows[np.lexsort((tracks.obs_frame[rows], tracks.obs_track[rows]))]
    cuts = np.nonzero(np.diff(tracks.obs_track[rows]))[0] + 1
    trails = np.split(tracks.uv_px[rows], cuts) if len(rows) else []
    order = np.argsort(ids)  # the trails come out in track-id order
    outlier = None if tracks.obs_outlier is None else tracks.obs_outlier[now][order]
    return FrameTracks(frame, int(tracks.frame_t_ns[frame]), ids[order], tracks.uv_px[now][order],
                       trails, outlier)


def frame_figure(ft: FrameTracks, image: np.ndarray | None, size_px: tuple[int, int],
                 title: str):
    """The frame's tracks over ``image`` (grayscale, or None: a blank ``size_px`` (w,h))."""
    from matplotlib.figure import Figure

    w, h = size_px
    head_in = 0.5  # room for the two-line title above the image
    fig = Figure(figsize=(w / DPI, h / DPI + head_in), dpi=DPI)
    ax = fig.add_axes((0.0, 0.0, 1.0, h / (h + head_in * DPI)))
    if image is not None:
        ax.imshow(image, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
    else:
        ax.set_facecolor("0.15")
    for trail in ft.trails:
        ax.plot(trail[:, 0], trail[:, 1], color="orange", lw=1.5)
    bad = np.zeros(len(ft.uv_px), bool) if ft.outlier is None else ft.outlier
    ax.plot(ft.uv_px[~bad, 0], ft.uv_px[~bad, 1], "o", ms=6, mew=1.5, mfc="none", color="lime",
            label=f"track ({int((~bad).sum())})")
    if bad.any():
        ax.plot(ft.uv_px[bad, 0], ft.uv_px[bad, 1], "x", ms=6, mew=1.5, color="red",
                label=f"known outlier ({int(bad.sum())})")
    ax.plot([], [], color="orange", lw=1.5, label="trail: previous frames")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)  # image rows grow downwards
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="lower right", fontsize=7, framealpha=0.7)
    fig.suptitle(title, fontsize=9, y=1.0 - 0.05 / (h / DPI + head_in), va="top")
    return fig


def image_at(image_paths: list[Path], cam_t_ns: np.ndarray, t_ns: int) -> np.ndarray | None:
    """The grayscale image stamped ``t_ns``, or None when there is none."""
    import cv2

    n = len(image_paths)
    i = int(np.searchsorted(cam_t_ns[:n], t_ns))
    if i >= n or int(cam_t_ns[i]) != t_ns:
        return None
    image = cv2.imread(str(image_paths[i]), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DataError(image_paths[i], "cannot read as an image")
    return image
