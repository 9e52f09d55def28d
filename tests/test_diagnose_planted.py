"""Undeclared effects planted into real EuRoC IMU data are found, sized and fixed.

Data: 100 s of MH_05_difficult (a train sequence), samples 2000-22000. Effects
are planted with ``effects.EFFECTS[name]().apply`` and declared nowhere. Sizes
(realistic for a MEMS IMU, detectable in 100 s): 1 % gyro scale, 5 mrad gyro
misalignment, 1e-3 rad/s per m/s^2 g-sensitivity, 5 ms time offset, 5 cm lever
arm, 4e-5 rad/s/s gyro bias ramp (0.004 rad/s over the stretch).

The real data already carries effects (the baseline analysis accepts some);
they are removed with the baseline's own fix first, and sizes are compared with
the same analysis on the unmodified data. Accelerometer-only effects (scale,
misalignment, nonlinearity, drift, gravity) are not in the list: on 100 s their
standard errors are several times the plausible sizes (see the report).
"""

import dataclasses

import numpy as np
import pytest

from lbdu_gtsam.diagnose.calibration import ImuCalibration
from lbdu_gtsam.diagnose.pipeline import (Options, SegmentBias, calibration_of, open_loop_errors,
                                          trace, with_imu)
from lbdu_gtsam.diagnose.regression import Selection, nested_tests
from lbdu_gtsam.diagnose.residuals import gt_at_imu
from lbdu_gtsam.effects import EFFECTS
from lbdu_gtsam.io.asl import load_sequence

PLANTS = {
    "gyro_scale": np.array([0.01, 0.01, 0.01]),
    "gyro_misalignment": np.array([0.005, 0.005, 0.005]),
    "gyro_g_sensitivity": np.array([1e-3, 1e-3, 1e-3]),
    "imu_time_offset": np.array([0.005]),
    "imu_lever_arm": np.array([0.05, 0.05, 0.05]),
    "gyro_bias_drift": np.array([4e-5, 4e-5, 4e-5]),
}
METRIC = {"imu_lever_arm": "ape_m"}  # the others show in orientation
OPTS = Options()


def single_estimates(problem):
    d = problem.design
    return {t.name: t for t in nested_tests(d, d.nuisance, list(d.columns))}


def error(seq, problem, sel, metric):
    """Open-loop 1 s error with the per-segment bias fitted jointly with ``sel``'s effects."""
    return open_loop_errors(seq, 1.0, SegmentBias(problem, sel, OPTS.segment_s))[metric]


@pytest.fixture(scope="module")
def base(euroc_root):
    seq = load_sequence(euroc_root / "MH_05_difficult")
    seq = dataclasses.replace(seq, imu=seq.imu.slice(2000, 22000))
    cal = calibration_of(trace([seq], OPTS)[1])
    clean = with_imu(seq, cal)
    problem, sel = trace([clean], OPTS)
    return dict(seq=seq, cal=cal, clean=clean, problem=problem, sel=sel,
                est=single_estimates(problem), R_WB=gt_at_imu(seq).R_WB)


def planted(base, effects):
    imu = base["seq"].imu
    for name, value in effects:
        imu = EFFECTS[name]().apply(imu, value, base["R_WB"])
    return with_imu(dataclasses.replace(base["seq"], imu=imu), base["cal"])


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PLANTS))
def test_planted_effect_ranked_first_sized_and_fixed(base, name):
    value = PLANTS[name]
    seq = planted(base, [(name, value)])
    problem, sel = trace([seq], OPTS)
    assert sel.accepted and sel.accepted[0].name == name
    est = single_estimates(problem)[name].theta - base["est"][name].theta
    np.testing.assert_array_less(np.abs(est - value), 0.2 * np.abs(value))
    metric = METRIC.get(name, "aoe_deg")
    e_clean = error(base["clean"], base["problem"], Selection(), metric)
    e_planted = error(seq, problem, Selection(), metric)
    # The fix re-integrates corrected samples; the bias is the one fitted with the effect.
    fixed = with_imu(seq, ImuCalibration([(name, sel.accepted[0].theta)]))
    e_fixed = error(fixed, problem, Selection(sel.accepted[:1]), metric)
    assert e_planted > e_clean
    assert e_fixed - e_clean < 0.5 * (e_planted - e_clean)


@pytest.mark.slow
def test_two_planted_effects_both_found(base):
    seq = planted(base, [("gyro_scale", PLANTS["gyro_scale"]),
                         ("imu_time_offset", PLANTS["imu_time_offset"])])
    _, sel = trace([seq], OPTS)
    assert {t.name for t in sel.accepted} >= {"gyro_scale", "imu_time_offset"}


def test_real_data_after_its_own_fix_has_nothing_left(base):
    """Negative control on real data: once the effects really present are removed,
    no candidate stays significant on the same stretch."""
    assert base["sel"].accepted == []


def test_clean_simulation_gives_no_effect():
    """Negative control: simulated sensor noise and quantization, no bias law, no effect."""
    from lbdu_gtsam.sim.simulate import simulate
    seq = simulate(preset="euroc-like", duration_s=60, seed=7, bias=False)
    _, sel = trace([seq], OPTS)
    assert sel.accepted == []
    assert all(t.p_holm >= OPTS.alpha for t in sel.tests[0])
