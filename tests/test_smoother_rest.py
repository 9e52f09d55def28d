"""Rest factors of the smoother (``lbdu_gtsam.smoother.graph.rest_factors``).

The simulated platform stands still for its first ~2.6 s, like EuRoC's starts.
The initial state has the true pose and velocity but a zero bias, as a static
alignment gives, so at rest the IMU drifts unless the features' rest is used.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import V, X

from lbdu_gtsam.estimator import EstimationProblem, InitialState
from lbdu_gtsam.imu_model import bind_raw
from lbdu_gtsam.options import EstimatorOptions, from_mapping
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.smoother.graph import GraphOptions, rest_factors
from lbdu_gtsam.smoother.fixed_lag import run_smoother
from lbdu_gtsam.vision.motion import RestOptions
from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks


@pytest.fixture(scope="module")
def resting_start():
    seq = simulate(None, "euroc-like", duration_s=6.0, seed=3)
    tracks = simulate_tracks(seq, seed=0, config=SynthConfig(pixel_sigma_px=0.3))
    g = seq.gt.interpolate(np.array([seq.imu.t_ns[0]]))
    x0 = InitialState(int(seq.imu.t_ns[0]), g.R_WB[0], g.v_WB[0], g.p_WB[0], np.zeros(6))
    return seq, tracks, x0


def test_rest_factors_are_gtsams_own_with_the_stated_sigmas():
    opts, sigma_mps = GraphOptions(), RestOptions().sigma_mps
    prior, between = rest_factors(4, True, opts, sigma_mps)
    assert isinstance(prior, gtsam.PriorFactorVector)
    assert isinstance(between, gtsam.BetweenFactorPose3)
    assert len(rest_factors(4, False, opts, sigma_mps)) == 1
    assert len(rest_factors(4, True, GraphOptions(zupt_between=False), sigma_mps)) == 1
    v = gtsam.Values()
    v.insert(V(4), np.array([sigma_mps, 0.0, 0.0]))
    T = gtsam.Pose3(gtsam.Rot3.Rz(opts.zupt_rot_rad), np.array([0.0, 2 * opts.zupt_pos_m, 0.0]))
    v.insert(X(3), T)
    v.insert(X(4), T.compose(gtsam.Pose3(gtsam.Rot3.Rz(opts.zupt_rot_rad), np.zeros(3))))
    # Error 0.5 |r / sigma|^2: one sigma of velocity; one sigma of rotation.
    assert prior.error(v) == pytest.approx(0.5)
    assert between.error(v) == pytest.approx(0.5, rel=1e-6)


def test_rest_factors_stop_the_drift_at_rest(resting_start):
    seq, tracks, x0 = resting_start
    model = bind_raw(seq.imu, seq.noise)
    # The tracks' noise is 0.3 px; 0.5 px stated keeps the rest test (2 sigma_px = 1 px)
    # above the noise, which the undistortion enlarges towards the image border.
    runs = {name: run_smoother(EstimationProblem(
                seq, model, tracks, x0,
                from_mapping(EstimatorOptions, {"camera": {"sigma_px": 0.5}, **opts})))
            for name, opts in (("with", {}), ("without", {"rest": {"disparity_px": 0.0}}))}
    gt = seq.gt.interpolate(runs["with"].t_ns)
    still = np.linalg.norm(gt.v_WB, axis=1) < 1e-6
    err = {k: (np.linalg.norm(r.p_WB - gt.p_WB, axis=1), np.linalg.norm(r.v_WB - gt.v_WB, axis=1))
           for k, r in runs.items()}
    d = runs["with"].diagnostics
    assert runs["without"].diagnostics["rest_keyframes"] == 0
    # Nearly every still camera keyframe (5 per second) is at rest, with all but the
    # first of a run of them linked to the one before.
    assert d["rest_keyframes"] >= 0.8 * still[1:].sum()
    assert d["no_motion_factors"] == d["rest_keyframes"] - 1
    assert len(runs["with"].resets) == 0
    # Over the rest, position and velocity errors fall to a fraction of the drift.
    assert err["with"][0][still].max() < 0.25 * err["without"][0][still].max()
    assert err["with"][1][still].max() < 0.25 * err["without"][1][still].max()
    # Once moving, the vision factors take over; the better start is kept.
    rms = {k: float(np.sqrt(np.mean(e[0] ** 2))) for k, e in err.items()}
    assert rms["with"] < rms["without"]
