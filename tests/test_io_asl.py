"""ASL readers against independent reads of the raw files (csv module, plain yaml)."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io import calib as calib_io
from lbdu_gtsam.io.asl import (find_sequences, load_groundtruth, load_sequence,
                               read_cam_timestamps, read_imu_csv, require_calib)
from lbdu_gtsam.types import EUROC_NOISE, TUMVI_NOISE, ImuNoise


def _raw_csv(path: Path) -> tuple[list[int], np.ndarray]:
    """Independent read: csv module, int() stamps, float() values."""
    with open(path) as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    return [int(r[0]) for r in rows], np.array([[float(x) for x in r[1:]] for r in rows])


def _plain_yaml(path: Path) -> dict:
    text = Path(path).read_text()
    return yaml.safe_load(text.split("\n", 1)[1])  # drop the %YAML:1.0 line


def test_every_shared_sequence_is_found(data_root: Path) -> None:
    names = [p.name for p in find_sequences(data_root)]
    assert len(names) == 14
    assert "MH_03_medium" in names and "dataset-room6_512_16" in names


def test_euroc_v1_01_matches_raw_files(euroc_root: Path) -> None:
    seq_dir = euroc_root / "V1_01_easy"
    seq = load_sequence(seq_dir / "mav0")  # mav0/ is accepted too
    assert seq.name == "V1_01_easy" and seq.dataset == "euroc"
    t, v = _raw_csv(seq_dir / "mav0/imu0/data.csv")
    assert seq.imu.t_ns.dtype == np.int64 and seq.imu.t_ns.tolist() == t
    np.testing.assert_array_equal(seq.imu.gyro_radps, v[:, 0:3])
    np.testing.assert_array_equal(seq.imu.accel_mps2, v[:, 3:6])
    # "auto" takes the 20 Hz re-estimate data.csv, 17 columns.
    t_gt, g = _raw_csv(seq_dir / "mav0/state_groundtruth_estimate0/data.csv")
    assert seq.gt.t_ns.tolist() == t_gt
    np.testing.assert_array_equal(seq.gt.p_WB, g[:, 0:3])
    np.testing.assert_allclose(seq.gt.q_WB_wxyz, g[:, 3:7] / np.linalg.norm(g[:, 3:7], axis=1,
                                                                             keepdims=True))
    np.testing.assert_array_equal(seq.gt.v_WB, g[:, 7:10])
    np.testing.assert_array_equal(seq.gt.b_a, g[:, 13:16])
    assert 1e9 / np.median(np.diff(seq.gt.t_ns)) == pytest.approx(20.0, rel=1e-3)
    # Every frame's stamp, and the 95 images aligned with the first 95 stamps.
    assert seq.cam_t_ns.tolist() == [int(x) for x in
                                     (seq_dir / "mav0/cam0/timestamps.txt").read_text().split()]
    assert len(seq.image_paths) == 95
    assert [int(p.stem) for p in seq.image_paths] == seq.cam_t_ns[:95].tolist()
    assert all(p.is_file() for p in seq.image_paths)


def test_euroc_tum_groundtruth_is_parsed_exactly(euroc_root: Path) -> None:
    seq_dir = euroc_root / "V1_01_easy"
    seq = load_sequence(seq_dir, gt="tum")
    tum = seq_dir / "mav0/state_groundtruth_estimate0/groundtruth.tum.txt"
    first = next(line for line in tum.read_text().splitlines() if not line.startswith("#"))
    whole, frac = first.split()[0].split(".")
    assert seq.gt.t_ns[0] == int(whole) * 10**9 + int(frac.ljust(9, "0"))
    assert 1e9 / np.median(np.diff(seq.gt.t_ns)) == pytest.approx(200.0, rel=1e-3)
    assert seq.gt.v_WB is None
    np.testing.assert_array_equal(load_groundtruth(tum).t_ns, seq.gt.t_ns)
    # MH_03 has only the TUM file, so "auto" falls through to it.
    mh03 = load_sequence(euroc_root / "MH_03_medium")
    assert mh03.gt.v_WB is None and any("groundtruth.tum.txt" in n for n in mh03.notes)


def test_load_groundtruth_detects_the_csv_kind(euroc_root: Path, tumvi_root: Path) -> None:
    full = load_groundtruth(euroc_root / "V1_02_medium/mav0/state_groundtruth_estimate0/data.csv")
    assert full.v_WB is not None and full.b_g is not None
    mocap = load_groundtruth(tumvi_root / "dataset-room1_512_16/mav0/mocap0/data.csv")
    assert mocap.v_WB is None
    np.testing.assert_allclose(np.linalg.norm(mocap.q_WB_wxyz, axis=1), 1.0, atol=1e-12)
    from_dir = load_groundtruth(tumvi_root / "dataset-room1_512_16")
    np.testing.assert_array_equal(from_dir.t_ns, mocap.t_ns)


def test_euroc_calibration_asl_and_kalibr_agree(euroc_root: Path) -> None:
    seq = load_sequence(euroc_root / "V2_01_easy")
    raw = _plain_yaml(euroc_root / "V2_01_easy/mav0/cam0/sensor.yaml")
    np.testing.assert_array_equal(seq.calib.T_BC, np.reshape(raw["T_BS"]["data"], (4, 4)))
    np.testing.assert_array_equal(seq.calib.intrinsics, raw["intrinsics"])
    assert seq.calib.distortion_model == "radtan" and seq.calib.resolution == (752, 480)
    assert seq.calib.rate_hz == 20
    kal = calib_io.read_kalibr_camchain(euroc_root / "kalibr_imucam_chain.yaml")
    np.testing.assert_allclose(kal.T_BC, seq.calib.T_BC, atol=1e-12)
    np.testing.assert_array_equal(kal.distortion, seq.calib.distortion)
    # The EuRoC default is the paper's table; the yaml's own figures are recorded.
    assert seq.noise == EUROC_NOISE
    imu_yaml = _plain_yaml(euroc_root / "V2_01_easy/mav0/imu0/sensor.yaml")
    assert any(f"{imu_yaml['gyroscope_noise_density']:.4g}" in n for n in seq.notes)


def test_tumvi_calibration_from_kalibr_chain(tumvi_root: Path) -> None:
    seq = load_sequence(tumvi_root / "dataset-room2_512_16")
    assert seq.dataset == "tumvi"
    raw = _plain_yaml(tumvi_root / "kalibr_imucam_chain.yaml")["cam0"]
    T_cam_imu = np.array(raw["T_cam_imu"])
    np.testing.assert_allclose(T_cam_imu @ seq.calib.T_BC, np.eye(4), atol=1e-12)
    assert seq.calib.distortion_model == "equidistant" and seq.calib.resolution == (512, 512)
    np.testing.assert_array_equal(seq.calib.distortion, raw["distortion_coeffs"])
    assert seq.calib.rate_hz == pytest.approx(20.0, rel=1e-3)
    imu = _plain_yaml(tumvi_root / "kalibr_imu_chain.yaml")["imu0"]
    assert seq.noise == ImuNoise(imu["gyroscope_noise_density"],
                                 imu["accelerometer_noise_density"],
                                 imu["gyroscope_random_walk"], imu["accelerometer_random_walk"])
    assert seq.noise == TUMVI_NOISE
    t_mocap, _ = _raw_csv(tumvi_root / "dataset-room2_512_16/mav0/mocap0/data.csv")
    assert seq.gt.t_ns.tolist() == t_mocap


def test_gt_choice_none_and_missing(euroc_root: Path) -> None:
    assert load_sequence(euroc_root / "V1_03_difficult", gt="none").gt is None
    with pytest.raises(DataError, match=r"mocap0/data\.csv.*gt='mocap'.*csv"):
        load_sequence(euroc_root / "V1_03_difficult", gt="mocap")
    with pytest.raises(DataError, match="unknown ground-truth source"):
        load_sequence(euroc_root / "V1_03_difficult", gt="vicon")


def _write_imu(path: Path, t_ns: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [f"{t},0.1,0.2,0.3,0.0,0.0,9.81" for t in t_ns]
    path.write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n" + "\n".join(rows) + "\n")


def test_stamps_keep_every_nanosecond(tmp_path: Path) -> None:
    # Odd stamps near 1.4e18 are not representable in float64 (spacing 256 ns there).
    t = [1403715273262142977, 1403715273267142979, 1403715273272142981]
    assert float(t[0]) != t[0]
    _write_imu(tmp_path / "imu.csv", t)
    assert read_imu_csv(tmp_path / "imu.csv").t_ns.tolist() == t
    (tmp_path / "ts.txt").write_text("\n".join(map(str, t)) + "\n")
    assert read_cam_timestamps(tmp_path / "ts.txt").tolist() == t


def test_minimal_sequence_without_calibration(tmp_path: Path) -> None:
    # A simulator-style folder: IMU and yaml noise only, no camera, no ground truth.
    seq_dir = tmp_path / "sim_000"
    _write_imu(seq_dir / "mav0/imu0/data.csv", [0, 5_000_000, 10_000_000])
    (seq_dir / "mav0/imu0/sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: imu\ngyroscope_noise_density: 1.0e-4\n"
        "accelerometer_noise_density: 1.0e-3\ngyroscope_random_walk: 1.0e-6\n"
        "accelerometer_random_walk: 1.0e-5\n")
    seq = load_sequence(seq_dir)
    assert seq.dataset == "unknown" and seq.gt is None and seq.calib is None
    assert seq.noise == ImuNoise(1e-4, 1e-3, 1e-6, 1e-5)
    assert any("no camera calibration" in n for n in seq.notes)
    with pytest.raises(DataError, match=r"sim_000: feature tracking needs camera calibration"
                       r".*cam0/sensor\.yaml"):
        require_calib(seq, "feature tracking")


def test_kalibr_chain_in_parent_folder(tmp_path: Path, tumvi_root: Path) -> None:
    seq_dir = tmp_path / "tumvi" / "dataset-x"
    _write_imu(seq_dir / "mav0/imu0/data.csv", [0, 5_000_000, 10_000_000])
    for name in ("kalibr_imucam_chain.yaml", "kalibr_imu_chain.yaml"):
        shutil.copy(tumvi_root / name, tmp_path / "tumvi" / name)
    seq = load_sequence(seq_dir)
    assert seq.dataset == "tumvi" and seq.calib.distortion_model == "equidistant"
    assert seq.calib.rate_hz is None  # no camera stamps to measure it from
