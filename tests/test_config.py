"""Typed estimator options, the str Enums of the choices, one camera resolution, and
the YAML run / experiment config files (``lbdu run --config / --print-config``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lbdu_gtsam import choices
from lbdu_gtsam.cli import main
from lbdu_gtsam.config import RunFile, load_experiment_file, load_run_file
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.tum import read_tum
from lbdu_gtsam.options import (CameraOptions, EstimatorOptions, from_mapping, overrides,
                                to_mapping)
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.vision.rig import resolve_camera

RUN_S = "3"   # seconds per run: the runs compare bytes, not accuracy


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=6.0, seed=5)
    return out


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, key, valid", [
    ("estimatr: msckf\n", "'estimatr'", "valid keys: data, estimator, imu, vision"),
    ("options:\n  msckf:\n    windw: 3\n", "'options.msckf.windw'", "valid keys: window, "),
    ("options:\n  rest:\n    frame: 3\n", "'options.rest.frame'", "valid keys: frames, "),
])
def test_unknown_config_keys_exit_2_naming_the_key(sim_dir, tmp_path, capsys, text, key, valid):
    cfg = _write(tmp_path / "bad.yaml", text)
    assert main(["run", "--config", str(cfg), "--data", str(sim_dir),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"field {key}: unknown key" in err and valid in err and str(cfg) in err
    assert not (tmp_path / "o").exists()


def test_print_config_then_config_is_the_identical_run(sim_dir, tmp_path, capsys):
    """The printed defaults, read back, are the run without any config; the saved
    config.yaml repeats the run from its own folder."""
    with pytest.raises(SystemExit) as e:
        main(["run", "--print-config"])
    assert e.value.code == 0
    printed = capsys.readouterr().out
    assert load_run_file(_write(tmp_path / "run.yaml", printed)) == RunFile()
    assert yaml.safe_load(printed)["options"]["msckf"]["window"] == 10
    base = ["--data", str(sim_dir), "--duration", RUN_S]
    assert main(["run", *base, "--out", str(tmp_path / "plain")]) == 0
    assert main(["run", "--config", str(tmp_path / "run.yaml"), *base,
                 "--out", str(tmp_path / "cfg")]) == 0
    assert main(["run", "--config", str(tmp_path / "plain" / "config.yaml"),
                 "--out", str(tmp_path / "again")]) == 0
    ref = (tmp_path / "plain" / "trajectory.tum").read_bytes()
    for d in ("cfg", "again"):
        assert (tmp_path / d / "trajectory.tum").read_bytes() == ref, d
        assert (tmp_path / d / "metrics.json").read_text() == \
            (tmp_path / "plain" / "metrics.json").read_text(), d
    run = json.loads((tmp_path / "again" / "run.json").read_text())
    assert run["config"] == yaml.safe_load((tmp_path / "plain" / "config.yaml").read_text())


def test_flags_given_override_the_config_and_the_rest_of_it_stays(sim_dir, tmp_path):
    cfg = _write(tmp_path / "run.yaml", f"data: {sim_dir}\nduration_s: {RUN_S}\n"
                 "vision: {seed: 4}\noptions:\n  msckf: {window: 3}\n  camera: {sigma_px: 2.0}\n")
    assert main(["run", "--config", str(cfg), "--window", "7", "--out", str(tmp_path / "o")]) == 0
    saved = yaml.safe_load((tmp_path / "o" / "config.yaml").read_text())
    assert saved["options"]["msckf"]["window"] == 7              # the flag
    assert saved["options"]["camera"]["sigma_px"] == 2.0         # the file
    assert saved["vision"]["seed"] == 4 and saved["duration_s"] == float(RUN_S)
    t = read_tum(tmp_path / "o" / "trajectory.tum").t_ns
    assert abs((t[-1] - t[0]) * 1e-9 - float(RUN_S)) < 0.06     # the file's duration ran
    # The same settings as flags alone: the identical run.
    assert main(["run", "--data", str(sim_dir), "--duration", RUN_S, "--seed", "4",
                 "--window", "7", "--sigma-px", "2", "--out", str(tmp_path / "f")]) == 0
    assert (tmp_path / "o" / "trajectory.tum").read_bytes() == \
        (tmp_path / "f" / "trajectory.tum").read_bytes()


@pytest.mark.parametrize("cls", [c for c in vars(choices).values() if isinstance(c, type)
                                 and issubclass(c, choices.Choice) and c is not choices.Choice])
def test_each_choice_rejects_a_bad_word_listing_the_valid_ones(cls):
    for v in cls.values():
        assert cls.parse(v) is cls(v) == v and str(cls(v)) == f"{cls(v)}" == v
        assert repr(cls(v)) == repr(v)   # messages quote choices as the user's word
    with pytest.raises(DataError, match=f"expected one of {', '.join(cls.values())}, got 'bogus'"):
        cls.parse("bogus", "somewhere")


@pytest.mark.parametrize("section, key, enum", [
    ("smoother", "imu_factor", choices.ImuFactor), ("batch", "init", choices.BatchInit),
    ("smoother", "smart_linearization", choices.SmartLinearization)])
def test_option_choices_are_enums_and_refuse_bad_words(section, key, enum):
    opts = from_mapping(EstimatorOptions, {section: {key: enum.values()[-1]}})
    assert getattr(getattr(opts, section), key) is enum(enum.values()[-1])
    with pytest.raises(DataError, match=f"'{section}.{key}': expected one of"):
        from_mapping(EstimatorOptions, {section: {key: "x"}})


@pytest.mark.parametrize("data, what", [
    ({"msckf": {"window": "10"}}, "expected int, got '10'"),
    ({"msckf": {"chi2_gate": 1}}, "expected bool, got 1"),
    ({"msckf": {"init_sigma": [0.1, 0.2]}}, "expected 5 values, got 2"),
    ({"camera": {"sigma_px": 0}}, "expected sigma_px > 0"),
    ({"rest": 3}, "expected a mapping of RestOptions settings"),
])
def test_option_values_of_the_wrong_type_are_refused(data, what):
    with pytest.raises(DataError, match=what):
        from_mapping(EstimatorOptions, data)


def test_options_round_trip_through_plain_dicts_and_report_their_overrides():
    opts = from_mapping(EstimatorOptions, {"msckf": {"window": 4, "init_sigma": [1, 2, 3, 4, 5]},
                                           "camera": {"T_BC": np.eye(4).tolist()}})
    assert from_mapping(EstimatorOptions, json.loads(json.dumps(to_mapping(opts)))) == opts
    assert overrides(opts) == {"msckf": {"window": 4, "init_sigma": [1.0, 2.0, 3.0, 4.0, 5.0]},
                               "camera": {"T_BC": np.eye(4).tolist()}}
    assert overrides(EstimatorOptions()) == {}


def test_old_model_configs_read_ode_input_as_an_enum():
    from lbdu_gtsam.models import ModelConfig

    cfg = ModelConfig.from_json({**ModelConfig().to_json(), "ode_input": "linear"})
    assert cfg.ode_input is choices.OdeInput.LINEAR
    assert json.loads(json.dumps(cfg.to_json()))["ode_input"] == "linear"
    old = {k: v for k, v in ModelConfig().to_json().items() if k != "ode_input"}
    assert ModelConfig.from_json(old).ode_input is choices.OdeInput.RAW
    with pytest.raises(DataError, match="'ode_input': expected one of raw, linear"):
        ModelConfig(ode_input="lin")


def test_one_camera_resolution_from_calibration_overrides_or_an_error(sim_dir):
    import dataclasses

    from lbdu_gtsam.io.asl import load_sequence

    seq = load_sequence(sim_dir)
    cam = resolve_camera(seq, CameraOptions(sigma_px=0.5), "test")
    np.testing.assert_array_equal(cam.T_BC, seq.calib.T_BC)
    assert cam.fx == seq.calib.intrinsics[0] and cam.calib is seq.calib and cam.sigma_px == 0.5
    T = np.eye(4)
    T[0, 3] = 0.1
    pin = resolve_camera(seq, CameraOptions(T_BC=tuple(map(tuple, T)), fx=300.0), "test")
    np.testing.assert_array_equal(pin.T_BC, T)
    assert pin.fx == 300.0 and pin.calib is None
    bare = dataclasses.replace(seq, calib=None)
    assert resolve_camera(bare, CameraOptions(T_BC=tuple(map(tuple, T)), fx=300.0), "x").fx == 300
    with pytest.raises(DataError, match="the MSCKF needs camera calibration.*options.camera"):
        resolve_camera(bare, CameraOptions(fx=300.0), "the MSCKF")


def test_experiment_config_is_read_and_flags_override_it(sim_dir, tmp_path, capsys):
    root = sim_dir.parent
    cfg = _write(tmp_path / "exp.yaml", f"experiment: nominal\ndata: {root}\n"
                 "grid: {sequences: [nope], repeats: 2}\noptions: {msckf: {window: 5}}\n")
    ef = load_experiment_file(cfg, {"grid.repeats": 4})
    assert ef.experiment == "nominal" and ef.grid.repeats == 4 and ef.grid.sequences == ("nope",)
    assert ef.options.msckf.window == 5
    assert main(["experiment", "--config", str(cfg), "--out", str(tmp_path / "a")]) == 2
    assert "'nope' matches 0 sequence folders" in capsys.readouterr().err
    bad = _write(tmp_path / "bad.yaml", "experiment: nominal\ngrid: {repeat: 2}\n")
    assert main(["experiment", "--config", str(bad), "--data", str(root),
                 "--out", str(tmp_path / "b")]) == 2
    assert "field 'grid.repeat': unknown key 'repeat'; valid keys: repeats" in \
        capsys.readouterr().err
