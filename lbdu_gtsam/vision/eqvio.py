"""Reader for EqVIO-style feature-track CSVs (``feature_tracks_eqvio_30s.csv``).

Columns: ``row_type,t_abs,t_rel,seq,frame_idx,landmark_id,gx..az,bgx..baz,u_norm,v_norm,key,value``.
``meta`` rows carry ``key,value`` settings (``camera_fx``.., ``T_ci_tx``.., ``T_ci_qw``..),
``vision_feature`` rows one landmark in one frame in undistorted normalized
coordinates, ``imu`` rows the IMU (ignored here: the sequence's ``imu0`` has it).

Nothing is cleaned: the source tracker's outliers (e.g. its association jumps)
come through as they are, for the estimator's gating to handle.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from lbdu_gtsam import se3, so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import CameraCalib, decimal_seconds_to_ns
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.tracks import FeatureTracks

_COLUMNS = ("row_type", "t_abs", "frame_idx", "landmark_id", "u_norm", "v_norm", "key", "value")
SNAP_TOLERANCE_NS = 1_000_000  # a frame stamp must lie this close to a camera stamp


def is_eqvio_csv(path: Path) -> bool:
    """Whether ``path`` is an EqVIO csv (its first column is ``row_type``), not saved tracks."""
    if Path(path).suffix != ".csv":
        return False
    with open(path, errors="replace") as f:
        return f.readline().lstrip().startswith("row_type")


def read_eqvio_tracks(csv_path: str | Path, *, calib: CameraCalib | None = None,
                      cam_t_ns: np.ndarray | None = None) -> tuple[FeatureTracks, dict[str, Any]]:
    """Tracks and meta settings of an EqVIO CSV.

    ``xy_norm`` is the file's ``u_norm, v_norm``. ``uv_px`` is ``xy_norm`` distorted
    through ``calib`` (the sequence's real camera model) when given; without it,
    through the meta pinhole intrinsics with no distortion (``meta['uv_px_model']``
    says which). ``t_abs`` (decimal seconds, about 0.1 us resolution) is snapped to
    the nearest of ``cam_t_ns`` when given (the images' exact stamps; farther than
    1 ms is an error), else rounded to the nanosecond.

    ``meta`` holds every meta key (numbers as float) plus ``T_BC`` (4,4): the
    ``T_ci_*`` extrinsics, the camera pose in the IMU frame, and
    ``uv_px_outside_image``: how many observations map outside the image (469 of
    13,316 in the V1_01 file: its ``u_norm`` reaches 1.28, beyond the 1.15 of the
    image corners; they are kept as the source wrote them).
    """
    path = Path(csv_path)
    meta, frames = _parse(path)
    if not frames:
        raise DataError(path, "no vision_feature rows (expected one per tracked landmark)")

    idx = sorted(frames)
    t_ns = np.array([frames[i][0] for i in idx], dtype=np.int64)
    obs_frame = np.concatenate([np.full(len(frames[i][1]), k) for k, i in enumerate(idx)])
    obs_track = np.concatenate([np.asarray(frames[i][1], dtype=np.int64) for i in idx])
    xy = np.concatenate([np.asarray(frames[i][2], dtype=np.float64).reshape(-1, 2) for i in idx])

    if cam_t_ns is not None:
        t_ns = _snap(path, t_ns, np.asarray(cam_t_ns, dtype=np.int64))
    meta["T_BC"] = _extrinsics(path, meta)
    if calib is None:
        calib = _meta_pinhole(path, meta)
        meta["uv_px_model"] = "meta intrinsics, pinhole without distortion"
    else:
        meta["uv_px_model"] = f"given calibration ({calib.distortion_model})"
    uv = camera.distort(calib, xy)
    # Kept, not cleaned: some source rows lie outside the image under any model.
    meta["uv_px_outside_image"] = int((~camera.in_image(calib, uv)).sum())
    tracks = FeatureTracks(t_ns, obs_frame.astype(np.int64), obs_track, uv, xy)
    tracks.check(path)
    return tracks, meta


def _parse(path: Path) -> tuple[dict[str, Any], dict[int, tuple[int, list, list]]]:
    try:
        fh = path.open(newline="")
    except FileNotFoundError:
        raise DataError(path, "file not found (expected an EqVIO feature-track CSV)") from None
    meta: dict[str, Any] = {}
    frames: dict[int, tuple[int, list, list]] = {}
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or any(c not in header for c in _COLUMNS):
            raise DataError(path, f"expected a header with columns {', '.join(_COLUMNS)}", line=1)
        col = {name: header.index(name) for name in _COLUMNS}
        for line, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise DataError(path, f"expected {len(header)} fields, got {len(row)}", line=line)
            kind = row[col["row_type"]]
            if kind == "meta":
                meta[row[col["key"]]] = _meta_value(row[col["value"]])
            elif kind == "vision_feature":
                try:
                    f = int(row[col["frame_idx"]])
                    lm = int(row[col["landmark_id"]])
                    xy = (float(row[col["u_norm"]]), float(row[col["v_norm"]]))
                    t = decimal_seconds_to_ns(row[col["t_abs"]])
                except ValueError:
                    raise DataError(path, "expected integer frame_idx and landmark_id, numeric "
                                    "t_abs, u_norm, v_norm", line=line) from None
                if not np.all(np.isfinite(xy)):
                    raise DataError(path, "expected finite u_norm, v_norm", line=line)
                entry = frames.setdefault(f, (t, [], []))
                if entry[0] != t:
                    raise DataError(path, f"frame {f} has two stamps ({entry[0]} and {t} ns)",
                                    line=line, field="t_abs")
                if lm in entry[1]:
                    raise DataError(path, f"landmark {lm} twice in frame {f}", line=line,
                                    field="landmark_id")
                entry[1].append(lm)
                entry[2].append(xy)
            elif kind not in ("imu",):
                raise DataError(path, f"unknown row_type {kind!r} (expected meta, imu, "
                                "vision_feature)", line=line, field="row_type")
    return meta, frames


def _meta_value(text: str) -> Any:
    try:
        return float(text)
    except ValueError:
        return text


def _snap(path: Path, t_ns: np.ndarray, cam_t_ns: np.ndarray) -> np.ndarray:
    j = np.clip(np.searchsorted(cam_t_ns, t_ns), 1, len(cam_t_ns) - 1)
    j = np.where(np.abs(cam_t_ns[j - 1] - t_ns) <= np.abs(cam_t_ns[j] - t_ns), j - 1, j)
    err = np.abs(cam_t_ns[j] - t_ns)
    if np.any(err > SNAP_TOLERANCE_NS):
        k = int(np.argmax(err))
        raise DataError(path, f"frame {k} at {t_ns[k]} ns is {err[k] / 1e6:.3f} ms from the "
                        f"nearest camera stamp (expected within "
                        f"{SNAP_TOLERANCE_NS / 1e6:g} ms)", field="t_abs")
    return cam_t_ns[j]


def _number(path: Path, meta: dict, key: str) -> float:
    v = meta.get(key)
    if not isinstance(v, float) or not np.isfinite(v):
        raise DataError(path, f"missing or non-numeric meta value (got {v!r})", field=key)
    return v


def _extrinsics(path: Path, meta: dict) -> np.ndarray:
    t = [_number(path, meta, f"T_ci_t{a}") for a in "xyz"]
    q = np.array([_number(path, meta, f"T_ci_q{a}") for a in "wxyz"])
    n = np.linalg.norm(q)
    if abs(n - 1.0) > 1e-3:
        raise DataError(path, f"T_ci quaternion has norm {n:.6f}, expected 1", field="T_ci_qw")
    return se3.make_T(so3.quat_to_matrix(q / n), t)


def _meta_pinhole(path: Path, meta: dict) -> CameraCalib:
    K = np.array([_number(path, meta, f"camera_{k}") for k in ("fx", "fy", "cx", "cy")])
    # Resolution is unknown here; the principal point at the centre is the best guess.
    res = (int(round(2 * K[2])), int(round(2 * K[3])))
    return CameraCalib(K, "radtan", np.zeros(4), res, meta["T_BC"])
