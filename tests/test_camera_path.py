"""The smoothed camera path (``--camera-path smoothed``) against a known true motion: a
reference with jitter, glitches and a dropout, a gyro with a bias."""

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.types import GroundTruth, ImuSamples
from lbdu_gtsam.vision.camera_path import smoothed_ground_truth

RATE_IMU, RATE_GT = 200.0, 120.0


def _true_motion(t_s: np.ndarray):
    """A body turning at up to about 2 rad/s about changing axes, moving on a loop."""
    phi = np.c_[0.8 * np.sin(1.1 * t_s), 0.5 * np.sin(0.7 * t_s + 1.0), 1.5 * np.sin(0.9 * t_s)]
    p = np.c_[np.cos(0.5 * t_s), np.sin(0.5 * t_s), 0.2 * np.sin(1.3 * t_s)]
    return so3.exp(phi), p


def _body_rate(t_s: np.ndarray, h: float = 1e-5) -> np.ndarray:
    Ra, _ = _true_motion(t_s - h)
    Rb, _ = _true_motion(t_s + h)
    return so3.log(np.swapaxes(Ra, -1, -2) @ Rb) / (2 * h)


def _problem(rng):
    t_imu = np.arange(0.0, 30.0, 1 / RATE_IMU)
    b_g = np.array([0.01, -0.02, 0.015])
    imu = ImuSamples((t_imu * 1e9).astype(np.int64), _body_rate(t_imu) + b_g,
                     np.zeros((len(t_imu), 3)))
    t_gt = np.arange(0.5, 29.5, 1 / RATE_GT)
    t_gt = t_gt[(t_gt < 12.0) | (t_gt > 13.5)]          # a 1.5 s dropout
    R_true, p_true = _true_motion(t_gt)
    jitter = rng.normal(0, np.deg2rad(0.2), (len(t_gt), 3))
    glitch = rng.choice(len(t_gt), 20, replace=False)   # 5 deg spikes
    jitter[glitch] += np.deg2rad(5.0) * rng.normal(0, 1, (20, 3)) / np.sqrt(3)
    R_gt = R_true @ so3.exp(jitter)
    p_gt = p_true + rng.normal(0, 1e-3, p_true.shape)
    gt = GroundTruth((t_gt * 1e9).astype(np.int64), p_gt, so3.quat_from_matrix(R_gt))
    return imu, gt, R_true, p_true


def _deg(R_a, R_b):
    return np.degrees(np.linalg.norm(so3.log(np.swapaxes(R_a, -1, -2) @ R_b), axis=1))


def test_the_smoothed_path_removes_the_reference_jitter_and_glitches_not_the_motion():
    imu, gt, R_true, p_true = _problem(np.random.default_rng(0))
    out = smoothed_ground_truth(gt, imu)
    assert np.array_equal(out.t_ns, gt.t_ns)
    before, after = _deg(R_true, gt.R_WB), _deg(R_true, out.R_WB)
    assert np.median(before) > 0.25 and before.max() > 4.0
    # What is left is the jitter averaged over the 1 s window (about 0.2 deg / 7 per axis,
    # more at a stretch's ends); the 5 deg glitches are gone, on both sides of the gap.
    assert np.median(after) < 0.2 * np.median(before) and after.max() < 0.3
    pos_before = np.linalg.norm(gt.p_WB - p_true, axis=1)
    pos_after = np.linalg.norm(out.p_WB - p_true, axis=1)
    assert np.median(pos_after) < 0.5 * np.median(pos_before)


def test_a_reference_without_jitter_comes_back_unchanged():
    imu, gt, R_true, p_true = _problem(np.random.default_rng(1))
    exact = GroundTruth(gt.t_ns, p_true, so3.quat_from_matrix(R_true))
    out = smoothed_ground_truth(exact, imu)
    assert _deg(R_true, out.R_WB).max() < 0.01
    assert np.abs(out.p_WB - p_true).max() < 1e-4


def test_simulate_and_lbdu_run_follow_the_smoothed_path_when_asked(tmp_path):
    """On a simulated sequence whose recorded attitude was given 0.3 deg of jitter, the
    synthetic camera of ``camera_path: smoothed`` is nearer the true camera than the
    recorded path; ``lbdu run --camera-path smoothed`` records its choice."""
    import dataclasses
    import json

    from lbdu_gtsam.choices import CameraPath
    from lbdu_gtsam.cli import main
    from lbdu_gtsam.sim.simulate import simulate
    from lbdu_gtsam.vision.synth import SynthConfig, simulate as simulate_tracks

    seq = simulate(tmp_path / "seq", duration_s=12.0, seed=3)
    rng = np.random.default_rng(4)
    R_jit = seq.gt.R_WB @ so3.exp(rng.normal(0, np.deg2rad(0.3), (len(seq.gt), 3)))
    jittered = dataclasses.replace(seq, gt=dataclasses.replace(
        seq.gt, q_WB_wxyz=so3.quat_from_matrix(R_jit)))
    true_T = simulate_tracks(seq, seed=0).T_WC
    err = {}
    for path in CameraPath:
        T = simulate_tracks(jittered, seed=0, config=SynthConfig(camera_path=path)).T_WC
        err[path] = np.median(_deg(true_T[:, :3, :3], T[:, :3, :3]))
    assert err[CameraPath.GROUND_TRUTH] > 0.3 and err[CameraPath.SMOOTHED] < 0.3 * err[
        CameraPath.GROUND_TRUTH]
    out = tmp_path / "run"
    assert main(["run", "--data", str(tmp_path / "seq"), "--duration", "4", "--camera-path",
                 "smoothed", "--out", str(out)]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["vision"]["camera_path"] == "smoothed"
    assert run["notes"]["camera_path"] == "smoothed"


def test_reference_jitter_reads_the_planted_jitter():
    """``lbdu info``'s jitter: 0.2 deg per axis of white attitude jitter makes the 0.1 s
    increments disagree with the gyro by a Maxwell-distributed angle of scale sqrt(2) 0.2
    deg (median 1.538 x that); 1 mm of position noise leaves sqrt(1 - 4/31) mm rms
    about a cubic fit over 31 samples."""
    from lbdu_gtsam.vision.camera_path import reference_jitter

    imu, gt, R_true, p_true = _problem(np.random.default_rng(2))
    exact = reference_jitter(GroundTruth(gt.t_ns, p_true, so3.quat_from_matrix(R_true)), imu)
    assert exact.attitude_median_deg < 0.01 and max(exact.position_rms_mm) < 0.05
    R_jit = R_true @ so3.exp(np.random.default_rng(3).normal(0, np.deg2rad(0.2), (len(gt), 3)))
    p_jit = p_true + np.random.default_rng(4).normal(0, 1e-3, p_true.shape)
    j = reference_jitter(GroundTruth(gt.t_ns, p_jit, so3.quat_from_matrix(R_jit)), imu)
    assert j.attitude_median_deg == pytest.approx(1.538 * np.sqrt(2) * 0.2, rel=0.1)
    np.testing.assert_allclose(j.position_rms_mm, np.sqrt(1 - 4 / 31), rtol=0.1)
