"""Bad input: each case is a small generated file; the error names file, line/field, expectation."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.asl import load_groundtruth, load_sequence, read_imu_csv
from lbdu_gtsam.io.rosbag import load_bag, write_bag
from lbdu_gtsam.types import EUROC_NOISE, ImuSamples, Sequence

HEADER = "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n"
GOOD = ["1000000000,0.1,0.2,0.3,0.0,0.0,9.81", "1005000000,0.1,0.2,0.3,0.0,0.0,9.81",
        "1010000000,0.1,0.2,0.3,0.0,0.0,9.81"]

CAM_YAML = """%YAML:1.0
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375]
distortion_model: radial-tangential
distortion_coefficients: [-0.28, 0.07, 0.0002, 0.00002]
"""


def _imu_file(tmp_path: Path, rows: list[str], header: str = HEADER) -> Path:
    p = tmp_path / "data.csv"
    p.write_text(header + "".join(r + "\n" for r in rows))
    return p


def _seq(tmp_path: Path, imu_rows: list[str] | None = GOOD) -> Path:
    seq = tmp_path / "seq"
    (seq / "mav0/imu0").mkdir(parents=True)
    if imu_rows is not None:
        (seq / "mav0/imu0/data.csv").write_text(HEADER + "\n".join(imu_rows) + "\n")
    return seq


# (rows, line of the error, pattern of what was expected)
CSV_CASES = {
    "non-number": ([GOOD[0], "1005000000,0.1,abc,0.3,0.0,0.0,9.81"], 3,
                   r"column 3 is 'abc'; expected a number"),
    "wrong column count": ([GOOD[0], GOOD[1], "1010000000,0.1,0.2,0.3,0.0,0.0"], 4,
                           r"expected 7 columns .*got 6"),
    "float timestamp": (["1.0e9,0.1,0.2,0.3,0.0,0.0,9.81"], 2,
                        r"column 1 is '1\.0e9'; expected an integer timestamp in ns"),
    "backwards": ([GOOD[0], GOOD[2], GOOD[1]], 4,
                  r"timestamp 1005000000 goes backwards .*expected strictly increasing"),
    "repeated": ([GOOD[0], GOOD[1], GOOD[1]], 4,
                 r"timestamp 1005000000 repeats .*expected strictly increasing"),
    "nan": ([GOOD[0], "1005000000,0.1,nan,0.3,0.0,0.0,9.81"], 3,
            r"column 3 is 'nan'; expected a finite number"),
    "inf": ([GOOD[0], GOOD[1], "1010000000,0.1,0.2,0.3,0.0,-inf,9.81"], 4,
            r"column 6 is '-inf'; expected a finite number"),
}


@pytest.mark.parametrize("case", sorted(CSV_CASES))
def test_imu_csv_row_errors(tmp_path: Path, case: str) -> None:
    rows, line, what = CSV_CASES[case]
    path = _imu_file(tmp_path, rows)
    with pytest.raises(DataError) as err:
        read_imu_csv(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}, line {line}: "), msg
    assert re.search(what, msg), msg
    assert err.value.line == line


def test_empty_and_header_only(tmp_path: Path) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(DataError, match=rf"^{re.escape(str(empty))}: empty file \(expected rows "
                       r"of 7 columns"):
        read_imu_csv(empty)
    header_only = _imu_file(tmp_path, [])
    with pytest.raises(DataError, match=r"data\.csv: header only, no data rows \(expected rows "
                       r"of 7 columns: t\[ns\]"):
        read_imu_csv(header_only)


def test_groundtruth_column_count(tmp_path: Path) -> None:
    p = tmp_path / "gt.csv"
    p.write_text("#t,px,py,pz,qw,qx,qy,qz,extra,extra\n1000,0,0,0,1,0,0,0,5,5\n")
    with pytest.raises(DataError, match=r"gt\.csv, line 2: expected 17 or 8 columns .*got 10"):
        load_groundtruth(p)
    zero_q = tmp_path / "zero.csv"
    zero_q.write_text("1000,0,0,0,1,0,0,0\n2000,0,0,0,0,0,0,0\n")
    with pytest.raises(DataError, match=r"zero\.csv, line 2: zero quaternion"):
        load_groundtruth(zero_q)


def test_tum_bad_row(tmp_path: Path) -> None:
    p = tmp_path / "traj.txt"
    p.write_text("# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"traj\.txt, line 3: expected 8 columns"):
        load_groundtruth(p)



def test_tum_stamps_exact_with_exponent_and_checked(tmp_path: Path) -> None:
    from lbdu_gtsam.io.tum import read_tum

    p = tmp_path / "exp.txt"
    # 19 significant digits: a float64 (about 16) would move these by up to ~100 ns.
    p.write_text("1.403636579763555585e9 0 0 0 0 0 0 1\n"
                 "1403636579.813555586 0 0 0 0 0 0 1\n14036365798.13555587E-1 0 0 0 0 0 0 1\n")
    assert read_tum(p).t_ns.tolist() == [1403636579763555585, 1403636579813555586,
                                         1403636579813555587]
    assert round(float("1.403636579763555585e9") * 1e9) != 1403636579763555585
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n2.0e0 0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"exp\.txt, line 3: timestamp 2000000000 repeats the "
                       r"previous one 2000000000 \(expected strictly increasing"):
        read_tum(p)
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"exp\.txt, line 2: zero quaternion"):
        read_tum(p)
    for bad in ("nan", "inf", "1e400"):
        p.write_text(f"{bad} 0 0 0 0 0 0 1\n")
        with pytest.raises(DataError, match=r"exp\.txt, line 1: expected numbers"):
            read_tum(p)

def test_missing_imu_csv(tmp_path: Path) -> None:
    seq = _seq(tmp_path, imu_rows=None)
    with pytest.raises(DataError, match=r"mav0/imu0/data\.csv: file not found \(expected the "
                       r"IMU stream"):
        load_sequence(seq)
    with pytest.raises(DataError, match=r"no mav0/ folder"):
        load_sequence(tmp_path)


def test_missing_calibration_loads_without_camera_model(tmp_path: Path) -> None:
    # IMU and ground truth need no camera calibration; calib stays None with a note.
    seq = load_sequence(_seq(tmp_path))
    assert seq.calib is None and len(seq.imu) == 3
    assert any("no camera calibration" in n for n in seq.notes)


def test_yaml_without_directive_loads_and_broken_yaml_fails(tmp_path: Path) -> None:
    seq = _seq(tmp_path)
    cam = seq / "mav0/cam0/sensor.yaml"
    cam.parent.mkdir()
    cam.write_text(CAM_YAML.split("\n", 1)[1])  # no %YAML:1.0 line: plain YAML also works
    np.testing.assert_array_equal(load_sequence(seq).calib.T_BC, np.eye(4))
    cam.write_text(CAM_YAML.replace("resolution: [752, 480]", "resolution: [752, 480"))
    with pytest.raises(DataError, match=r"cam0/sensor\.yaml, line \d+: invalid YAML"):
        load_sequence(seq)
    cam.write_text(CAM_YAML.replace("intrinsics: [458.654, 457.296, 367.215, 248.375]\n", ""))
    with pytest.raises(DataError, match=r"cam0/sensor\.yaml, field 'intrinsics': missing "
                       r"\(expected \[fx, fy, cx, cy\]\)"):
        load_sequence(seq)
    cam.write_text(CAM_YAML.replace("radial-tangential", "fov"))
    with pytest.raises(DataError, match=r"field 'distortion_model': distortion_model 'fov' not "
                       r"supported \(expected 'radial-tangential'"):
        load_sequence(seq)


def test_listed_image_missing(tmp_path: Path) -> None:
    seq = _seq(tmp_path)
    (seq / "mav0/cam0/data").mkdir(parents=True)
    (seq / "mav0/cam0/data.csv").write_text("#timestamp [ns],filename\n1000000000,1000000000.png\n")
    with pytest.raises(DataError, match=r"cam0/data\.csv: 1 listed image\(s\) missing"):
        load_sequence(seq)


def test_truncated_bag(tmp_path: Path) -> None:
    t = np.arange(200, dtype=np.int64) * 5_000_000 + 10**18
    seq = Sequence("s", tmp_path, ImuSamples(t, np.zeros((200, 3)), np.ones((200, 3))),
                   EUROC_NOISE)
    for fmt, name in (("ros1", "a.bag"), ("ros2-sqlite3", "b"), ("ros2-mcap", "c")):
        out = write_bag(seq, tmp_path / name, fmt)
        data_file = out if out.is_file() else next(p for p in out.iterdir()
                                                   if p.suffix in (".db3", ".mcap"))
        data = data_file.read_bytes()
        data_file.write_bytes(data[:len(data) // 2])
        with pytest.raises(DataError, match=rf"{name}: .*(damaged|truncated|cannot read)"):
            load_bag(out)


def test_cli_prints_one_line_and_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = _seq(tmp_path, [GOOD[0], GOOD[0]])
    assert main(["info", str(bad)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert re.match(r"lbdu info: error: .*imu0/data\.csv, line 3: timestamp 1000000000 repeats",
                    err)
    # The installed entry point behaves the same in a fresh process.
    proc = subprocess.run([sys.executable, "-m", "lbdu_gtsam", "info", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "not found" in proc.stderr


def test_header_without_hash(tmp_path: Path) -> None:
    # A names-only first line is a header; a first row with numbers in it is data.
    named = _imu_file(tmp_path, GOOD, header="timestamp,wx,wy,wz,ax,ay,az\n")
    assert len(read_imu_csv(named)) == 3
    bad_first = _imu_file(tmp_path, ["x1000000000,0.1,0.2,0.3,0.0,0.0,9.81"] + GOOD[1:], header="")
    with pytest.raises(DataError, match=r"data\.csv, line 1: column 1 is 'x1000000000'; "
                       r"expected an integer timestamp"):
        read_imu_csv(bad_first)


def test_convert_window_outside_sequence(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    seq = _seq(tmp_path)
    assert main(["convert", str(seq), "--to", "ros1", "--out", str(tmp_path / "o.bag"),
                 "--start", "100"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "window from 100 s to the end holds 0 IMU samples, expected at least 2" in err
    assert not (tmp_path / "o.bag").exists()
