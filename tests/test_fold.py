"""Folding the diagnosis's effects into a model (``lbdu diagnose --write-model``).

Each catalogue effect, planted with ``lbdu_gtsam.effects`` (the injection side) and
folded as a model's fixed calibration, is undone on the samples by the model's
measurement path; model directories without a calibration load and bind as before;
M2 is never written over an existing folder; and one planted-effect loop runs
through the CLI on simulated data.
"""

import json

import numpy as np
import pytest
import torch

from lbdu_gtsam.cli import main
from lbdu_gtsam.diagnose.candidates import CANDIDATES
from lbdu_gtsam.effects import EFFECTS
from lbdu_gtsam.fixed_calibration import FixedCalibration, FoldedEffect
from lbdu_gtsam.imu_model import bind, calibrated_imu, ode_measurements
from lbdu_gtsam.model_dir import load_model, save_model
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.training.openloop import gravity_of, open_loop
from lbdu_gtsam.types import EUROC_NOISE, GRAVITY_MPS2

# Per-axis values distinct, and several times what the loop must resolve.
PLANTED = {
    "gyro_scale": [0.01, -0.02, 0.015], "accel_scale": [0.02, 0.01, -0.01],
    "gyro_misalignment": [5e-3, -3e-3, 4e-3], "accel_misalignment": [4e-3, 6e-3, -5e-3],
    "gyro_g_sensitivity": [1e-3, -2e-3, 5e-4], "accel_nonlinearity": [3e-3, -1e-2, 2e-3],
    "imu_time_offset": [0.005], "gyro_bias_drift": [4e-5, -2e-5, 1e-5],
    "accel_bias_drift": [3e-3, -1e-3, 2e-3], "imu_lever_arm": [0.05, -0.02, 0.03],
    "gravity_magnitude": [0.3],
}


@pytest.fixture(scope="module")
def seq():
    return simulate(None, "euroc-like", duration_s=8.0, seed=2)


def folded(*effects: tuple[str, list[float]]) -> FixedCalibration:
    return FixedCalibration(tuple(FoldedEffect(n, tuple(v), tuple(0.1 * abs(x) for x in v),
                                               ("sim",), "test") for n, v in effects))


def model_with(calib: FixedCalibration) -> ImuModel:
    m = ImuModel(ModelConfig(dataset="euroc"))
    m.calibration = calib
    return m


def test_catalogue_and_injection_side_name_the_same_eleven_effects():
    assert set(PLANTED) == set(CANDIDATES) == set(EFFECTS) and len(PLANTED) == 11


@pytest.mark.parametrize("name", [n for n in PLANTED if n != "gravity_magnitude"])
def test_folded_effect_undoes_the_planted_one_on_the_samples(seq, name):
    clean = seq.imu
    dirty = EFFECTS[name]().apply(clean, np.array(PLANTED[name]))
    out = calibrated_imu(model_with(folded((name, PLANTED[name]))), dirty)
    u0, u1, u2 = (np.c_[x.gyro_radps, x.accel_mps2] for x in (clean, dirty, out))
    planted = np.abs(u1 - u0).max()
    assert planted > 1e-5  # the plant changed the samples
    if name == "imu_time_offset":
        # Cubic-spline resampling there and back: interpolation error of the motion
        # (the ends extrapolate, so they are left out).
        k = slice(10, -10)
        assert np.abs(u2[k] - u0[k]).max() < 2e-3 * planted
    else:
        np.testing.assert_allclose(u2, u0, rtol=0, atol=1e-12 * max(1.0, np.abs(u0).max()))
    np.testing.assert_array_equal(out.t_ns, clean.t_ns)


def test_folded_gravity_is_the_models_gravity_and_undoes_a_wrong_gravity():
    """At rest, level: the planted gravity error reads as dg on the accel z axis;
    integrated with 9.81 it drifts 1/2 dg t^2, with the folded gravity not at all
    (the samples themselves are left alone)."""
    from pathlib import Path

    from lbdu_gtsam.types import GroundTruth, ImuSamples, Sequence

    dg = PLANTED["gravity_magnitude"][0]
    t = 10**18 + np.arange(801, dtype=np.int64) * 5_000_000
    n = len(t)
    gt = GroundTruth(t, np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), v_WB=np.zeros((n, 3)))
    clean = ImuSamples(t, np.zeros((n, 3)), np.tile([0.0, 0.0, GRAVITY_MPS2], (n, 1)))
    dirty_imu = EFFECTS["gravity_magnitude"]().apply(clean, dg, np.tile(np.eye(3), (n, 1, 1)))
    dirty = Sequence("rest", Path("<memory>"), dirty_imu, EUROC_NOISE, gt=gt)
    model = model_with(folded(("gravity_magnitude", [dg])))
    assert calibrated_imu(model, dirty_imu) is dirty_imu
    assert gravity_of("learned", model) == pytest.approx(GRAVITY_MPS2 + dg)
    assert gravity_of("raw", model) == GRAVITY_MPS2   # the raw mode uses no model
    w, a = dirty_imu.gyro_radps, dirty_imu.accel_mps2
    wrong = open_loop(dirty, w, a, full=True)
    fixed = open_loop(dirty, w, a, full=True, gravity_mps2=gravity_of("learned", model))
    np.testing.assert_allclose(wrong["pos_err_m"], 0.5 * dg * wrong["t_s"] ** 2, rtol=1e-9)
    assert fixed["pos_max_m"] < 1e-9
    bound = bind(dirty_imu, model, bias="learned", noise="fixed", noise_params=EUROC_NOISE)
    assert bound.gravity_mps2 == pytest.approx(GRAVITY_MPS2 + dg)


def test_model_directory_without_a_calibration_loads_and_binds_as_before(seq, tmp_path):
    model = ImuModel(ModelConfig(dataset="euroc", ode_input="linear"))
    with torch.no_grad():
        model.linear.A_g.copy_(torch.eye(3) * 1.01)
    d = save_model(model, tmp_path / "m", {"stages": ["gyro"]})
    # The format of a model without folded effects is the one from before them.
    assert set(json.loads((d / "config.json").read_text())["meta"]) == {"stages"}
    loaded = load_model(d)
    assert loaded.calibration == FixedCalibration()
    b = bind(seq.imu, d, bias="learned", noise="learned", noise_params=EUROC_NOISE)
    want = ode_measurements(loaded, seq.imu)   # the path before the calibration existed
    np.testing.assert_array_equal(b.imu.gyro_radps, want.gyro_radps)
    np.testing.assert_array_equal(b.imu.accel_mps2, want.accel_mps2)
    assert b.gravity_mps2 == GRAVITY_MPS2


def test_calibration_round_trips_and_applies_before_the_linear_stage(seq, tmp_path):
    calib = folded(("gyro_scale", PLANTED["gyro_scale"]), ("imu_time_offset", [0.004]))
    model = model_with(calib)
    model.cfg.ode_input = "linear"
    with torch.no_grad():
        model.linear.A_g.copy_(torch.diag(torch.tensor([1.02, 0.98, 1.0], dtype=torch.float64)))
    d = save_model(model, tmp_path / "m2")
    loaded = load_model(d)
    assert loaded.calibration == calib
    b = bind(seq.imu, d, bias="learned", noise="fixed", noise_params=EUROC_NOISE)
    # Independent path: undo the effects by hand (inverse scale, then resample), then Linear.
    s = np.asarray(PLANTED["gyro_scale"])
    by_hand = EFFECTS["imu_time_offset"]().apply(
        EFFECTS["gyro_scale"]().apply(seq.imu, 1.0 / (1.0 + s) - 1.0), -0.004)
    np.testing.assert_allclose(b.imu.gyro_radps, by_hand.gyro_radps * [1.02, 0.98, 1.0],
                               rtol=1e-12, atol=1e-12)


def test_malformed_calibration_is_a_data_error_naming_the_field(tmp_path):
    from lbdu_gtsam.errors import DataError

    d = save_model(model_with(folded(("gyro_scale", [0.01, 0.0, 0.0]))), tmp_path / "m")
    doc = json.loads((d / "config.json").read_text())
    doc["meta"]["calibration"]["effects"][0]["value"] = [0.01, 0.0]
    (d / "config.json").write_text(json.dumps(doc))
    with pytest.raises(DataError, match="expected 3 finite numbers") as e:
        load_model(d)
    assert e.value.field == "meta.calibration.effects[0].value"


@pytest.fixture(scope="module")
def planted_run(tmp_path_factory):
    """A 40 s simulation with an undeclared 1 % gyro scale, the same one without it,
    and an untrained model M."""
    root = tmp_path_factory.mktemp("loop")
    for name, extra in (("planted", ["--effect", "gyro_scale=0.01"]), ("clean", [])):
        assert main(["simulate", "--out", str(root / name), "--duration", "40", "--seed", "3",
                     *extra]) == 0
    save_model(ImuModel(ModelConfig(dataset="euroc")), root / "m")
    return root


def test_write_model_refuses_an_existing_folder_before_any_work(planted_run, tmp_path, capsys):
    root = planted_run
    (tmp_path / "m2").mkdir()
    (tmp_path / "m2" / "keep.txt").write_text("earlier")
    args = ["diagnose", "--data", str(root / "planted"), "--model", str(root / "m"),
            "--out", str(tmp_path / "d")]
    assert main(args + ["--write-model", str(tmp_path / "m2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not empty" in err and "--overwrite" in err
    assert (tmp_path / "m2" / "keep.txt").read_text() == "earlier"
    assert not (tmp_path / "d").exists()   # refused before the diagnosis ran
    assert main(args + ["--write-model", str(root / "m")]) == 2
    assert "would replace the input model" in capsys.readouterr().err
    assert main(args + ["--mode", "raw", "--write-model", str(tmp_path / "x")]) == 2
    assert "needs --model M" in capsys.readouterr().err


def test_planted_gyro_scale_loop_through_write_model(planted_run, tmp_path):
    """Plant, diagnose, write M2, load M2: the effect is in M2's metadata, and under M2
    the open-loop error on the planted data is back near M's on the unplanted data."""
    from lbdu_gtsam.diagnose import loop, pipeline
    from lbdu_gtsam.diagnose.bindings import ModelBinding
    from lbdu_gtsam.io.asl import load_sequence

    root, m2 = planted_run, tmp_path / "m2"
    assert main(["diagnose", "--data", str(root / "planted"), "--model", str(root / "m"),
                 "--write-model", str(m2), "--out", str(tmp_path / "d")]) == 0
    meta = json.loads((m2 / "config.json").read_text())["meta"]
    eff = meta["calibration"]["effects"]
    assert eff[0]["name"] == "gyro_scale"
    est, se = np.array(eff[0]["value"]), np.array(eff[0]["stderr"])
    assert np.all(np.abs(est / 0.01 - 1.0) < 0.2) and np.all(se > 0) and np.all(se < 2e-3)
    assert eff[0]["fitted_on"]["sequences"] == ["planted"]
    assert "first half" in eff[0]["fitted_on"]["split"]
    assert meta["folded"]["from_model"] == str(root / "m")
    assert load_model(m2).calibration.effects[0].value == tuple(est)
    # The binding calibrates each sequence once: callers that calibrate again get the
    # same corrected samples (which its model cache knows), not a recomputation.
    planted = load_sequence(root / "planted")
    b2 = ModelBinding(m2, "learned", [planted])
    once = b2.calibrate(planted)
    assert b2.calibrate(planted).imu is once.imu
    assert not np.array_equal(once.imu.gyro_radps, planted.imu.gyro_radps)
    doc = json.loads((tmp_path / "d" / "diagnosis.json").read_text())["loop"]
    assert "gyro_scale" in doc["before"]["accepted"]
    assert "gyro_scale" not in doc["after"]["accepted"]
    assert doc["after"]["residuals"]["R"]["chi2_per_dof"] < 0.5 * doc["before"]["residuals"]["R"]["chi2_per_dof"]
    assert "## The loop: M against M2" in (tmp_path / "d" / "report.md").read_text()
    # The unplanted reference: M on the clean simulation, the same second half.
    clean = load_sequence(root / "clean")
    ref = loop._side([clean], None, ModelBinding(root / "m", "learned", [clean]),
                     pipeline.Options(candidates=()))
    for h, (b, a, r) in enumerate(zip(doc["before"]["open_loop"], doc["after"]["open_loop"],
                                      ref["open_loop"])):
        if b["horizon_s"] == "whole":
            continue
        assert b["aoe_deg"] > 1.5 * r["aoe_deg"]            # the plant shows
        assert abs(a["aoe_deg"] / r["aoe_deg"] - 1.0) < 0.15  # and M2 removes it


def test_training_from_a_folded_model_continues_on_the_corrected_samples(euroc_root, tmp_path):
    """``train(init=M2)`` (``lbdu train --init M2``, ``--retrain``) removes M2's fixed
    calibration from the training samples: the gyro stage's Linear fit on samples
    scaled down by 1 + s is the fit on the raw samples with its columns scaled by 1 + s
    (least squares is equivariant under a linear change of the inputs)."""
    from dataclasses import replace

    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.training.data import prepare
    from lbdu_gtsam.training.trainer import PRESETS, new_model, train

    seq = load_sequence(euroc_root / "V1_02_medium")
    k0 = int(np.searchsorted(seq.imu.t_ns, seq.gt.t_ns[0]))
    tiny = [prepare(replace(seq, imu=seq.imu.slice(0, k0 + 800)))]
    pre = replace(PRESETS["cpu-quick"], width=8, gyro_window=80, gyro_batch=4)
    m = save_model(new_model(tiny, pre, EUROC_NOISE, "euroc", ode_input="linear"), tmp_path / "m")
    s = np.array([0.01, -0.02, 0.015])
    m2_model = load_model(m)
    m2_model.calibration = folded(("gyro_scale", s.tolist()))
    m2 = save_model(m2_model, tmp_path / "m2")
    kw = dict(stages=["gyro"], preset=pre, noise=EUROC_NOISE, dataset="euroc", progress=False,
              stop_after_epochs=0)   # the Linear fit at the stage's start, no epoch
    plain = train(tiny, tmp_path / "a", init=m, **kw)
    refit = train(tiny, tmp_path / "b", init=m2, **kw)
    assert refit.calibration == m2_model.calibration
    A, A2 = plain.linear.A_g.detach().numpy(), refit.linear.A_g.detach().numpy()
    assert np.abs(A - np.eye(3)).max() > 1e-3   # the fit moved A
    np.testing.assert_allclose(A2, A * (1.0 + s), rtol=0, atol=1e-7)
    np.testing.assert_allclose(refit.linear.c_g.detach().numpy(),
                               plain.linear.c_g.detach().numpy(), rtol=0, atol=1e-9)


def test_failed_retrain_writes_no_model(tmp_path):
    """--retrain needs M's training record; without one it is a DataError and, the
    write being atomic, no M2 folder is left behind."""
    from lbdu_gtsam.diagnose.fold import write_model
    from lbdu_gtsam.errors import DataError

    m = save_model(ImuModel(ModelConfig(dataset="euroc")), tmp_path / "m", {"stages": ["gyro"]})
    with pytest.raises(DataError, match="--retrain needs a model from `lbdu train`"):
        write_model(m, tmp_path / "m2", folded(("gyro_scale", [0.01, 0.0, 0.0])), retrain=True)
    assert not (tmp_path / "m2").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]   # no temporary left either


def test_training_from_a_model_with_a_folded_gravity(euroc_root, tmp_path):
    """A folded ``gravity_magnitude`` is retrained with, not refused: the accel stage's
    Linear fit integrates with the model's gravity (closed form in
    ``tests/test_folded_gravity.py``), so it differs from the fit under 9.81."""
    from dataclasses import replace

    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.training.data import prepare
    from lbdu_gtsam.training.trainer import PRESETS, new_model, train

    seq = load_sequence(euroc_root / "V1_02_medium")
    k0 = int(np.searchsorted(seq.imu.t_ns, seq.gt.t_ns[0]))
    tiny = [prepare(replace(seq, imu=seq.imu.slice(0, k0 + 800)))]
    pre = replace(PRESETS["cpu-quick"], width=8, window=16, batch=4, chunk_windows=5)
    m = save_model(new_model(tiny, pre, EUROC_NOISE, "euroc", ode_input="linear"), tmp_path / "m")
    m2_model = load_model(m)
    m2_model.calibration = folded(("gravity_magnitude", [0.05]))
    m2 = save_model(m2_model, tmp_path / "m2")
    kw = dict(stages=["accel"], preset=pre, noise=EUROC_NOISE, dataset="euroc", progress=False,
              stop_after_epochs=0)
    plain = train(tiny, tmp_path / "a", init=m, **kw)
    refit = train(tiny, tmp_path / "b", init=m2, **kw)
    assert refit.calibration.gravity_mps2 == pytest.approx(GRAVITY_MPS2 + 0.05)
    c_refit, c_plain = (m.linear.c_a.detach().numpy() for m in (refit, plain))
    assert np.abs(c_refit - c_plain).max() > 1e-3
