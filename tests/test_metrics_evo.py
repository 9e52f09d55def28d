"""Our metrics against evo's, on real trajectory pairs.

What is defined the same is compared to 1e-6 relative: the association, the
Umeyama alignment (SE(3), Sim(3)), APE, AOE (evo's ``rotation_angle_deg`` is the
same angle as our Log norm), and RPE / ROE on evo's consecutive ground-truth
segments (``all_pairs=False, pairs_from_reference=True``), which are a subset of
ours (see :mod:`lbdu_gtsam.eval.metrics`); the mean is compared, as the paper uses it.
"""

from __future__ import annotations

import evo.core.metrics as evo_metrics  # a hard dependency of the tests: no skip
import numpy as np
import pytest
from evo.core import sync
from evo.core.sync_method import SyncMethod
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit

from lbdu_gtsam import so3
from lbdu_gtsam.eval.metrics import aligned_pair, evaluate, relative_errors
from lbdu_gtsam.io.asl import load_groundtruth
from lbdu_gtsam.types import GroundTruth

PR = evo_metrics.PoseRelation
RMSE = evo_metrics.StatisticsType.rmse
MEAN = evo_metrics.StatisticsType.mean
REL = 1e-6


def to_evo(traj: GroundTruth) -> PoseTrajectory3D:
    return PoseTrajectory3D(positions_xyz=traj.p_WB, orientations_quat_wxyz=traj.q_WB_wxyz,
                            timestamps=traj.t_ns.astype(np.float64) * 1e-9)


@pytest.fixture(scope="module")
def v101_pair(euroc_root):
    d = euroc_root / "V1_01_easy" / "mav0" / "state_groundtruth_estimate0"
    # The 20 Hz re-estimate as "estimate", the original 200 Hz ground truth as reference.
    return load_groundtruth(d / "data.csv"), load_groundtruth(d / "groundtruth.tum.txt")


@pytest.fixture(scope="module")
def mh04_perturbed(euroc_root):
    """MH_04's ground truth (20 Hz) and a perturbed copy: a random similarity, a smooth
    random-walk drift in position and attitude, white noise, and stamp jitter."""
    gt = load_groundtruth(euroc_root / "MH_04_difficult" / "mav0" / "state_groundtruth_estimate0"
                          / "data.csv")
    idx = np.arange(0, len(gt), 10)
    t, p, R = gt.t_ns[idx], gt.p_WB[idx], gt.R_WB[idx]
    n = len(t)
    rng = np.random.default_rng(42)
    drift_p = np.cumsum(np.cumsum(rng.normal(0.0, 5e-6, (n, 3)), axis=0), axis=0)  # ~0.3 m
    drift_R = so3.exp(np.cumsum(rng.normal(0.0, 1e-3, (n, 3)), axis=0))  # ~3 deg
    p_loc = p + drift_p + rng.normal(0.0, 0.01, (n, 3))
    R_loc = R @ drift_R @ so3.exp(rng.normal(0.0, 3e-3, (n, 3)))
    A = so3.exp(rng.normal(0.0, 1.0, 3))
    b = rng.normal(0.0, 5.0, 3)
    s = 0.7
    t_est = t + rng.integers(-3_000_000, 3_000_000, n)  # within the 10 ms tolerance
    est = GroundTruth(t_est, s * p_loc @ A.T + b, so3.quat_from_matrix(A @ R_loc))
    return est, gt


def check_against_evo(est: GroundTruth, gt: GroundTruth, align: str,
                      sync_method: SyncMethod = SyncMethod.nearest_time, rel: float = REL):
    association = "nearest" if sync_method is SyncMethod.nearest_time else "interp"
    ours = aligned_pair(est, gt, align_method=align, association=association)
    ev = evaluate(est, gt, align_method=align, association=association)

    ref_e, est_e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01,
                                               sync_method=sync_method)
    np.testing.assert_allclose(est_e.timestamps, ours.t_ns * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ref_e.positions_xyz, ours.p_gt, rtol=0, atol=1e-6 if
                               association == "interp" else 0)
    r, t, s = est_e.align(ref_e, correct_scale=align == "sim3")
    np.testing.assert_allclose(ours.alignment.R, r, atol=1e-9)
    np.testing.assert_allclose(ours.alignment.t, t, atol=1e-8)
    assert ours.alignment.s == pytest.approx(s, rel=1e-9)

    def evo_ape(rel_kind):
        m = evo_metrics.APE(rel_kind)
        m.process_data((ref_e, est_e))
        return m.get_statistic(RMSE)

    assert ev.absolute.ape_m == pytest.approx(evo_ape(PR.translation_part), rel=rel)
    assert ev.absolute.aoe_deg == pytest.approx(evo_ape(PR.rotation_angle_deg), rel=rel)

    # RPE / ROE: evo's consecutive segments measured on the reference path.
    chain_end = dict(zip(ev.relative.i.tolist(), ev.relative.j.tolist()))
    chain = [0]
    while chain[-1] in chain_end:
        chain.append(chain_end[chain[-1]])
    for rel_kind, ours_all in ((PR.translation_part, "trans_err_m"),
                               (PR.rotation_angle_deg, "rot_err_deg")):
        m = evo_metrics.RPE(rel_kind, delta=1.0, delta_unit=Unit.meters, all_pairs=False,
                            pairs_from_reference=True)
        m.process_data((ref_e, est_e))
        assert m.delta_ids == chain[1:]
        sub = relative_errors(ours.p_est, ours.R_est, ours.p_gt, ours.R_gt, 1.0,
                              pairs=(np.array(chain[:-1]), np.array(chain[1:])))
        per_segment = getattr(sub, ours_all)
        np.testing.assert_allclose(per_segment, m.error, rtol=rel, atol=rel * np.max(m.error))
        assert np.mean(per_segment) == pytest.approx(m.get_statistic(MEAN), rel=rel)
        # Our segments at those starts are the same segments.
        pos = np.searchsorted(ev.relative.i, chain[:-1])
        np.testing.assert_array_equal(getattr(ev.relative, ours_all)[pos], per_segment)
    return ev


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_v101_ground_truth_pair_matches_evo(v101_pair, align):
    est, gt = v101_pair
    ev = check_against_evo(est, gt, align)
    # Both are good estimates of one trajectory: cm-level, as the data README says.
    assert 0.0 < ev.absolute.ape_m < 0.1
    assert ev.n_associated > 2800


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_mh04_perturbed_copy_matches_evo(mh04_perturbed, align):
    est, gt = mh04_perturbed
    ev = check_against_evo(est, gt, align)
    if align == "sim3":
        assert ev.alignment.s == pytest.approx(1 / 0.7, rel=0.01)


def test_interpolated_association_matches_evo(v101_pair):
    # evo interpolates with float-second stamps (~0.2 us resolution at 1.4e9 s), we with
    # integer ns: agreement to 1e-5, not 1e-6. evo also clamps estimate stamps just
    # outside the ground truth to its end pose, where we drop them: compare on the
    # stamps the ground truth covers.
    est, gt = v101_pair
    inside = np.nonzero(gt.covered(est.t_ns))[0]
    assert len(est) - len(inside) < 30  # V1_01: the re-estimate starts 1 s earlier
    est = GroundTruth(est.t_ns[inside], est.p_WB[inside], est.q_WB_wxyz[inside])
    check_against_evo(est, gt, "se3", SyncMethod.interpolation, rel=1e-5)
