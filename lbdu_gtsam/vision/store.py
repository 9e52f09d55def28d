"""Save and load :class:`FeatureTracks` as ``.npz`` (compact) or ``.csv`` (readable).

CSV: header ``t_ns,track,u_px,v_px,x_norm,y_norm,outlier``, one row per
observation in frame order; a frame with no observation is one row with only
``t_ns``; ``outlier`` is 0/1, or empty when unknown. Both are validated on load
(:meth:`FeatureTracks.check`), so a bad file is a :class:`DataError`, never a
silently wrong track set.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.vision.tracks import FeatureTracks

FORMAT = "lbdu-feature-tracks-1"
CSV_HEADER = ["t_ns", "track", "u_px", "v_px", "x_norm", "y_norm", "outlier"]
_ARRAYS = ("frame_t_ns", "obs_frame", "obs_track", "uv_px", "xy_norm")


def save_tracks(path: str | Path, tracks: FeatureTracks) -> None:
    """Write ``tracks`` to ``path``; the suffix (``.npz`` or ``.csv``) picks the format."""
    from lbdu_gtsam.io.atomic import atomic_path

    path = Path(path)
    if path.suffix not in (".npz", ".csv"):
        raise DataError(path, "unknown track file type (expected .npz or .csv)")
    with atomic_path(path) as tmp:
        if path.suffix == ".npz":
            arrays = {name: getattr(tracks, name) for name in _ARRAYS}
            if tracks.obs_outlier is not None:
                arrays["obs_outlier"] = tracks.obs_outlier
            np.savez_compressed(tmp, format=np.array(FORMAT), **arrays)
        else:
            _save_csv(tmp, tracks)


def load_tracks(path: str | Path) -> FeatureTracks:
    """Read tracks written by :func:`save_tracks`, validated."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found (expected feature tracks, .npz or .csv)")
    if path.suffix == ".npz":
        tracks = _load_npz(path)
    elif path.suffix == ".csv":
        tracks = _load_csv(path)
    else:
        raise DataError(path, "unknown track file type (expected .npz or .csv)")
    tracks.check(path)
    return tracks


def _load_npz(path: Path) -> FeatureTracks:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise DataError(path, f"not a readable .npz file ({e})") from None
    if str(data.get("format", "")) != FORMAT:
        raise DataError(path, f"expected format {FORMAT!r}, got {data.get('format')!r}",
                        field="format")
    for name in _ARRAYS:
        if name not in data:
            raise DataError(path, "missing array", field=name)
    try:
        return FeatureTracks(*(data[n] for n in _ARRAYS), data.get("obs_outlier"))
    except ValueError as e:
        raise DataError(path, str(e)) from None


def _save_csv(path: Path, tracks: FeatureTracks) -> None:
    offsets = tracks.frame_slices()
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_HEADER)
        for f, t in enumerate(tracks.frame_t_ns.tolist()):
            if offsets[f] == offsets[f + 1]:
                w.writerow([t, "", "", "", "", "", ""])
            for i in range(offsets[f], offsets[f + 1]):
                flag = "" if tracks.obs_outlier is None else int(tracks.obs_outlier[i])
                w.writerow([t, int(tracks.obs_track[i]), *(repr(float(v)) for v in tracks.uv_px[i]),
                            *(repr(float(v)) for v in tracks.xy_norm[i]), flag])


def _load_csv(path: Path) -> FeatureTracks:
    frame_t: list[int] = []
    obs_frame, obs_track, values, flags = [], [], [], []
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        if next(reader, None) != CSV_HEADER:
            raise DataError(path, f"expected header {','.join(CSV_HEADER)}", line=1)
        for line, row in enumerate(reader, start=2):
            if len(row) != len(CSV_HEADER):
                raise DataError(path, f"expected {len(CSV_HEADER)} fields, got {len(row)}",
                                line=line)
            try:
                t = int(row[0])
            except ValueError:
                raise DataError(path, f"expected an integer stamp, got {row[0]!r}", line=line,
                                field="t_ns") from None
            if not frame_t or t != frame_t[-1]:
                if frame_t and t < frame_t[-1]:
                    raise DataError(path, "stamps go backwards (expected rows in frame order)",
                                    line=line, field="t_ns")
                frame_t.append(t)
            if row[1] == "" and all(v == "" for v in row[2:]):
                continue  # a frame without observations
            try:
                obs_track.append(int(row[1]))
                values.append([float(v) for v in row[2:6]])
                if row[6] not in ("", "0", "1"):
                    raise ValueError(row[6])
                flags.append(None if row[6] == "" else row[6] == "1")
            except ValueError:
                raise DataError(path, "expected an integer track, four numbers and an "
                                "outlier flag 0/1 or empty", line=line) from None
            obs_frame.append(len(frame_t) - 1)
    if any(f is None for f in flags) and not all(f is None for f in flags):
        raise DataError(path, "outlier flags given for some rows only", field="outlier")
    v = np.asarray(values, dtype=np.float64).reshape(-1, 4)
    outlier = None if not flags or flags[0] is None else np.asarray(flags, dtype=bool)
    return FeatureTracks(np.asarray(frame_t, dtype=np.int64), np.asarray(obs_frame, dtype=np.int64),
                         np.asarray(obs_track, dtype=np.int64), v[:, :2], v[:, 2:], outlier)
