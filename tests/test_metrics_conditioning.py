"""Ill-conditioned alignment (a static or 3-pose path) falls back to the first pose; the
ground truth's coverage of the estimate is reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimatorResult
from lbdu_gtsam.eval.align import MAX_ALIGN_ROT_STD_DEG, align, align_poses, rotation_std_deg
from lbdu_gtsam.eval.metrics import evaluate
from lbdu_gtsam.io.asl import load_groundtruth
from lbdu_gtsam.io.tum import write_tum
from lbdu_gtsam.runner import evaluate as run_metrics
from lbdu_gtsam.types import EUROC_NOISE, GroundTruth, ImuSamples, Sequence

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
R_OFF = so3.exp(np.array([0.0, 0.0, np.radians(40.0)]))   # the estimator's own world frame
T_OFF = np.array([1.0, -2.0, 0.5])


def perturbed(gt: GroundTruth, span_s: float, n: int | None = None,
              drift_deg_s: float = 0.5) -> tuple[GroundTruth, float]:
    """The first ``span_s`` of ``gt`` (``n`` poses of it), with an orientation drift about
    ``AXIS`` growing from 0 and mm of position drift, in another world frame; and the true
    AOE, the RMS of the drift angle."""
    idx = np.nonzero(gt.t_ns - gt.t_ns[0] <= int(span_s * 1e9))[0]
    if n is not None:
        idx = idx[np.linspace(0, len(idx) - 1, n).round().astype(int)]
    t_s = (gt.t_ns[idx] - gt.t_ns[0]) * 1e-9
    theta = np.radians(drift_deg_s) * t_s
    R = R_OFF @ gt.R_WB[idx] @ so3.exp(theta[:, None] * AXIS)
    p = (gt.p_WB[idx] + np.c_[4e-3 * t_s, -3e-3 * t_s, 2e-3 * t_s ** 2]) @ R_OFF.T + T_OFF
    return (GroundTruth(gt.t_ns[idx], p, so3.quat_from_matrix(R)),
            float(np.degrees(np.sqrt(np.mean(theta ** 2)))))


@pytest.fixture(scope="module")
def v101_gt(euroc_root: Path) -> GroundTruth:
    return load_groundtruth(euroc_root / "V1_01_easy")  # 20 Hz re-estimate; standing first 4.7 s


@pytest.mark.parametrize("method", ["se3", "sim3"])
def test_static_start_falls_back_to_the_first_pose(v101_gt: GroundTruth, method: str) -> None:
    est, true_aoe = perturbed(v101_gt, 2.0)
    ev = evaluate(est, v101_gt, align_method=method)
    assert ev.alignment.method == "origin"
    assert ev.alignment.fallback.startswith(f"ill-conditioned {method}: the rotation is fixed "
                                            "only to +-")
    assert ev.alignment.rot_std_deg > 4 * MAX_ALIGN_ROT_STD_DEG   # measured 30, 40 deg
    # The first poses coincide, so what is left is exactly the planted drift.
    assert ev.absolute.aoe_deg == pytest.approx(true_aoe, abs=1e-6)   # 0.58 deg
    assert true_aoe == pytest.approx(0.5809, abs=1e-4)
    d = ev.to_dict()
    assert d["align"] == "origin" and d["alignment"].startswith("origin (ill-conditioned")


def test_three_poses_fall_back(v101_gt: GroundTruth) -> None:
    est, true_aoe = perturbed(v101_gt, 10.0, n=3, drift_deg_s=0.5)
    ev = evaluate(est, v101_gt)
    assert ev.alignment.method == "origin", ev.alignment
    assert ev.absolute.aoe_deg == pytest.approx(true_aoe, abs=1e-6)


def test_collinear_and_two_poses_fall_back() -> None:
    t = np.arange(5, dtype=np.int64) * 10**8
    p = np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)]
    R = np.tile(np.eye(3), (5, 1, 1))
    al = align_poses(p, R, p + 1.0, R)
    assert al.method == "origin" and "do not fix a rotation" in al.fallback
    np.testing.assert_allclose(al.t, [1.0, 1.0, 1.0])
    ev = evaluate(GroundTruth(t[:2], p[:2], so3.quat_from_matrix(R[:2])),
                  GroundTruth(t[:2], p[:2], so3.quat_from_matrix(R[:2])))
    assert ev.alignment.method == "origin" and ev.absolute.ape_m == 0.0


def test_overflowing_positions_stay_an_error() -> None:
    """A diverged estimate is not rescued by the fallback: the runner records it as diverged."""
    R = np.tile(np.eye(3), (5, 1, 1))
    p = np.c_[np.arange(5.0), np.arange(5.0) ** 2, np.zeros(5)]
    with pytest.raises(DataError, match=r"positions up to 1e\+200 m cannot be aligned: the "
                       "estimator diverged"):
        align_poses(p * 1e200 / 16, R, p, R)


def test_rotation_std_matches_monte_carlo() -> None:
    """The closed form against the spread of fitted rotations on a smooth, elongated path
    (worst axis x) with white position errors."""
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 2 * np.pi, 200)
    x = np.c_[3 * np.cos(t), 0.4 * np.sin(t), 0.2 * np.sin(2 * t)]
    angles, stds = [], []
    for _ in range(300):
        y = x + rng.normal(0.0, 0.02, x.shape)
        al = align(x, y, "se3")
        angles.append(so3.log(al.R))
        stds.append(rotation_std_deg(x, y, al))
    empirical = np.degrees(np.std(np.asarray(angles)[:, 0]))
    assert np.mean(stds) == pytest.approx(empirical, rel=0.1)   # measured -1 %


def test_real_pair_stays_se3(v101_gt: GroundTruth, euroc_root: Path) -> None:
    """V1_01's two real ground truths (well spread): no fallback, the se3 numbers as before."""
    tum = load_groundtruth(euroc_root / "V1_01_easy/mav0/state_groundtruth_estimate0/"
                           "groundtruth.tum.txt")
    ev = evaluate(tum, v101_gt)
    assert ev.alignment.method == "se3" and ev.alignment.fallback is None
    assert ev.alignment.rot_std_deg < 0.1   # measured 0.025 deg
    assert ev.absolute.ape_m == pytest.approx(0.0362, abs=1e-4)


def test_cli_eval_says_origin_and_coverage(tmp_path: Path, v101_gt: GroundTruth, capsys,
                                           euroc_root: Path) -> None:
    est, true_aoe = perturbed(v101_gt, 2.0)
    f = tmp_path / "est.tum"
    write_tum(f, est.t_ns, est.p_WB, est.q_WB_wxyz)
    gt_csv = euroc_root / "V1_01_easy/mav0/state_groundtruth_estimate0/data.csv"
    assert main(["eval", str(f), str(gt_csv)]) == 0
    out = capsys.readouterr().out
    assert "alignment     origin (ill-conditioned se3: the rotation is fixed only to +-" in out
    assert f"AOE  {true_aoe:10.4f} deg" in out
    assert main(["eval", str(f), str(gt_csv), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["align"] == "origin" and d["scored_fraction"] == 1.0


def _gt_shorter(v101_gt: GroundTruth) -> tuple[GroundTruth, GroundTruth]:
    """30 s of estimate (the ground truth itself, rigidly moved) against 12 s of ground truth."""
    keep = v101_gt.t_ns - v101_gt.t_ns[0] <= 30 * 10**9
    est = GroundTruth(v101_gt.t_ns[keep], v101_gt.p_WB[keep] @ R_OFF.T + T_OFF,
                      so3.quat_from_matrix(R_OFF @ v101_gt.R_WB[keep]))
    short = v101_gt.t_ns - v101_gt.t_ns[0] <= 12 * 10**9
    gt = GroundTruth(v101_gt.t_ns[short], v101_gt.p_WB[short], v101_gt.q_WB_wxyz[short])
    return est, gt


def test_gt_shorter_than_the_estimate_is_reported(v101_gt: GroundTruth, tmp_path: Path,
                                                  capsys) -> None:
    est, gt = _gt_shorter(v101_gt)
    d = evaluate(est, gt).to_dict()
    assert d["gt_covered_s"] == pytest.approx(12.0, abs=0.05)
    assert d["est_span_s"] == pytest.approx(30.0, abs=0.05)
    assert d["n_estimates"] == len(est)
    assert d["scored_fraction"] == pytest.approx(d["n_associated"] / len(est))
    assert d["scored_fraction"] == pytest.approx(12 / 30, abs=0.01)
    f, g = tmp_path / "est.tum", tmp_path / "gt.tum"
    write_tum(f, est.t_ns, est.p_WB, est.q_WB_wxyz)
    write_tum(g, gt.t_ns, gt.p_WB, gt.q_WB_wxyz)
    assert main(["eval", str(f), str(g)]) == 0
    assert (f"coverage      ground truth covers 12.0 s of the estimate's 30.0 s; "
            f"{d['n_associated']} of {len(est)} estimates scored "
            f"({d['scored_fraction']:.1%})") in capsys.readouterr().out
    assert d["ape_m"] < 1e-9 and d["aoe_deg"] < 1e-6  # the covered part, exactly


def test_run_metrics_record_coverage(v101_gt: GroundTruth) -> None:
    """``lbdu run``'s metrics.json (runner.evaluate) carries the coverage fields."""
    est, gt = _gt_shorter(v101_gt)
    imu = ImuSamples(est.t_ns, np.zeros((len(est), 3)), np.zeros((len(est), 3)))
    seq = Sequence("s", Path("."), imu, EUROC_NOISE, gt=gt)
    res = EstimatorResult(est.t_ns, est.p_WB, est.q_WB_wxyz, np.zeros((len(est), 3)),
                          np.zeros((len(est), 6)))
    m = run_metrics(seq, res)
    assert m["gt_covered_s"] == pytest.approx(12.0, abs=0.05)
    assert m["scored_fraction"] == pytest.approx(0.4, abs=0.01)
    assert m["align"] == "se3"
