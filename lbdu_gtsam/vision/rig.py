"""The camera as the estimators see it: the one place its extrinsics and intrinsics
are resolved, for the MSCKF, the smoother and the batch alike.

Sources, first found wins: :class:`~lbdu_gtsam.options.CameraOptions` (``T_BC``,
``fx``; the runner puts a track file's own extrinsics there, checked against the
sequence calibration by :func:`file_extrinsics`), then the sequence calibration
``seq.calib``. Without a calibration both ``T_BC`` and ``fx`` must be given.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import CameraCalib, Sequence

# Track-file extrinsics and the sequence calibration must agree this well (rad, m).
T_BC_TOL = (1e-3, 1e-3)


@dataclass(frozen=True)
class EstimatorCamera:
    """``T_BC`` (4,4) camera pose in the body frame (``p_B = T_BC p_C``); ``fx`` px, to
    state pixel noise and thresholds on normalized coordinates; ``calib`` the model
    whose distortion maps the pixel noise (None: a distortion-free pinhole of ``fx``);
    ``sigma_px`` the feature noise std in px."""

    T_BC: np.ndarray
    fx: float
    calib: CameraCalib | None
    sigma_px: float


def resolve_camera(seq: Sequence, opts, needed_by: str) -> EstimatorCamera:
    """The camera of ``opts`` (:class:`~lbdu_gtsam.options.CameraOptions`) over ``seq.calib``."""
    calib = seq.calib
    if calib is None and (opts.T_BC is None or opts.fx is None):
        raise DataError(seq.path, f"{needed_by} needs camera calibration; expected "
                        "mav0/cam0/sensor.yaml or kalibr_imucam_chain.yaml (in the sequence "
                        "folder or its parent), or options.camera T_BC and fx")
    T_BC = np.asarray(opts.T_BC if opts.T_BC is not None else calib.T_BC, dtype=float)
    if opts.fx is not None:
        return EstimatorCamera(T_BC, float(opts.fx), None, opts.sigma_px)
    return EstimatorCamera(T_BC, float(calib.intrinsics[0]), calib, opts.sigma_px)


def file_extrinsics(calib: CameraCalib, T_file: np.ndarray, notes: dict) -> np.ndarray:
    """A track file's ``T_BC``, after checking it against ``calib`` (the difference goes
    into ``notes``; beyond :data:`T_BC_TOL` a warning: the file's wins, its tracks were
    made with it)."""
    from lbdu_gtsam import so3

    T_cal = calib.T_BC
    d_rot = float(np.linalg.norm(so3.log(T_cal[:3, :3].T @ T_file[:3, :3])))
    d_pos = float(np.linalg.norm(T_cal[:3, 3] - T_file[:3, 3]))
    notes["T_BC_difference"] = {"rotation_rad": d_rot, "translation_m": d_pos}
    if d_rot > T_BC_TOL[0] or d_pos > T_BC_TOL[1]:
        warnings.warn(f"track file extrinsics differ from the sequence calibration by "
                      f"{d_rot:.2e} rad, {d_pos:.2e} m: using the file's (the tracks were "
                      "made with it)", stacklevel=2)
    return np.asarray(T_file, dtype=float)
