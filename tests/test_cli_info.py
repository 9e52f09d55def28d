"""``lbdu info``: every shared sequence through the CLI, facts checked against raw reads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam.cli import main


@pytest.fixture(scope="module")
def info(data_root: Path) -> dict[str, dict]:
    # One in-process call over the whole data root (capsys is function-scoped).
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["info", str(data_root), "--json"]) == 0
    return {s["name"]: s for s in json.loads(buf.getvalue())["sequences"]}


def _raw_stamps(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", comments="#", usecols=0, dtype=np.int64, ndmin=1)


def test_every_shared_sequence_loads(info: dict, data_root: Path) -> None:
    expected = {p.name for p in (data_root / "euroc").iterdir() if (p / "mav0").is_dir()}
    expected |= {p.name for p in (data_root / "tumvi").iterdir() if (p / "mav0").is_dir()}
    expected.add("husky_imu_gps")
    assert set(info) == expected and len(info) == 15
    for name, s in info.items():
        if s["dataset"] == "bag":
            continue
        assert s["gt"] is not None and s["calib"] is not None, name
        assert s["gt"]["coverage_pct"] > 85.0, name  # TUM-VI room2/3 mocap: 89 %


def test_rates_and_images(info: dict) -> None:
    euroc = [s for s in info.values() if s["dataset"] == "euroc"]
    assert len(euroc) == 8
    for s in euroc:
        assert s["imu"]["rate_hz"] == pytest.approx(200.0, rel=1e-3)
        assert s["camera"]["rate_hz"] == pytest.approx(20.0, rel=1e-3)
        assert s["calib"]["resolution"] == [752, 480] and s["calib"]["distortion"] == "radtan"
    assert info["V1_01_easy"]["camera"]["images"] == 95
    assert sum(s["camera"]["images"] for s in euroc) == 95
    assert info["V1_01_easy"]["gt"]["rate_hz"] == pytest.approx(20.0, rel=1e-3)
    assert info["MH_03_medium"]["gt"]["source"].endswith("groundtruth.tum.txt")
    room = info["dataset-room3_512_16"]
    assert room["calib"]["distortion"] == "equidistant"
    assert room["calib"]["resolution"] == [512, 512]
    assert room["gt"]["rate_hz"] == pytest.approx(120.0, rel=1e-2)
    husky = info["husky_imu_gps"]
    assert husky["imu"]["rate_hz"] == pytest.approx(30.0, rel=0.01) and husky["camera"] is None


def test_imu_and_gt_numbers_match_raw_files(info: dict, data_root: Path) -> None:
    for name, sub in (("V2_02_medium", "euroc"), ("dataset-room6_512_16", "tumvi")):
        mav0 = data_root / sub / name / "mav0"
        imu_t = _raw_stamps(mav0 / "imu0/data.csv")
        s = info[name]
        assert s["imu"]["samples"] == len(imu_t)
        assert s["duration_s"] == pytest.approx((imu_t[-1] - imu_t[0]) * 1e-9, abs=1e-9)
        assert s["imu"]["max_dt_s"] == pytest.approx(np.diff(imu_t).max() * 1e-9, abs=1e-9)
    # TUM-VI room6: the longest mocap dropout, about 3.15 s.
    gt_t = _raw_stamps(data_root / "tumvi/dataset-room6_512_16/mav0/mocap0/data.csv")
    room6 = info["dataset-room6_512_16"]["gt"]
    assert room6["max_gap_s"] == pytest.approx(np.diff(gt_t).max() * 1e-9, abs=1e-9)
    assert room6["max_gap_s"] == pytest.approx(3.15, abs=0.01)
    assert room6["samples"] == len(gt_t) and room6["gaps"] > 0
    # Coverage excludes the dropouts: an upper bound is the share of IMU stamps in the span.
    imu_t = _raw_stamps(data_root / "tumvi/dataset-room6_512_16/mav0/imu0/data.csv")
    inside = np.mean((imu_t >= gt_t[0]) & (imu_t <= gt_t[-1])) * 100
    in_long_gaps = sum(np.mean((imu_t > a) & (imu_t < b)) * 100
                       for a, b in zip(gt_t[:-1], gt_t[1:]) if (b - a) * 1e-9 > 1.0)
    assert room6["coverage_pct"] < inside - in_long_gaps + 1e-9
    # Gapless EuRoC ground truth covers exactly the IMU stamps inside its span.
    mav0 = data_root / "euroc/V2_02_medium/mav0"
    imu_t = _raw_stamps(mav0 / "imu0/data.csv")
    gt_t = _raw_stamps(mav0 / "state_groundtruth_estimate0/data.csv")
    inside = np.mean((imu_t >= gt_t[0]) & (imu_t <= gt_t[-1])) * 100
    assert info["V2_02_medium"]["gt"]["coverage_pct"] == pytest.approx(inside, abs=1e-9)


def test_text_output_of_one_sequence(euroc_root: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["info", str(euroc_root / "V1_01_easy")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("V1_01_easy  (euroc,")
    assert "2912 frames at 20.00 Hz, 95 images present" in out
    assert "pinhole radtan 752x480" in out
