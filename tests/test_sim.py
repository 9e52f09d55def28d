"""The simulator: exact signals, error model statistics, determinism, ASL output."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from lbdu_gtsam import so3
from lbdu_gtsam.cli import main
from lbdu_gtsam.sim import imu_errors, simulate
from lbdu_gtsam.sim.imu_errors import BiasDynamics
from lbdu_gtsam.sim.presets import PRESETS
from lbdu_gtsam.sim.trajectory import G_W, random_trajectory, sample
from lbdu_gtsam.sim.writer import GT_HEADER, IMU_HEADER
from lbdu_gtsam.types import ImuNoise

DT = 0.005


def _tree_files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


# --- trajectory: analytic signals against finite differences (checks only) ---------------

@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_gyro_matches_finite_difference_of_attitude(preset):
    traj = random_trajectory(PRESETS[preset].room, 20.0, np.random.default_rng(4))
    t = np.linspace(0.01, 19.99, 400)
    h = 1e-4
    m, lo, hi = sample(traj, t), sample(traj, t - h), sample(traj, t + h)
    # Central difference of the body rate: vee(log(R(t-h)^T R(t+h))) / 2h, error O(h^2).
    w_fd = so3.log(np.swapaxes(lo.R_WB, -1, -2) @ hi.R_WB) / (2 * h)
    np.testing.assert_allclose(m.gyro_B, w_fd, atol=1e-6)
    assert np.abs(m.gyro_B).max() > 0.5  # the comparison covers real rotation


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_velocity_and_specific_force_match_finite_differences(preset):
    traj = random_trajectory(PRESETS[preset].room, 20.0, np.random.default_rng(5))
    t = np.linspace(0.01, 19.99, 400)
    h = 1e-3
    m, lo, hi = sample(traj, t), sample(traj, t - h), sample(traj, t + h)
    np.testing.assert_allclose(m.v_WB, (hi.p_WB - lo.p_WB) / (2 * h), atol=1e-5)
    acc_fd = (hi.p_WB - 2 * m.p_WB + lo.p_WB) / h**2
    f_fd = np.einsum("nji,nj->ni", m.R_WB, acc_fd - G_W)
    np.testing.assert_allclose(m.force_B, f_fd, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(m.R_WB), 1.0, atol=1e-12)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_motion_is_euroc_like_and_stays_in_the_room(preset):
    room = PRESETS[preset].room
    m = sample(random_trajectory(room, 60.0, np.random.default_rng(0)), np.arange(0, 60, DT))
    w = np.linalg.norm(m.gyro_B, axis=1)
    a = np.linalg.norm(m.acc_W, axis=1)
    assert 1.0 < w.max() < 3.0
    assert 2.5 < a.max() < 7.0
    assert np.all(m.p_WB >= np.array(room.lo) - 1e-9) and np.all(m.p_WB <= np.array(room.hi) + 1e-9)
    rest = m.t_s < 1.0  # starts standing still, level
    assert np.abs(m.v_WB[rest]).max() < 1e-12 and np.abs(m.gyro_B[rest]).max() < 1e-12
    np.testing.assert_allclose(m.force_B[rest], [[0, 0, 9.81]] * rest.sum(), atol=1e-12)


# --- integration against GTSAM's preintegration -------------------------------------------

def _gtsam_predict_error(t, R, p, v, w, f, k0, k1):
    """GTSAM PIM from the true state at k0 to k1; errors (dp m, dv m/s, dR rad) as vectors.

    Each interval gets the trapezoid of the two samples, with the end sample's
    force rotated into the start frame by the mean rate: GTSAM holds a measurement
    constant over ``dt``, so the plain left sample adds an O(dt) bias of its own.
    """
    import gtsam

    pim = gtsam.PreintegratedImuMeasurements(gtsam.PreintegrationParams.MakeSharedU(9.81),
                                             gtsam.imuBias.ConstantBias())
    for k in range(k0, k1):
        dt = t[k + 1] - t[k]
        w_mid = 0.5 * (w[k] + w[k + 1])
        pim.integrateMeasurement(0.5 * (f[k] + so3.exp(w_mid * dt) @ f[k + 1]), w_mid, dt)
    nav = pim.predict(gtsam.NavState(gtsam.Rot3(R[k0]), gtsam.Point3(*p[k0]), v[k0]),
                      gtsam.imuBias.ConstantBias())
    return (nav.position() - p[k1], nav.velocity() - v[k1],
            so3.log(R[k1].T @ nav.attitude().matrix()))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_error_free_imu_integrates_back_to_ground_truth(preset):
    """Noise, bias and LSB off: GTSAM's prediction over 5 s of motion hits the GT pose.

    GTSAM's tangent-space preintegration steps forward-Euler (first order), so
    at 200 Hz its own error over 5 s of this motion is up to ~1-2 cm, ~1 cm/s,
    ~2 mrad (measured, seeds 0-2); a model error (frame, sign, gravity) gives metres.
    """
    for seed in (0, 1):
        seq = simulate(None, preset, 12.0, seed, noise=False, bias=False, quantize=False)
        t = (seq.imu.t_ns - seq.imu.t_ns[0]) * 1e-9
        dp, dv, dR = _gtsam_predict_error(t, seq.gt.R_WB, seq.gt.p_WB, seq.gt.v_WB,
                                          seq.imu.gyro_radps, seq.imu.accel_mps2, 600, 1600)
        assert np.linalg.norm(dp) < 0.02 and np.linalg.norm(dv) < 0.02
        assert np.linalg.norm(dR) < 3e-3


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_gtsam_integration_error_is_first_order_in_dt(preset):
    """Doubling the rate halves the error: the residual is the integrator's, not the model's.

    Richardson: with ``e(dt) = c dt + O(dt^2)``, ``2 e(dt/2) - e(dt)`` is O(dt^2), far
    below ``e(dt)``; an error in the signals would not shrink with dt.
    """
    traj = random_trajectory(PRESETS[preset].room, 10.0, np.random.default_rng(4))
    errs = {}
    for rate in (200, 400):
        t = np.arange(10 * rate + 1) / rate
        m = sample(traj, t)
        errs[rate] = _gtsam_predict_error(t, m.R_WB, m.p_WB, m.v_WB, m.gyro_B, m.force_B,
                                          int(2.5 * rate), int(9.5 * rate))
    # 7 s of aggressive motion (seed 4): at 200 Hz 7 mm / 24 mm position error.
    assert 1e-3 < np.linalg.norm(errs[200][0]) < 0.03
    for e200, e400 in zip(errs[200], errs[400]):
        assert np.linalg.norm(2 * e400 - e200) < 0.1 * np.linalg.norm(e200)


# --- error model ---------------------------------------------------------------------------

def test_white_noise_std_matches_density():
    """Noisy minus noise-free (same seed, same trajectory): std = density / sqrt(dt), chi^2."""
    clean = simulate(None, "euroc-like", 20.0, 3, noise=False, bias=False, quantize=False)
    noisy = simulate(None, "euroc-like", 20.0, 3, noise=True, bias=False, quantize=False)
    np.testing.assert_array_equal(clean.gt.p_WB, noisy.gt.p_WB)
    nz = noisy.noise
    for meas, ref, density in ((noisy.imu.gyro_radps, clean.imu.gyro_radps, nz.gyro_noise),
                               (noisy.imu.accel_mps2, clean.imu.accel_mps2, nz.accel_noise)):
        e = meas - ref
        n = len(e)
        sigma2 = density**2 / DT
        lo, hi = stats.chi2.ppf([1e-4, 1 - 1e-4], n)
        for axis in range(3):
            assert lo < np.sum(e[:, axis] ** 2) / sigma2 < hi


def test_bias_walk_increments_match_density():
    zero = BiasDynamics(1e12, 1e12, np.zeros((3, 4)), np.zeros((3, 4)), (0, 0), (0, 0))
    walk = ImuNoise(0.0, 0.0, 2e-5, 3e-3)
    b_g, b_a = imu_errors.bias_trajectory(zero, np.zeros((20001, 4)), DT, np.zeros(3),
                                          np.zeros(3), walk, np.random.default_rng(0))
    lo, hi = stats.chi2.ppf([1e-4, 1 - 1e-4], 20000)
    for b, density in ((b_g, walk.gyro_walk), (b_a, walk.accel_walk)):
        s = np.sum(np.diff(b, axis=0) ** 2, axis=0) / (density**2 * DT)
        assert np.all((lo < s) & (s < hi))


def test_bias_law_closed_form_for_constant_motion():
    """Constant input u, no walk: d_k = tau A u (1 - (1 - dt/tau)^k), the Euler recursion."""
    dyn = PRESETS["euroc-like"].bias
    u = np.tile([0.8, 1.5, 0.0, 0.0], (2001, 1))
    b0_g, b0_a = np.array([0.01, -0.02, 0.005]), np.array([0.1, 0.05, -0.08])
    b_g, b_a = imu_errors.bias_trajectory(dyn, u, DT, b0_g, b0_a, None, np.random.default_rng(0))
    k = np.arange(2001)[:, None]
    for b, b0, tau, A in ((b_g, b0_g, dyn.tau_g_s, dyn.A_g), (b_a, b0_a, dyn.tau_a_s, dyn.A_a)):
        expected = b0 + tau * (A @ u[0]) * (1 - (1 - DT / tau) ** k)
        np.testing.assert_allclose(b, expected, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_bias_stays_realistic_and_moves_with_motion(preset):
    for seed in (0, 1):
        seq = simulate(None, preset, 30.0, seed)
        assert np.abs(seq.gt.b_g).max() < 3e-2 and np.abs(seq.gt.b_a).max() < 2e-1
        assert np.abs(seq.gt.b_g[0]).max() > 1e-3 and np.abs(seq.gt.b_a[0]).max() > 1e-2
        # Motion-driven drift well above the gyro walk (1.94e-5 * sqrt(30 s) ~ 1e-4).
        assert np.abs(seq.gt.b_g - seq.gt.b_g[0]).max() > 1e-3


def test_quantization_step_visible():
    seq = simulate(None, "euroc-like", 10.0, 0)
    spec = PRESETS["euroc-like"]
    for x, step in ((seq.imu.gyro_radps, spec.gyro_lsb_radps), (seq.imu.accel_mps2,
                                                                spec.accel_lsb_mps2)):
        steps = x / step
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        assert np.unique(np.round(steps)).size > 50
    raw = simulate(None, "euroc-like", 10.0, 0, quantize=False).imu.gyro_radps / spec.gyro_lsb_radps
    assert np.abs(raw - np.round(raw)).max() > 0.1


# --- determinism and output ----------------------------------------------------------------

def test_same_seed_same_bytes_different_seed_differs(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        simulate(tmp_path / name, "euroc-like", 10.0, seed, [("gyro_scale", 0.01)])
    files = _tree_files(tmp_path / "a")
    assert files == _tree_files(tmp_path / "b") == _tree_files(tmp_path / "c")
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "b", files,
                                               shallow=False)
    assert not mismatch and not errors
    imu = Path("mav0/imu0/data.csv")
    assert (tmp_path / "a" / imu).read_bytes() != (tmp_path / "c" / imu).read_bytes()


def test_asl_output_round_trips_through_load_sequence(tmp_path):
    from lbdu_gtsam.io.asl import load_sequence

    for preset in sorted(PRESETS):
        mem = simulate(tmp_path / preset, preset, 10.0, 2)
        seq = load_sequence(tmp_path / preset)
        np.testing.assert_array_equal(seq.imu.t_ns, mem.imu.t_ns)
        np.testing.assert_array_equal(seq.imu.gyro_radps, mem.imu.gyro_radps)
        np.testing.assert_array_equal(seq.imu.accel_mps2, mem.imu.accel_mps2)
        for field in ("t_ns", "p_WB", "v_WB", "b_g", "b_a"):
            np.testing.assert_array_equal(getattr(seq.gt, field), getattr(mem.gt, field))
        np.testing.assert_allclose(seq.gt.q_WB_wxyz, mem.gt.q_WB_wxyz, atol=1e-15)
        np.testing.assert_array_equal(seq.cam_t_ns, mem.imu.t_ns[::10])
        assert seq.noise == PRESETS[preset].noise
        cam, ref = seq.calib, PRESETS[preset].camera
        assert cam.distortion_model == ref.distortion_model and cam.resolution == ref.resolution
        for field in ("intrinsics", "distortion", "T_BC"):
            np.testing.assert_array_equal(getattr(cam, field), getattr(ref, field))


def test_headers_and_camera_match_the_real_datasets(tmp_path, euroc_root, tumvi_root):
    from lbdu_gtsam.io import calib

    real = euroc_root / "V1_02_medium" / "mav0"
    simulate(tmp_path / "e", "euroc-like", 2.0, 0)
    simulate(tmp_path / "t", "tumvi-like", 2.0, 0)
    for rel, header in (("imu0/data.csv", IMU_HEADER),
                        ("state_groundtruth_estimate0/data.csv", GT_HEADER)):
        assert (real / rel).read_text().splitlines()[0] == header
        assert (tmp_path / "e" / "mav0" / rel).read_text().splitlines()[0] == header
    pairs = ((calib.read_asl_camera_yaml(euroc_root / "V1_01_easy/mav0/cam0/sensor.yaml"),
              calib.read_asl_camera_yaml(tmp_path / "e/mav0/cam0/sensor.yaml")),
             (calib.read_kalibr_camchain(tumvi_root / "kalibr_imucam_chain.yaml"),
              calib.read_asl_camera_yaml(tmp_path / "t/mav0/cam0/sensor.yaml")))
    for ref, sim in pairs:
        assert sim.distortion_model == ref.distortion_model and sim.resolution == ref.resolution
        for field in ("intrinsics", "distortion", "T_BC"):
            np.testing.assert_allclose(getattr(sim, field), getattr(ref, field), atol=1e-12)


def test_effects_are_declared_only_on_request(tmp_path):
    effects = [("gyro_scale", 0.01), ("imu_lever_arm", [0.05, 0.0, 0.02])]
    simulate(tmp_path / "hidden", "euroc-like", 5.0, 0, effects)
    simulate(tmp_path / "told", "euroc-like", 5.0, 0, effects, declare_effects=True)
    for f in _tree_files(tmp_path / "hidden"):
        text = (tmp_path / "hidden" / f).read_text().lower()
        assert "effect" not in text and "gyro_scale" not in text and "lever" not in text, f
    import yaml

    doc = yaml.safe_load((tmp_path / "told" / "effects.yaml").read_text())
    assert doc["effects"] == [
        {"name": "gyro_scale", "value": [0.01], "units": "fraction (0.01 = +1%)"},
        {"name": "imu_lever_arm", "value": [0.05, 0.0, 0.02], "units": "m"}]
    assert _tree_files(tmp_path / "told") == sorted(
        _tree_files(tmp_path / "hidden") + [Path("effects.yaml")])


def test_effect_changes_only_what_it_should():
    base = simulate(None, "euroc-like", 5.0, 1)
    scaled = simulate(None, "euroc-like", 5.0, 1, [("accel_scale", 0.02)], noise=False,
                      quantize=False)
    plain = simulate(None, "euroc-like", 5.0, 1, noise=False, quantize=False)
    np.testing.assert_array_equal(scaled.gt.p_WB, base.gt.p_WB)
    np.testing.assert_array_equal(scaled.imu.gyro_radps, plain.imu.gyro_radps)
    # Effects act on the true signal, before the bias is added.
    np.testing.assert_allclose(scaled.imu.accel_mps2 - scaled.gt.b_a,
                               1.02 * (plain.imu.accel_mps2 - plain.gt.b_a), atol=1e-12)


def test_cli_writes_folder_and_rejects_bad_effects(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--out", str(out), "--duration", "3", "--seed", "4",
                 "--effect", "gyro_scale=0.01"]) == 0
    printed = capsys.readouterr().out
    assert "601 samples" in printed
    assert "1 applied, not declared" in printed and "gyro_scale" not in printed
    assert (out / "mav0" / "imu0" / "data.csv").is_file()
    for bad, words in (("gyro_scale=abc", ["gyro_scale", "one number"]),
                       ("imu_lever_arm=0.1", ["imu_lever_arm", "3 comma-separated"]),
                       ("warp_drive=1", ["unknown effect", "gyro_scale"]),
                       ("gyro_scale", ["NAME=VALUE"])):
        assert main(["simulate", "--out", str(tmp_path / "x"), "--duration", "3",
                     "--effect", bad]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and all(w in err for w in words), err
    assert main(["simulate", "--out", str(out), "--duration", "3"]) == 2  # not empty
    assert "not an empty folder" in capsys.readouterr().err
