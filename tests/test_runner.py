"""``lbdu run`` / ``lbdu_gtsam.runner``: one problem, any estimator, outputs on disk."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.tum import read_tum
from lbdu_gtsam.runner import ESTIMATORS, RunConfig, build_problem, load_estimator
from lbdu_gtsam.sim.simulate import simulate


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=12.0, seed=3)
    return out


def test_registry_entries_resolve_to_functions():
    for name, target in ESTIMATORS.items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), name
    with pytest.raises(DataError, match="unknown estimator"):
        load_estimator("nope")


def test_lbdu_run_writes_trajectory_metrics_covariance_and_timing(sim_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--estimator", "msckf", "--data", str(sim_dir), "--vision", "simulate",
                 "--seed", "1", "--duration", "6", "--out", str(out)]) == 0
    assert "APE" in capsys.readouterr().out
    traj = read_tum(out / "trajectory.tum")
    cov = np.load(out / "cov_diag.npy")
    assert cov.shape == (len(traj), 15) and np.all(cov > 0)
    span = (traj.t_ns[-1] - traj.t_ns[0]) * 1e-9
    assert 5.9 <= span <= 6.0
    metrics = json.loads((out / "metrics.json").read_text())
    # Simulated data, GT start: cm-level position; the yaw drifts while the simulated
    # platform stands still (vertical gyro bias unobservable at rest, b0 = 0 by rule).
    assert metrics["ape_m"] < 0.1 and metrics["aoe_deg"] < 3.0
    timing = json.loads((out / "timing.json").read_text())
    assert timing["realtime_factor"] > 0 and timing["propagation"] > 0
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["estimator"] == "msckf" and run["notes"]["init"] == "gt"


def test_klt_tracks_the_distorted_images_and_the_outage_still_applies(sim_dir, monkeypatch):
    """``--vision klt --distortion``: the ramp goes to the tracker (it shifts the
    images), not onto the tracks afterwards; the outage is applied to the tracks."""
    import dataclasses

    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.vision import klt, protocols
    from lbdu_gtsam.vision.synth import simulate_tracks

    seq = load_sequence(sim_dir)
    seq = dataclasses.replace(seq, image_paths=[sim_dir / f"{i}.png"
                                                for i in range(len(seq.cam_t_ns))])
    seen = {}

    def fake_klt(paths, t_ns, calib, config=None, distortion=None, t0_ns=None):
        seen.update(distortion=distortion, t0_ns=t0_ns)
        return simulate_tracks(seq, seed=0)

    def no_track_shift(*args, **kwargs):
        raise AssertionError("KLT tracks must not be shifted again")

    monkeypatch.setattr(klt, "track_klt", fake_klt)
    monkeypatch.setattr(protocols, "apply_distortion", no_track_shift)
    pb, _ = build_problem(RunConfig(data=sim_dir, vision="klt", distortion="paper",
                                    outage="4:2"), seq)
    assert seen == {"distortion": protocols.PAPER_RAMP, "t0_ns": seq.t0_ns}
    t = (pb.tracks.frame_t_ns[pb.tracks.obs_frame] - seq.t0_ns) * 1e-9
    assert pb.tracks.num_obs > 0 and not np.any((t >= 4.0) & (t < 6.0))


def test_static_init_is_gravity_aligned(sim_dir):
    from lbdu_gtsam.types import GRAVITY_MPS2
    pb, _ = build_problem(RunConfig(data=sim_dir, vision="none", init="static"))
    rest = slice(0, 200)
    f_W = pb.x0.R_WB @ pb.seq.imu.accel_mps2[rest].mean(0)
    np.testing.assert_allclose(f_W / np.linalg.norm(f_W), [0, 0, 1], atol=1e-12)
    assert abs(np.linalg.norm(f_W) - GRAVITY_MPS2) < 0.5
    np.testing.assert_array_equal(pb.x0.v_WB, 0.0)


def test_bad_options_are_data_errors(sim_dir, tmp_path, capsys):
    assert main(["run", "--data", str(sim_dir), "--vision", "bogus", "--out",
                 str(tmp_path / "x")]) == 2
    assert "expected simulate" in capsys.readouterr().err
    assert main(["run", "--data", str(sim_dir), "--bias", "learned", "--out",
                 str(tmp_path / "y")]) == 2
    assert "model directory" in capsys.readouterr().err


def test_real_v1_01_eqvio_tracks(euroc_root, tmp_path):
    """The 30 s of real front-end tracks on V1_01 (outliers included)."""
    from lbdu_gtsam.runner import run
    seq = euroc_root / "V1_01_easy"
    cfg = RunConfig(data=seq, vision=f"tracks:{seq / 'feature_tracks_eqvio_30s.csv'}")
    result, metrics = run(cfg, tmp_path)
    assert 29.9 < (result.t_ns[-1] - result.t_ns[0]) * 1e-9 < 30.1
    assert result.diagnostics["features_gated"] > 0       # the known association errors
    assert metrics["ape_m"] < 0.2 and metrics["aoe_deg"] < 3.0


def _diverging(problem):
    """The MSCKF, then a blow-up halfway: what a bad learned model can do."""
    from lbdu_gtsam.msckf.filter import run_msckf

    result = run_msckf(problem)
    result.p_WB[len(result.p_WB) // 2:] = np.nan
    return result


def test_a_diverged_run_still_writes_its_outputs(sim_dir, tmp_path, monkeypatch):
    from lbdu_gtsam import runner

    monkeypatch.setitem(runner.ESTIMATORS, "diverging", f"{__name__}:_diverging")
    out = tmp_path / "run"
    _, metrics = runner.run(RunConfig(data=sim_dir, estimator="diverging", duration_s=4.0), out)
    assert metrics["diverged"] == "non_finite" and "non-finite pose" in metrics["note"]
    assert json.loads((out / "metrics.json").read_text()) == metrics
    assert (out / "timing.json").is_file() and (out / "run.json").is_file()


def test_metrics_hold_the_mean_diagonal_nees(sim_dir, tmp_path):
    """``nees_pos``/``nees_rot`` in metrics.json, recomputed from the written trajectory and
    covariances against the sequence's ground truth (unaligned: the run starts from it)."""
    from lbdu_gtsam import so3
    from lbdu_gtsam.io.asl import load_sequence

    out = tmp_path / "run"
    assert main(["run", "--estimator", "msckf", "--data", str(sim_dir), "--seed", "1",
                 "--duration", "5", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    est, cov = read_tum(out / "trajectory.tum"), np.load(out / "cov_diag.npy")
    gt = load_sequence(sim_dir).gt.interpolate(est.t_ns)
    dp = gt.p_WB - est.p_WB
    dth = so3.log(np.swapaxes(est.R_WB, 1, 2) @ gt.R_WB)
    assert metrics["nees_pos"] == pytest.approx(np.mean(np.sum(dp ** 2 / cov[:, 6:9], 1)), rel=1e-6)
    assert metrics["nees_rot"] == pytest.approx(np.mean(np.sum(dth ** 2 / cov[:, 0:3], 1)), rel=1e-6)
