"""``lbdu bench loop``'s verdict: paired medians over vision seeds, each criterion."""

from lbdu_gtsam.diagnose.loop_bench import CaseResult, median_ratio, table


def _case(effect, first, size, m, m2):
    return CaseResult(effect, 0.01 if effect else 0.0, first, 1 if first == effect else 3, size,
                      (), {"msckf": m, "smoother": m}, {"msckf": m2, "smoother": m2})


def test_control_is_judged_on_the_median_paired_change_not_one_seed():
    # seed 2's run moved by +54 %, the other two by 1-2 %: the median paired change is 1.7 %
    control = _case(None, "none", (), (0.10, 0.06, 0.13), (0.101, 0.061, 0.20))
    assert abs(median_ratio(control.ape_m2["msckf"], control.ape_m["msckf"]) - 0.061 / 0.06 + 1) < 1e-12
    good = _case("gyro_scale", "gyro_scale", (0.0101, 0.0095, 0.011), (0.2, 0.1, 0.3),
                 (0.104, 0.063, 0.12))
    lines, ok = table(control, [good])
    assert ok and "+1.7 %" in lines[-1] and lines[-1].endswith("PASS |")
    # the control's mean change (+19 %) would have failed it
    assert sum(b / a for a, b in zip(control.ape_m["msckf"], control.ape_m2["msckf"])) / 3 - 1 > 0.05


def test_each_criterion_fails_on_its_own():
    control = _case(None, "none", (), (0.10, 0.06, 0.13), (0.10, 0.06, 0.13))
    ok_case = ("gyro_scale", "gyro_scale", (0.0101,), (0.2, 0.1, 0.3), (0.10, 0.06, 0.13))
    assert table(control, [_case(*ok_case)])[1]
    for bad in (("gyro_scale", "imu_time_offset", *ok_case[2:]),           # not ranked first
                ("gyro_scale", "gyro_scale", (0.0125,), *ok_case[3:]),     # 25 % off in size
                ("gyro_scale", "gyro_scale", (0.0101,), ok_case[3], (0.12, 0.07, 0.15))):  # APE +15 %
        lines, ok = table(control, [_case(*bad)])
        assert not ok and "FAIL" in lines[2]
    drifting = _case(None, "none", (), (0.10, 0.06, 0.13), (0.11, 0.066, 0.14))  # +8-10 %
    assert not table(drifting, [_case(*ok_case)])[1]
