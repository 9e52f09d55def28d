"""Undeclared effects planted into real EuRoC IMU data are found, sized and fixed.

Data: 100 s of MH_05_difficult (a train sequence), samples 2000-22000. Effects
are planted with ``effects.EFFECTS[name]().apply`` and declared nowhere; every
catalogue entry is planted once, and two pairs together.

The real data already carries effects (the baseline analysis accepts some);
they are removed with the baseline's own fix first, and sizes are compared with
the same analysis on the unmodified data (the planted estimate minus the
baseline's). The fix is evaluated as the pipeline does: its calibration applied
(a fitted gravity as the integration's gravity), the per-segment bias
re-estimated on the fixed data.

Gyro and timing sizes are realistic for a MEMS IMU: 1 % gyro scale, 5 mrad gyro
misalignment, 1e-3 rad/s per m/s^2 g-sensitivity, 5 ms time offset, 5 cm lever
arm, 4e-5 rad/s/s gyro bias ramp (0.004 rad/s over the stretch).

Accelerometer-only effects are not resolved at realistic sizes on 100 s of a
multirotor: the specific force stays near its mean (gravity on x, the body's
tilt on z, |f_y| ~ 0.5 m/s^2), and the per-segment bias absorbs the mean.
Standard errors of the analysis on the unmodified data (x, y, z): accel scale
1.8/1.8/1.8 %, accel misalignment 8/13/25 mrad, accel nonlinearity
1.0e-3/2.3e-2/2.6e-3 per m/s^2, accel bias ramp 6/4/6e-4 m/s^2 per s, gravity
0.055 m/s^2. The planted sizes are several of those and, except the
misalignment, far larger than real sensors have; each was also checked with the
opposite sign (found, sized, fixed), so the result does not rest on the data's
own sub-threshold effects (+4 % y/z accel scale, +1.4e-3 m/s^2/s x/z ramp):

- ``accel_scale`` 10 % (datasheet tolerances are a few %; -5 % is not found).
- ``accel_misalignment`` 50 mrad (2.9 deg; uncalibrated parts reach ~1 deg).
- ``accel_bias_drift`` 3e-3 m/s^2 per s (0.3 m/s^2 over the stretch, far above
  a warmed-up MEMS drift).
- ``accel_nonlinearity`` (3e-3, 0.1, 1e-2) per m/s^2, i.e. 3 % of the reading
  at 1 g on x: tens of times any datasheet value, so a real nonlinearity is not
  resolvable here. On x and z, where f stays near its mean, the quadratic term
  is a scale error plus a bias; only y (mean ~0) tells them apart, so y must be
  planted too (x and z alone rank ``accel_scale`` first) and at 0.1 y is at the
  edge: the opposite-sign plant sizes y 21 % high.
- ``gravity_magnitude`` 0.5 m/s^2. Local gravity differs from 9.81 by at most
  ~0.03 m/s^2 (9.78 at the equator, 9.83 at the poles), below the standard
  error: along the body it is nearly constant and trades against the bias, and
  only attitude changes (tilt std ~2.5 deg here) separate the two. So no
  physical gravity error is resolvable on this stretch; 0.5 (a wrong gravity
  constant) checks the path from trace to fix.
"""

import dataclasses

import numpy as np
import pytest

from lbdu_gtsam.diagnose.calibration import ImuCalibration
from lbdu_gtsam.diagnose.pipeline import (Options, SegmentBias, calibration_of, diagnose,
                                          open_loop_errors, trace, with_imu)
from lbdu_gtsam.diagnose.regression import Selection, nested_tests
from lbdu_gtsam.diagnose.residuals import gt_at_imu
from lbdu_gtsam.effects import EFFECTS
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.types import GRAVITY_MPS2

PLANTS = {
    "gyro_scale": np.array([0.01, 0.01, 0.01]),
    "gyro_misalignment": np.array([0.005, 0.005, 0.005]),
    "gyro_g_sensitivity": np.array([1e-3, 1e-3, 1e-3]),
    "imu_time_offset": np.array([0.005]),
    "imu_lever_arm": np.array([0.05, 0.05, 0.05]),
    "gyro_bias_drift": np.array([4e-5, 4e-5, 4e-5]),
    "accel_scale": np.array([0.1, 0.1, 0.1]),
    "accel_misalignment": np.array([0.05, 0.05, 0.05]),
    "accel_nonlinearity": np.array([3e-3, 0.1, 1e-2]),
    "accel_bias_drift": np.array([3e-3, 3e-3, 3e-3]),
    "gravity_magnitude": np.array([0.5]),
}
# Accelerometer-side effects show in position; the others in orientation.
ACCEL_SIDE = {"imu_lever_arm", "accel_scale", "accel_misalignment", "accel_nonlinearity",
              "accel_bias_drift", "gravity_magnitude"}
PAIRS = [("gyro_scale", "imu_time_offset"), ("accel_bias_drift", "accel_misalignment")]
OPTS = Options()
NUISANCE_ONLY = dataclasses.replace(OPTS, candidates=())


def metric_of(name):
    return "ape_m" if name in ACCEL_SIDE else "aoe_deg"


def single_estimates(problem):
    d = problem.design
    return {t.name: t for t in nested_tests(d, d.nuisance, list(d.columns))}


def joint_estimate(problem, name, others):
    """``name``'s estimate adjusted for the ``others`` (fitted together with them)."""
    d = problem.design
    base = np.c_[d.nuisance, *[d.columns[o] for o in others]]
    return nested_tests(d, base, [name])[0].theta


def error(seq, metric, problem=None, gravity=GRAVITY_MPS2):
    """Open-loop 1 s error with the per-segment bias fitted on ``seq`` (nuisance only;
    ``problem``: ``seq``'s traced problem where already at hand)."""
    problem = trace([seq], NUISANCE_ONLY, gravity=gravity)[0] if problem is None else problem
    bias = SegmentBias(problem, Selection(), OPTS.segment_s)
    return open_loop_errors(seq, 1.0, bias, gravity=gravity)[metric]


def fixed_error(seq, calib, metric):
    return error(with_imu(seq, calib), metric, gravity=calib.gravity_mps2)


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


def assert_fix_removes_most(base, seq, problem, calib, metric):
    e_clean = error(base["clean"], metric, base["problem"])
    e_planted = error(seq, metric, problem)
    e_fixed = fixed_error(seq, calib, metric)
    assert e_planted > e_clean
    assert e_fixed - e_clean < 0.5 * (e_planted - e_clean)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PLANTS))
def test_planted_effect_ranked_first_sized_and_fixed(base, name):
    value = PLANTS[name]
    seq = planted(base, [(name, value)])
    problem, sel = trace([seq], OPTS)
    assert sel.accepted and sel.accepted[0].name == name
    est = single_estimates(problem)[name].theta - base["est"][name].theta
    np.testing.assert_array_less(np.abs(est - value), 0.2 * np.abs(value))
    calib = ImuCalibration([(name, sel.accepted[0].theta)])
    assert_fix_removes_most(base, seq, problem, calib, metric_of(name))


@pytest.mark.slow
@pytest.mark.parametrize("pair", PAIRS, ids="+".join)
def test_two_planted_effects_found_sized_and_fixed(base, pair):
    seq = planted(base, [(n, PLANTS[n]) for n in pair])
    problem, sel = trace([seq], OPTS)
    assert {t.name for t in sel.accepted} >= set(pair)
    for name, other in (pair, pair[::-1]):
        est = (joint_estimate(problem, name, [other])
               - joint_estimate(base["problem"], name, [other]))
        np.testing.assert_array_less(np.abs(est - PLANTS[name]), 0.2 * np.abs(PLANTS[name]))
    assert_fix_removes_most(base, seq, problem, calibration_of(sel), metric_of(pair[0]))


def test_real_data_after_its_own_fix_has_nothing_left(base):
    """Negative control on real data: once the effects really present are removed,
    no candidate stays significant on the same stretch."""
    assert base["sel"].accepted == []


def test_clean_simulation_gives_no_effect():
    """Negative control: simulated sensor noise and quantization, no bias law, no effect."""
    seq = simulate(preset="euroc-like", duration_s=60, seed=7, bias=False)
    _, sel = trace([seq], OPTS)
    assert sel.accepted == []
    assert all(t.p_holm >= OPTS.alpha for t in sel.tests[0])


def test_pipeline_fix_of_gravity_uses_it_in_the_open_loop_after():
    """``diagnose``'s open-loop "after" integrates with the fitted gravity (not a sample
    term), so the fix of a planted 0.3 m/s^2 gravity error removes its position error;
    a simulation, where gravity is resolvable in 30 s halves."""
    dg = 0.3
    seq = simulate(preset="euroc-like", duration_s=60, seed=7, bias=False,
                   effects=[("gravity_magnitude", dg)])
    opts = Options(candidates=("gravity_magnitude",), stat_windows_s=(1.0,), horizons_s=(1.0,))
    d = diagnose([seq], opts=opts)
    assert abs(d.calibration.gravity_mps2 - GRAVITY_MPS2 - dg) < 0.2 * dg
    (row,) = d.json["before_after_open_loop"]
    assert row["after"]["ape_m"] < 0.5 * row["before"]["ape_m"]
