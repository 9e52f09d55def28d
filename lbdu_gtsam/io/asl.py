"""ASL sequence folders (EuRoC MAV, TUM-VI, and the simulator's output).

Layout under ``<seq>/mav0/``::

    imu0/data.csv                              t[ns], w xyz [rad/s], a xyz [m/s^2]
    imu0/sensor.yaml                           noise densities (optional)
    state_groundtruth_estimate0/data.csv       17 cols: t, p xyz, q wxyz, v xyz, b_w xyz, b_a xyz
    state_groundtruth_estimate0/groundtruth.tum.txt   TUM: t[s] x y z qx qy qz qw
    mocap0/data.csv                            8 cols: t, p xyz, q wxyz
    cam0/data.csv + cam0/data/*.png            t[ns], filename (the images present)
    cam0/timestamps.txt                        t[ns] of every frame
    cam0/sensor.yaml                           ASL camera calibration

Calibration falls back to Kalibr chains (``kalibr_imucam_chain.yaml``,
``kalibr_imu_chain.yaml``) in the sequence folder or its parent (TUM-VI keeps
them next to the sequences).

Noise densities: EuRoC's ``imu0/sensor.yaml`` states the ADIS16448 datasheet
values, the same as the paper's table up to rounding (1.6968e-4 vs 1.70e-4
rad/s/sqrt(Hz)). The table is the project default, so for a known dataset
('euroc', 'tumvi') the table values are used and a yaml that differs is recorded
in ``Sequence.notes``; other datasets (e.g. the simulator's) use their yaml.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io import calib as calib_io
from lbdu_gtsam.io.csv_table import read_numeric_csv
from lbdu_gtsam.io.imu_checks import DEFAULT_SPEC, ImuSpec, check_range, check_rate
from lbdu_gtsam.io.tum import read_tum
from lbdu_gtsam.types import (EUROC_NOISE, TUMVI_NOISE, CameraCalib, GroundTruth, ImuNoise,
                              ImuSamples, Sequence, check_increasing, median_rate_hz)

IMU_COLUMNS = "t[ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]"
GT_CSV_COLUMNS = "t[ns], p xyz [m], q wxyz, v xyz [m/s], b_w xyz [rad/s], b_a xyz [m/s^2]"
MOCAP_COLUMNS = "t[ns], p xyz [m], q wxyz"

GT_FILES = {  # gt= name -> path below mav0/, in "auto" order
    "csv": "state_groundtruth_estimate0/data.csv",
    "tum": "state_groundtruth_estimate0/groundtruth.tum.txt",
    "mocap": "mocap0/data.csv",
}
DATASET_NOISE = {"euroc": EUROC_NOISE, "tumvi": TUMVI_NOISE}
_EUROC_NAME = re.compile(r"^(MH_0\d|V[12]_0\d)")
# Quaternions further than this from unit norm are reported (they are normalized anyway).
_QUAT_NORM_TOL = 1e-3


def mav0_dir(path: str | Path) -> Path:
    """The ``mav0/`` folder of a sequence folder (or ``path`` itself if it is one)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "not found (expected an ASL sequence folder with mav0/)")
    if not path.is_dir():
        raise DataError(path, "not a folder (expected an ASL sequence folder with mav0/)")
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or (path / "imu0").is_dir():
        return path
    raise DataError(path, "no mav0/ folder (expected an ASL sequence folder: <seq>/mav0/imu0/...)")


def is_sequence_dir(path: str | Path) -> bool:
    path = Path(path)
    return (path / "mav0" / "imu0").is_dir() or (path.name == "mav0" and (path / "imu0").is_dir())


def read_imu_csv(path: str | Path, spec: ImuSpec = DEFAULT_SPEC) -> ImuSamples:
    """EuRoC ``imu0/data.csv``: 7 columns, stamps strictly increasing, every sample
    inside the ranges of ``spec`` (:mod:`lbdu_gtsam.io.imu_checks`)."""
    tab = read_numeric_csv(path, 7, expected=IMU_COLUMNS)
    imu = ImuSamples(tab.t_ns, tab.values[:, 0:3].copy(), tab.values[:, 3:6].copy())
    check_range(path, imu, spec, lines=tab.lines)
    return imu


def read_imu_spec(seq: Path, mav0: Path) -> ImuSpec:
    """Rate, ranges and name of the IMU from ``imu0/sensor.yaml`` or the Kalibr imu chain."""
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    if imu_yaml.is_file():
        return calib_io.read_imu_spec(imu_yaml)
    kal = _kalibr_file(seq, "kalibr_imu_chain.yaml")
    return calib_io.read_imu_spec(kal, "imu0") if kal is not None else DEFAULT_SPEC


def read_cam_timestamps(path: str | Path) -> np.ndarray:
    """``cam0/timestamps.txt`` (one int ns per line) or ``cam0/data.csv`` (t, filename)."""
    path = Path(path)
    if path.suffix == ".csv":
        return _read_cam_data_csv(path)[0]
    return read_numeric_csv(path, 1, expected="one integer timestamp [ns] per line").t_ns


def _read_cam_data_csv(path: Path) -> tuple[np.ndarray, list[str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read ({e})") from None
    t_ns, names, lines = [], [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [p.strip() for p in s.split(",")]
        if len(parts) != 2:
            raise DataError(path, f"expected 2 columns (t[ns], filename), got {len(parts)}",
                            line=lineno)
        if not parts[0].isdigit():
            raise DataError(path, f"column 1 is {parts[0]!r}; expected an integer timestamp in ns",
                            line=lineno)
        t_ns.append(int(parts[0]))
        names.append(parts[1])
        lines.append(lineno)
    if not t_ns:
        raise DataError(path, "no rows (expected t[ns], filename)")
    t = np.asarray(t_ns, dtype=np.int64)
    check_increasing(path, t, lines=np.asarray(lines))
    return t, names


def _normalized_quat(q: np.ndarray, path: Path, lines: np.ndarray,
                     notes: list[str] | None) -> np.ndarray:
    """Unit quaternions; rows off unit norm by more than the tolerance are noted."""
    q_unit = so3.normalize_quat(q, path, lines=lines)
    off = np.abs(np.linalg.norm(q, axis=1) - 1.0)
    if np.any(off > _QUAT_NORM_TOL) and notes is not None:
        notes.append(f"{path.name}: {int((off > _QUAT_NORM_TOL).sum())} quaternions off unit "
                     f"norm by > {_QUAT_NORM_TOL} (max {off.max():.2e}); normalized")
    return q_unit


def _read_asl_gt_csv(path: Path, notes: list[str] | None = None) -> GroundTruth:
    tab = read_numeric_csv(path, (17, 8), expected=f"17 columns ({GT_CSV_COLUMNS}) or "
                           f"8 columns ({MOCAP_COLUMNS})")
    v = tab.values
    q = _normalized_quat(v[:, 3:7], path, tab.lines, notes)
    if v.shape[1] == 16:
        return GroundTruth(tab.t_ns, v[:, 0:3].copy(), q, v[:, 7:10].copy(), v[:, 10:13].copy(),
                           v[:, 13:16].copy())
    return GroundTruth(tab.t_ns, v[:, 0:3].copy(), q)


def _find_gt(mav0: Path, gt: str) -> tuple[str, Path] | None:
    if gt == "none":
        return None
    if gt == "auto":
        for name, rel in GT_FILES.items():
            if (mav0 / rel).is_file():
                return name, mav0 / rel
        return None
    if gt not in GT_FILES:
        raise DataError("gt", f"unknown ground-truth source {gt!r} (expected one of "
                        f"auto, {', '.join(GT_FILES)}, none)")
    path = mav0 / GT_FILES[gt]
    if not path.is_file():
        found = [n for n, rel in GT_FILES.items() if (mav0 / rel).is_file()]
        raise DataError(path, f"not found (gt={gt!r}; this sequence has: "
                        f"{', '.join(found) or 'no ground truth'})")
    return gt, path


def _read_gt(kind: str, path: Path, notes: list[str] | None) -> GroundTruth:
    if kind == "tum":
        return read_tum(path)
    return _read_asl_gt_csv(path, notes)


def load_groundtruth(path: str | Path, *, gt: str = "auto") -> GroundTruth:
    """Ground truth from an ASL sequence folder, an ASL csv (17 or 8 columns), or a TUM file.

    A ``.csv`` file is read as ASL (int ns stamps, ``q`` as wxyz); any other file as TUM.
    """
    path = Path(path)
    if path.is_dir():
        mav0 = mav0_dir(path)
        found = _find_gt(mav0, gt)
        if found is None:
            raise DataError(path, "no ground truth (expected one of "
                            + ", ".join(f"mav0/{r}" for r in GT_FILES.values()) + ")")
        return _read_gt(found[0], found[1], None)
    if not path.exists():
        raise DataError(path, "file not found (expected a ground-truth file or sequence folder)")
    return _read_gt("csv" if path.suffix.lower() == ".csv" else "tum", path, None)


def detect_dataset(path: Path) -> str:
    """'sim' (``lbdu simulate`` output), 'euroc' / 'tumvi' from the folder names, else 'unknown'."""
    seq = path.parent if path.name == "mav0" else path
    if (seq / "sim.yaml").is_file():
        return "sim"
    names = {p.name.lower() for p in [seq, *seq.parents][:3]}
    if "tumvi" in names or seq.name.startswith("dataset-") or (seq / "mav0" / "mocap0").is_dir():
        return "tumvi"
    if "euroc" in names or _EUROC_NAME.match(seq.name):
        return "euroc"
    return "unknown"


def _kalibr_file(seq: Path, name: str) -> Path | None:
    for d in (seq, seq.parent):
        if (d / name).is_file():
            return d / name
    return None


def _load_calib(seq: Path, mav0: Path, cam_rate_hz: float | None,
                notes: list[str]) -> tuple[CameraCalib | None, ImuNoise | None]:
    """Camera calibration and yaml noise densities; ``None`` where no file gives them."""
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    cam_yaml = mav0 / "cam0" / "sensor.yaml"
    noise, T_BI = None, None
    if imu_yaml.is_file():
        noise, T_BI = calib_io.read_asl_imu_yaml(imu_yaml)
        if np.allclose(T_BI, np.eye(4)):
            T_BI = None
        else:
            notes.append("imu0/sensor.yaml: T_BS is not identity; body frame = IMU, "
                         "camera extrinsics re-expressed in the IMU frame")
    else:
        kal = _kalibr_file(seq, "kalibr_imu_chain.yaml")
        if kal is not None:
            noise = calib_io.read_kalibr_imu(kal)
    cam = None
    if cam_yaml.is_file():
        cam = calib_io.read_asl_camera_yaml(cam_yaml, T_BI)
    else:
        kal = _kalibr_file(seq, "kalibr_imucam_chain.yaml")
        if kal is not None:
            cam = calib_io.read_kalibr_camchain(kal)
            if cam_rate_hz is not None:
                cam = CameraCalib(cam.intrinsics, cam.distortion_model, cam.distortion,
                                  cam.resolution, cam.T_BC, cam_rate_hz)
    if cam is None:
        notes.append("no camera calibration (cam0/sensor.yaml or kalibr_imucam_chain.yaml); "
                     "calib=None")
    return cam, noise


def _fmt_noise(n: ImuNoise) -> str:
    return (f"(gyro {n.gyro_noise:.4g}, accel {n.accel_noise:.4g}, gyro walk {n.gyro_walk:.4g}, "
            f"accel walk {n.accel_walk:.4g})")


def _choose_noise(dataset: str, yaml_noise: ImuNoise | None, notes: list[str]) -> ImuNoise:
    table = DATASET_NOISE.get(dataset)
    if table is not None:
        if yaml_noise is not None and yaml_noise != table:
            notes.append(f"noise: the {dataset} table {_fmt_noise(table)} is used; the "
                         f"calibration yaml states {_fmt_noise(yaml_noise)}")
        return table
    if yaml_noise is not None:
        return yaml_noise
    notes.append("noise: no imu yaml and unknown dataset; using the EuRoC table")
    return EUROC_NOISE


def _load_camera(mav0: Path, notes: list[str]) -> tuple[np.ndarray | None, list[Path] | None]:
    """Frame stamps (every frame) and the image files present.

    ``image_paths[i]`` is the image at ``cam_t_ns[i]``; it may be shorter than
    ``cam_t_ns`` when only the first images are present (V1_01 here).
    """
    cam = mav0 / "cam0"
    ts_file, csv_file = cam / "timestamps.txt", cam / "data.csv"
    cam_t = read_cam_timestamps(ts_file) if ts_file.is_file() else None
    if not csv_file.is_file():
        return cam_t, None
    img_t, names = _read_cam_data_csv(csv_file)
    paths = [cam / "data" / n for n in names]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DataError(csv_file, f"{len(missing)} listed image(s) missing, first "
                        f"{missing[0]} (expected the files in cam0/data/)")
    if cam_t is None:
        return img_t, paths
    if len(img_t) <= len(cam_t) and np.array_equal(cam_t[:len(img_t)], img_t):
        if len(img_t) < len(cam_t):
            notes.append(f"cam0: {len(img_t)} images present of {len(cam_t)} frames "
                         f"(the first {len(img_t)})")
        return cam_t, paths
    notes.append("cam0: data.csv stamps are not a prefix of timestamps.txt; "
                 "using data.csv (the frames with images)")
    return img_t, paths


def load_sequence(path: str | Path, *, gt: str = "auto", dataset: str | None = None) -> Sequence:
    """Load an ASL sequence folder (or its ``mav0/``).

    ``gt``: 'auto' (first of csv, tum, mocap), 'csv', 'tum', 'mocap' or 'none'.
    ``dataset``: override the detected 'euroc' / 'tumvi' / 'unknown'.
    Camera calibration is optional: without it ``calib`` is None and a note says so.
    """
    mav0 = mav0_dir(path)
    seq_dir = mav0.parent
    notes: list[str] = []
    imu_file = mav0 / "imu0" / "data.csv"
    if not imu_file.is_file():
        raise DataError(imu_file, f"file not found (expected the IMU stream: {IMU_COLUMNS})")
    spec = read_imu_spec(seq_dir, mav0)
    imu = read_imu_csv(imu_file, spec)
    if len(imu) < 2:
        raise DataError(imu_file, f"only {len(imu)} IMU sample(s); expected at least 2")
    check_rate(imu_file, imu, spec)

    found = _find_gt(mav0, gt)
    gt_data = None
    if found is not None:
        gt_data = _read_gt(found[0], found[1], notes)
        notes.append(f"ground truth: mav0/{found[1].relative_to(mav0)}")
        if found[0] == "tum" and np.all(gt_data.t_ns % 10_000 == 0):
            notes.append("ground-truth stamps: TUM seconds with 10 us resolution (rounded)")
    elif gt == "auto":
        notes.append("no ground truth found")

    cam_t, image_paths = _load_camera(mav0, notes)
    cam_rate = median_rate_hz(cam_t) if cam_t is not None and len(cam_t) > 1 else None
    ds = dataset or detect_dataset(seq_dir)
    cam, yaml_noise = _load_calib(seq_dir, mav0, cam_rate, notes)
    noise = _choose_noise(ds, yaml_noise, notes)
    return Sequence(name=seq_dir.name, path=seq_dir, imu=imu, noise=noise, gt=gt_data,
                    cam_t_ns=cam_t, image_paths=image_paths, calib=cam, dataset=ds, notes=notes,
                    imu_sensor=spec.sensor)


def require_calib(seq: Sequence, needed_by: str) -> CameraCalib:
    """``seq.calib``, or a :class:`DataError` saying which files would provide it."""
    if seq.calib is None:
        raise DataError(seq.path, f"{needed_by} needs camera calibration; expected "
                        "mav0/cam0/sensor.yaml or kalibr_imucam_chain.yaml (in the sequence "
                        "folder or its parent)")
    return seq.calib


def find_sequences(root: str | Path) -> list[Path]:
    """Every ASL sequence folder at or below ``root`` (sorted), e.g. a dataset root."""
    root = Path(root)
    if is_sequence_dir(root):
        return [root]
    return sorted(p.parent.parent for p in root.glob("**/mav0/imu0")
                  if p.is_dir())
