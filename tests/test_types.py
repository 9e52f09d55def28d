"""GroundTruth coverage and interpolation, stamp helpers, ImuNoise PSDs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import (EUROC_NOISE, GroundTruth, check_increasing, decimal_seconds_to_ns,
                              median_rate_hz, seconds)

T0 = 1_403_636_579_758_555_392  # a EuRoC stamp: 19 digits, beyond float64's precision
MS = 1_000_000


def _gt(t_ms: list[int], seed: int = 0) -> GroundTruth:
    rng = np.random.default_rng(seed)
    n = len(t_ms)
    q = Rotation.from_rotvec(rng.normal(scale=0.5, size=(n, 3))).as_quat()
    return GroundTruth(T0 + np.asarray(t_ms, dtype=np.int64) * MS, rng.normal(size=(n, 3)),
                       np.c_[q[:, 3], q[:, :3]], rng.normal(size=(n, 3)))


@pytest.mark.parametrize("t_ms, match", [
    ([0, 10, 5, 15], r"row 2: timestamp \d+ goes backwards"),
    ([0, 5, 10, 10], r"row 3: timestamp \d+ repeats"),
])
def test_unsorted_or_repeated_stamps_are_rejected(t_ms: list[int], match: str) -> None:
    with pytest.raises(DataError, match=r"^ground truth, field 't_ns': " + match):
        _gt(t_ms)


def test_row_counts_and_stamp_type_are_checked() -> None:
    g = _gt([0, 5, 10])
    with pytest.raises(DataError, match=r"field 'p_WB': expected shape \(3, 3\)"):
        GroundTruth(g.t_ns, g.p_WB[:2], g.q_WB_wxyz)
    with pytest.raises(DataError, match=r"field 'v_WB': expected shape \(3, 3\)"):
        GroundTruth(g.t_ns, g.p_WB, g.q_WB_wxyz, g.v_WB[:, :2])
    with pytest.raises(DataError, match=r"field 't_ns': expected \(N,\) integer ns stamps"):
        GroundTruth(g.t_ns * 1e-9, g.p_WB, g.q_WB_wxyz)


def test_gaps_and_coverage_with_exact_stamps_after_a_gap() -> None:
    g = _gt([0, 5, 10, 15, 1000, 1005])
    assert g.max_interp_gap_s == pytest.approx(0.02)  # 4 x 5 ms
    assert g.gaps() == [(T0 + 15 * MS, T0 + 1000 * MS)]
    q = T0 + np.array([-1, 0, 7, 15, 16, 500, 999, 1000, 1003, 1005, 1006]) * MS
    assert g.covered(q).tolist() == [False, True, True, True, False, False, False, True, True,
                                     True, False]


def test_interpolate_against_scipy_and_linear() -> None:
    g = _gt([0, 5, 10, 15])
    t = T0 + np.array([0, 1, 7, 12, 15]) * MS + np.array([0, 0, 123, 0, 0])
    out = g.interpolate(t)
    t_rel = seconds(t, T0)
    t_src = seconds(g.t_ns, T0)
    want_R = Slerp(t_src, Rotation.from_quat(g.q_WB_wxyz[:, [1, 2, 3, 0]]))(t_rel).as_matrix()
    np.testing.assert_allclose(so3.quat_to_matrix(out.q_WB_wxyz), want_R, atol=1e-12)
    for name in ("p_WB", "v_WB"):
        want = np.stack([np.interp(t_rel, t_src, getattr(g, name)[:, k]) for k in range(3)], -1)
        np.testing.assert_allclose(getattr(out, name), want, atol=1e-12)
    # On a sample's stamp, the sample itself, bit for bit.
    for k, j in ((0, 0), (4, 3)):
        np.testing.assert_array_equal(out.q_WB_wxyz[k], g.q_WB_wxyz[j])
        np.testing.assert_array_equal(out.p_WB[k], g.p_WB[j])


def test_interpolate_refuses_gaps_and_names_the_stamp() -> None:
    g = _gt([0, 5, 10, 15, 1000, 1005])
    bad = T0 + 500 * MS
    with pytest.raises(DataError, match=rf"^ground truth: no pose at t={bad} ns: outside the "
                       rf"ground-truth span \[{T0}, {T0 + 1005 * MS}\] or inside a gap longer "
                       r"than 0\.020 s"):
        g.interpolate(np.array([T0, bad]))
    out = g.interpolate(T0 + np.array([5, 500, 1000]) * MS, strict=False)
    assert np.isnan(out.p_WB[1]).all() and np.isnan(out.q_WB_wxyz[1]).all()
    # The exact sample after the gap is returned (it used to be refused).
    np.testing.assert_array_equal(out.p_WB[2], g.p_WB[4])
    np.testing.assert_array_equal(out.q_WB_wxyz[0], g.q_WB_wxyz[1])
    with pytest.raises(DataError, match=r"^ground-truth query, field 't_ns': row 1: timestamp"):
        g.interpolate(T0 + np.array([7, 6]) * MS)


def test_seconds_keep_the_nanosecond() -> None:
    t = np.array([T0, T0 + 1, T0 + 86_400 * 10**9 + 7], dtype=np.int64)
    s = seconds(t, T0)
    assert s.tolist() == [0.0, 1e-9, 86_400 + 7e-9]
    assert float(T0 + 1) * 1e-9 == float(T0) * 1e-9  # float seconds since epoch lose it
    assert np.rint((s - s[0]) * 1e9).astype(np.int64).tolist() == [0, 1, 86_400 * 10**9 + 7]


def test_decimal_seconds_to_ns() -> None:
    assert decimal_seconds_to_ns("1403636579.758555392") == T0
    assert decimal_seconds_to_ns(" 1.403636579758555392e9 ") == T0
    assert decimal_seconds_to_ns("-0.5") == -500_000_000
    assert decimal_seconds_to_ns("1.0000000005") == 1_000_000_000  # half-even below 1 ns
    assert decimal_seconds_to_ns("1.0000000015") == 1_000_000_002
    for bad in ("x", "", "nan", "inf", "1e10"):
        with pytest.raises(ValueError):
            decimal_seconds_to_ns(bad)


def test_median_rate_and_check_increasing() -> None:
    t = T0 + np.r_[np.arange(10) * 5 * MS, 1000 * MS]  # 200 Hz with one dropout
    assert median_rate_hz(t) == pytest.approx(200.0)
    assert np.isnan(median_rate_hz(t[:1]))
    check_increasing("x", t)
    with pytest.raises(DataError, match=r"^f\.csv, line 7: timestamp 4 repeats the previous "
                       r"one 4 \(expected strictly increasing stamps\)"):
        check_increasing("f.csv", np.array([1, 2, 3, 4, 4]), lines=np.arange(3, 8))


def test_noise_psd_vectors() -> None:
    n = EUROC_NOISE
    np.testing.assert_array_equal(n.white_psd(), [n.gyro_noise ** 2] * 3 + [n.accel_noise ** 2] * 3)
    np.testing.assert_array_equal(n.walk_psd(), [n.gyro_walk ** 2] * 3 + [n.accel_walk ** 2] * 3)
