"""IMU gaps (``lbdu_gtsam.imu_gaps``): found, refused with a located message, or bridged.

The bridge test cuts a 0.5 s gap into 40 s of real EuRoC IMU (MH_04, 20 s in) and
runs both estimators on it with and without the gap, simulated tracks from the
ground truth: bridged, the APE stays under 3 times the gap-free run's.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.imu_gaps import ImuGapMode, ImuGapOptions, check_gaps, find_gaps
from lbdu_gtsam.types import ImuSamples

MS = 1_000_000
T0 = 1_000_000_000_000


def _stamps(drop: slice | None = None) -> np.ndarray:
    t = T0 + 5 * MS * np.arange(400, dtype=np.int64)
    return np.delete(t, np.arange(400)[drop]) if drop is not None else t


def test_find_gaps_default_limit_is_five_median_intervals():
    assert find_gaps(_stamps(np.s_[100:104]), T0) == []           # 25 ms: not a gap
    (g,) = find_gaps(_stamps(np.s_[100:105]), T0)                  # 30 ms
    assert (g.k, g.t_ns) == (99, T0 + 495 * MS)
    assert (g.start_s, g.length_s) == pytest.approx((0.495, 0.03), abs=1e-12)
    assert find_gaps(_stamps(np.s_[100:105]), T0, max_gap_s=0.03) == []
    # Only gaps overlapping the span are reported.
    assert find_gaps(_stamps(np.s_[100:105]), T0, span_ns=(T0 + 600 * MS, T0 + 1900 * MS)) == []


def test_check_gaps_names_the_first_gap_unless_bridging():
    t = _stamps(np.s_[100:200])
    with pytest.raises(DataError, match=r"1 gap\(s\) longer than 5 x the median interval; the "
                       rf"first, 0\.495 s after the sequence start \(t_ns {T0 + 495 * MS}\), "
                       r"lasts 0\.505 s"):
        check_gaps(t, T0, ImuGapOptions())
    assert len(check_gaps(t, T0, ImuGapOptions(mode=ImuGapMode.BRIDGE))) == 1
    with pytest.raises(DataError, match="--max-imu-gap: expected a positive"):
        ImuGapOptions(max_gap_s=float("nan"))


def _with_gap(seq, at_s: float, length_s: float):
    t = seq.imu.t_ns
    a = seq.t0_ns + int(at_s * 1e9)
    keep = ~((t > a) & (t < a + int(length_s * 1e9)))
    return dataclasses.replace(seq, imu=ImuSamples(t[keep], seq.imu.gyro_radps[keep],
                                                   seq.imu.accel_mps2[keep]))


@pytest.fixture(scope="module")
def mh04(euroc_root):
    from lbdu_gtsam.io.asl import load_sequence
    seq = load_sequence(euroc_root / "MH_04_difficult")
    return seq, _with_gap(seq, 20.0, 0.5)


def test_the_shared_data_has_no_gap(data_root):
    """The default limit holds on every shared EuRoC and TUM-VI sequence (largest
    interval 5.037 ms, median 5.016 ms)."""
    for path in sorted(data_root.glob("*/*/mav0/imu0/data.csv")):
        t = np.loadtxt(path, delimiter=",", usecols=0, dtype=np.int64, comments="#")
        assert find_gaps(t, int(t[0])) == [], path


@pytest.mark.slow
@pytest.mark.parametrize("estimator,integration", [
    ("msckf", "midpoint"), ("smoother", "zoh"),
    # Open: under the midpoint rule the smoother resets once on the gap run (the gap
    # step itself is the same held sample; the bridge densities were set under zoh).
    pytest.param("smoother", "midpoint", marks=pytest.mark.xfail(
        strict=True, reason="smoother resets on the bridged gap under midpoint"))])
def test_a_bridged_half_second_gap_keeps_the_ape_within_three_times_clean(
        mh04, estimator, integration, tmp_path):
    from lbdu_gtsam.runner import RunConfig, run
    clean, gappy = mh04
    cfg = RunConfig(data=clean.path, estimator=estimator, duration_s=40.0,
                    integration=integration)
    _, m_clean = run(cfg, tmp_path / "clean", clean)
    with pytest.warns(UserWarning, match=r"IMU gap bridged at 20\.000 s"):
        _, m_gap = run(dataclasses.replace(cfg, imu_gaps=ImuGapMode.BRIDGE), tmp_path / "gap",
                       gappy)
    assert m_clean["diverged"] is None and m_gap["diverged"] is None
    assert m_gap["ape_m"] < 3 * m_clean["ape_m"]
    (g,) = m_gap["bridged_imu_gaps"]
    assert g["start_s"] == pytest.approx(20.0, abs=0.005) and g["length_s"] == pytest.approx(
        0.5, abs=0.006)
    assert json.loads((tmp_path / "gap" / "metrics.json").read_text())["bridged_imu_gaps"] == [g]


def test_lbdu_run_stops_at_a_gap_with_exit_2(tmp_path, capsys):
    from lbdu_gtsam.sim.simulate import simulate
    from lbdu_gtsam.io.asl import load_sequence
    d = tmp_path / "seq"
    simulate(d, duration_s=4.0, seed=3)
    csv = d / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines(keepends=True)
    csv.write_text("".join(lines[:301] + lines[401:]))   # 100 samples = 0.5 s cut out
    t_ns = int(lines[300].split(",")[0])
    start_s = (t_ns - load_sequence(d).t0_ns) * 1e-9
    assert main(["run", "--data", str(d), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("lbdu run: error: IMU samples: 1 gap(s)")
    assert f"{start_s:.3f} s after the sequence start (t_ns {t_ns}), lasts 0.505 s" in err
    with pytest.warns(UserWarning, match=rf"IMU gap bridged at {start_s:.3f} s"):
        assert main(["run", "--data", str(d), "--out", str(tmp_path / "b"), "--imu-gaps",
                     "bridge"]) == 0
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["bridged_imu_gaps"][0][
        "t_ns"] == t_ns
    assert main(["run", "--data", str(d), "--out", str(tmp_path / "m"), "--max-imu-gap",
                 "0.6"]) in (0, 3)                               # past the gap check
    assert "gap(s)" not in capsys.readouterr().err
    assert main(["integrate", "--data", str(d), "--mode", "raw"]) == 2
    err = capsys.readouterr().err
    assert "lbdu integrate: error: IMU samples: 1 gap(s)" in err and "--imu-gaps" not in err
