"""Broken model directories fail cleanly; a model knows its domain and warns outside it."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pytest
import torch

from lbdu_gtsam import model_dir
from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.model_dir import (DomainWarning, ModelDomain, check_domain, domain_meta,
                                  load_model, read_domain, save_model)
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.types import EUROC_NOISE

PSD0 = [math.log(EUROC_NOISE.gyro_noise ** 2)] * 3 + [math.log(EUROC_NOISE.accel_noise ** 2)] * 3


def _model(dataset: str = "euroc") -> ImuModel:
    return ImuModel(ModelConfig(dataset=dataset, width=8, noise_hidden=4, noise_log_psd0=PSD0))


@pytest.fixture(autouse=True)
def _fresh_warnings(monkeypatch):
    monkeypatch.setattr(model_dir, "_WARNED", set())


@pytest.mark.parametrize("tensor, value", [("bias.f_g.inp.weight", float("nan")),
                                           ("bias.in_std", float("inf"))])
def test_non_finite_weights_are_named(tmp_path: Path, tensor: str, value: float) -> None:
    m = _model()
    with torch.no_grad():
        m.state_dict()[tensor].view(-1)[1] = value
    d = save_model(m, tmp_path / "broken")
    with pytest.raises(DataError) as err:
        load_model(d)
    msg = str(err.value)
    assert msg.startswith(f"{d / 'state_dict.pt'}, field '{tensor}': 1 of "), msg
    assert "values are NaN or inf (expected finite weights" in msg


@pytest.fixture(scope="module")
def sim_seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=4.0, seed=1)
    return out


def test_integrate_with_broken_model_exits_2(tmp_path: Path, sim_seq: Path, capsys) -> None:
    m = _model()
    with torch.no_grad():
        m.bias.f_a.out.weight[0, 0] = float("nan")
    d = save_model(m, tmp_path / "broken")
    assert main(["integrate", "--data", str(sim_seq), "--model", str(d), "--mode", "learned"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "field 'bias.f_a.out.weight'" in err, err


def test_domain_recorded_and_read_back(tmp_path: Path, sim_seq: Path, euroc_root: Path) -> None:
    sim = load_sequence(sim_seq)
    euroc = load_sequence(euroc_root / "V1_01_easy")
    meta = domain_meta([sim])
    assert meta == {"domain": {"dataset": "sim", "sensor": "simulated ADIS16448-like IMU",
                               "rate_hz": 200.0}}
    d = save_model(_model("sim"), tmp_path / "m", meta)
    assert read_domain(d) == ModelDomain("sim", "simulated ADIS16448-like IMU", 200.0)
    assert json.loads((d / "config.json").read_text())["meta"]["domain"]["dataset"] == "sim"
    # Real EuRoC: kind, sensor name and rate from its sensor.yaml and stamps.
    assert model_dir.domain_of([euroc]) == ModelDomain("euroc", "VI-Sensor IMU (ADIS16448)",
                                                       200.003)


def test_sim_model_on_real_euroc_warns_once(tmp_path: Path, sim_seq: Path,
                                            euroc_root: Path) -> None:
    d = save_model(_model("sim"), tmp_path / "m", domain_meta([load_sequence(sim_seq)]))
    euroc = load_sequence(euroc_root / "V1_01_easy")
    with pytest.warns(DomainWarning) as rec:
        check_domain(d, euroc)
        check_domain(d, euroc)  # once
    assert len(rec) == 1
    msg = str(rec[0].message)
    assert ("trained on sim (simulated ADIS16448-like IMU, 200 Hz), applied to euroc "
            "(VI-Sensor IMU (ADIS16448), 200 Hz) data of V1_01_easy (other dataset, sensor)") in msg
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_domain(d, load_sequence(sim_seq))  # its own domain: silent


def test_old_model_dir_loads_and_warns_by_kind(tmp_path: Path, euroc_root: Path) -> None:
    d = save_model(_model("sim"), tmp_path / "old")  # no meta.domain, as before the record
    assert read_domain(d) == ModelDomain("sim")
    load_model(d)
    with pytest.warns(DomainWarning, match=r"trained on sim, applied to euroc"):
        check_domain(d, load_sequence(euroc_root / "V1_01_easy"))


def test_run_warns_for_a_model_from_another_domain(tmp_path: Path, sim_seq: Path,
                                                   euroc_root: Path) -> None:
    from lbdu_gtsam.runner import RunConfig, build_problem

    d = save_model(_model("sim"), tmp_path / "m", domain_meta([load_sequence(sim_seq)]))
    cfg = RunConfig(data=euroc_root / "V1_01_easy", model=d, bias="learned", noise="learned",
                    vision="none")
    with pytest.warns(DomainWarning, match="applied to euroc"):
        build_problem(cfg)


def test_lbdu_train_records_the_domain(tmp_path: Path, euroc_root: Path, monkeypatch) -> None:
    """`lbdu train` passes the training split's domain to the model directory's meta."""
    import lbdu_gtsam.training.data as data
    import lbdu_gtsam.training.trainer as trainer

    seen = {}
    monkeypatch.setattr(data, "prepare", lambda seq: seq)   # the training itself is not tested here
    monkeypatch.setattr(trainer, "train", lambda seqs, out, **kw: seen.update(kw["meta"]))
    assert main(["train", "--data", str(euroc_root), "--dataset", "euroc",
                 "--out", str(tmp_path / "m")]) == 0
    assert seen["domain"] == {"dataset": "euroc", "sensor": "VI-Sensor IMU (ADIS16448)",
                              "rate_hz": 200.003}
