"""Semi-synthetic tracks: geometry checked with GTSAM's own cameras, tracker rules, noise."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import gtsam
import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.sim.presets import EUROC_CAM0, TUMVI_CAM0
from lbdu_gtsam.types import EUROC_NOISE, CameraCalib, GroundTruth, ImuSamples, Sequence
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.synth import SynthConfig, simulate, simulate_tracks

T0 = 1_403_715_273_262_142_976
EUROC = EUROC_CAM0
# TUM-VI's equidistant intrinsics, mounted as EuRoC's camera (the circle scenes face its way).
TUMVI = dataclasses.replace(TUMVI_CAM0, T_BC=EUROC_CAM0.T_BC)
EXACT = SynthConfig(pixel_sigma_px=0.0, outlier_fraction=0.0)


def circle_sequence(calib: CameraCalib, duration_s: float = 12.0,
                    gap_s: tuple[float, float] | None = None) -> Sequence:
    """Body on a 1.5 m circle at 1.2 m height, camera looking outwards and wobbling;
    ground truth at 200 Hz (optionally with a gap), camera stamps at 20 Hz."""
    t = np.arange(0.0, duration_s, 0.005)
    t_ns = T0 + np.round(t * 1e9).astype(np.int64)
    a = 0.5 * t
    p = np.column_stack([1.5 * np.cos(a), 1.5 * np.sin(a), 1.2 + 0.1 * np.sin(2 * t)])
    # Camera axes in the world: z outwards (radial), y down, x = y cross z.
    z = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
    y = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    R_WC = np.stack([np.cross(y, z), y, z], axis=2)
    R_WC = R_WC @ so3.exp(0.1 * np.column_stack([np.sin(1.3 * t), np.sin(0.7 * t), np.cos(t)]))
    R_WB = R_WC @ calib.T_BC[:3, :3].T
    keep = np.ones(len(t), bool) if gap_s is None else ~((t > gap_s[0]) & (t < gap_s[1]))
    gt = GroundTruth(t_ns[keep], p[keep], so3.quat_from_matrix(R_WB[keep]))
    imu = ImuSamples(t_ns, np.zeros((len(t), 3)), np.zeros((len(t), 3)))
    cam_t = t_ns[::10]
    return Sequence("circle", Path("circle"), imu, EUROC_NOISE, gt, cam_t, None, calib, "sim")


def _gtsam_pixels(res, calib: CameraCalib) -> np.ndarray:
    fx, fy, cx, cy = calib.intrinsics
    if calib.distortion_model == "radtan":
        K = gtsam.Cal3DS2(fx, fy, 0.0, cx, cy, *calib.distortion)
        make = gtsam.PinholeCameraCal3DS2
    else:
        K = gtsam.Cal3Fisheye(fx, fy, 0.0, cx, cy, *calib.distortion)
        make = gtsam.PinholeCameraCal3Fisheye
    tr = res.tracks
    cams = [make(gtsam.Pose3(T), K) for T in res.T_WC]
    return np.array([cams[f].project(res.points_W[lm])
                     for f, lm in zip(tr.obs_frame, res.obs_landmark)])


@pytest.mark.parametrize("calib", [EUROC, TUMVI], ids=["radtan", "equidistant"])
def test_noise_free_pixels_match_gtsam_projection(calib):
    seq = circle_sequence(calib, duration_s=6.0)
    res = simulate(seq, seed=0, config=EXACT)
    tr = res.tracks
    assert tr.num_obs > 1000
    assert np.abs(tr.uv_px - _gtsam_pixels(res, calib)).max() < 1e-6

    # T_WC = T_WB T_BC, composed by GTSAM from the ground-truth pose.
    k = 17
    q = seq.gt.interpolate(tr.frame_t_ns[k:k + 1]).q_WB_wxyz[0]
    p = seq.gt.interpolate(tr.frame_t_ns[k:k + 1]).p_WB[0]
    T_WB = gtsam.Pose3(gtsam.Rot3.Quaternion(*q), p)
    assert np.allclose(T_WB.compose(gtsam.Pose3(calib.T_BC)).matrix(), res.T_WC[k], atol=1e-12)

    # xy_norm is the exact ray of the landmark.
    X_C = np.einsum("nji,nj->ni", res.T_WC[tr.obs_frame, :3, :3],
                    res.points_W[res.obs_landmark] - res.T_WC[tr.obs_frame, :3, 3])
    assert np.abs(tr.xy_norm - X_C[:, :2] / X_C[:, 2:]).max() < 1e-9
    if calib.distortion_model == "equidistant":
        uv_cv, _ = cv2.fisheye.projectPoints(X_C[:, None, :], np.zeros(3), np.zeros(3), calib.K,
                                             calib.distortion)
        assert np.abs(uv_cv.reshape(-1, 2) - tr.uv_px).max() < 1e-6


def test_tracker_rules_and_map():
    cfg = dataclasses.replace(EXACT, max_features=80)
    seq = circle_sequence(EUROC)
    res = simulate(seq, seed=1, config=cfg)
    tr = res.tracks
    tr.check("simulated")
    per_frame = np.diff(tr.frame_slices())
    assert per_frame.max() <= 80 and np.median(per_frame) == 80
    X_C = np.einsum("nji,nj->ni", res.T_WC[tr.obs_frame, :3, :3],
                    res.points_W[res.obs_landmark] - res.T_WC[tr.obs_frame, :3, 3])
    assert (X_C[:, 2] > cfg.min_depth_m).all() and (X_C[:, 2] < cfg.max_depth_m).all()
    assert camera.in_image(EUROC, tr.uv_px, cfg.border_px).all()
    # A track follows one landmark over consecutive frames (no outliers configured).
    order = np.lexsort((tr.obs_frame, tr.obs_track))
    same = np.diff(tr.obs_track[order]) == 0
    assert np.all(np.diff(res.obs_landmark[order])[same] == 0)
    assert np.all(np.diff(tr.obs_frame[order])[same] == 1)
    # The map: box walls beyond the trajectory by the margins (2.5 m, 1.5 m in z; the
    # camera is a few cm off the body, points up to 0.3 m inside their wall).
    p, margin = seq.gt.p_WB, np.array([2.5, 2.5, 1.5])
    lo, hi = res.points_W.min(axis=0), res.points_W.max(axis=0)
    assert np.all(np.abs(lo - (p.min(axis=0) - margin)) < 0.15)
    assert np.all(np.abs(hi - (p.max(axis=0) + margin)) < 0.15)
    # Detection spreads features: every cell of a 4x3 grid is used in most frames.
    w, h = EUROC.resolution
    cells = (tr.uv_px[:, 0] * 4 // w) + 4 * (tr.uv_px[:, 1] * 3 // h)
    used = [len(np.unique(cells[tr.obs_frame == f])) for f in range(tr.num_frames)]
    assert np.median(used) >= 10


def test_random_track_life_and_determinism():
    seq = circle_sequence(EUROC)
    short = simulate_tracks(seq, seed=2, config=dataclasses.replace(EXACT, mean_track_life_s=0.25))
    long_ = simulate_tracks(seq, seed=2, config=dataclasses.replace(EXACT, mean_track_life_s=100))
    mean_short = short.summary()["mean_track_length"]
    # Exponential life of 0.25 s = 5 frames (ceil adds about half a frame), visibility shortens it.
    assert 3.0 < mean_short < 6.5
    assert long_.summary()["mean_track_length"] > 3 * mean_short
    again = simulate_tracks(seq, seed=2, config=dataclasses.replace(EXACT, mean_track_life_s=0.25))
    assert np.array_equal(again.uv_px, short.uv_px) and np.array_equal(again.obs_track,
                                                                       short.obs_track)
    other = simulate_tracks(seq, seed=3, config=dataclasses.replace(EXACT, mean_track_life_s=0.25))
    assert not np.array_equal(other.obs_track[:500], short.obs_track[:500]) or \
        not np.allclose(other.uv_px[:500], short.uv_px[:500])


def test_pixel_noise_and_persistent_outliers():
    seq = circle_sequence(EUROC)
    cfg = SynthConfig(pixel_sigma_px=1.0, outlier_fraction=0.2)
    res = simulate(seq, seed=4, config=cfg)
    tr = res.tracks
    err = np.linalg.norm(tr.uv_px - _gtsam_pixels(res, EUROC), axis=1)
    inl = ~tr.obs_outlier
    # 2-D Gaussian, sigma 1 px: the radial error has RMS sqrt(2) and almost never exceeds 5.
    assert np.sqrt(np.mean(err[inl] ** 2)) == pytest.approx(np.sqrt(2.0), rel=0.03)
    assert np.mean(err[inl] > 5.0) < 1e-4
    # xy_norm is the undistortion of the noisy pixel.
    assert np.abs(camera.distort(EUROC, tr.xy_norm) - tr.uv_px).max() < 1e-6

    flagged = np.unique(tr.obs_track[tr.obs_outlier])
    frac = len(flagged) / len(np.unique(tr.obs_track))
    assert 0.12 < frac < 0.25  # 20% of new tracks; jumps that never happen are not flagged
    # An outlier is wrong for good: once flagged, a track stays flagged, and it sits off the
    # pixel its true landmark would have (offset >= 5 px, or a different landmark).
    off = err[tr.obs_outlier]
    assert np.median(off) > 5.0
    order = np.lexsort((tr.obs_frame, tr.obs_track))
    t_sorted, f_sorted = tr.obs_track[order], tr.obs_outlier[order]
    same = np.diff(t_sorted) == 0
    assert not np.any(f_sorted[:-1][same] & ~f_sorted[1:][same])


def test_ground_truth_gap_skips_frames_and_cuts_tracks():
    seq = circle_sequence(EUROC, gap_s=(4.0, 6.0))
    tr = simulate_tracks(seq, seed=0, config=EXACT)
    t = (tr.frame_t_ns - T0) * 1e-9
    assert not np.any((t > 4.0) & (t < 6.0))
    assert np.isin(tr.frame_t_ns, seq.cam_t_ns).all()
    before = np.unique(tr.obs_track[t[tr.obs_frame] < 4.0])
    after = np.unique(tr.obs_track[t[tr.obs_frame] > 6.0])
    assert len(before) and len(after) and not np.intersect1d(before, after).size


def test_time_jitter_moves_pixels_off_the_stamp():
    seq = circle_sequence(EUROC, duration_s=5.0)
    exact = simulate(seq, seed=5, config=EXACT)
    jit = simulate(seq, seed=5, config=dataclasses.replace(EXACT, time_jitter_s=0.005))
    assert np.array_equal(exact.obs_landmark, jit.obs_landmark)
    d = np.linalg.norm(jit.tracks.uv_px - exact.tracks.uv_px, axis=1)
    assert 0.05 < np.median(d) < 20.0


def test_real_sequence_geometry(euroc_root):
    from lbdu_gtsam.io.asl import load_sequence

    seq = load_sequence(euroc_root / "V1_01_easy")
    seq.cam_t_ns = seq.cam_t_ns[:300]  # 15 s keeps the test short
    res = simulate(seq, seed=0, config=EXACT)
    tr = res.tracks
    assert np.array_equal(tr.frame_t_ns, seq.cam_t_ns[seq.gt.covered(seq.cam_t_ns)])
    assert np.median(np.diff(tr.frame_slices())) == 150
    assert np.abs(tr.uv_px - _gtsam_pixels(res, seq.calib)).max() < 1e-6


def test_bad_config_and_missing_inputs():
    from lbdu_gtsam.errors import DataError

    with pytest.raises(DataError, match="field 'outlier_fraction'"):
        SynthConfig(outlier_fraction=1.5)
    seq = circle_sequence(EUROC, duration_s=2.0)
    seq.gt = None
    with pytest.raises(DataError, match="field 'gt'"):
        simulate_tracks(seq, seed=0)
