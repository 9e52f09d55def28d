"""Shipped models: ``--model euroc|tumvi`` resolution, provenance, and each shipped
model reproducing the numbers recorded when it was shipped (open-loop AOE, and the
sequence means of its accel Linear stage, accel bias ODE and uncertainty net)."""

import hashlib
import json

import pytest

from lbdu_gtsam import pretrained
from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError


def test_a_path_wins_over_a_name_and_a_missing_name_is_one_line_error(tmp_path, monkeypatch,
                                                                       capsys):
    monkeypatch.setattr(pretrained, "ROOT", tmp_path / "none")
    with pytest.raises(DataError, match="no shipped model 'euroc'"):
        pretrained.resolve_model("euroc")
    assert pretrained.resolve_model("runs/m") == pretrained.Path("runs/m")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "euroc").mkdir()
    assert pretrained.resolve_model("euroc") == pretrained.Path("euroc")
    (tmp_path / "euroc").rmdir()
    with pytest.raises(SystemExit) as e:
        main(["integrate", "--data", str(tmp_path), "--model", "euroc"])
    assert e.value.code == 2 and "no shipped model 'euroc'" in capsys.readouterr().err


def test_a_shipped_name_resolves_to_its_package_directory(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "ROOT", tmp_path)
    (tmp_path / "tumvi").mkdir()
    (tmp_path / "tumvi" / "config.json").write_text("{}")
    assert pretrained.shipped() == ["tumvi"]
    assert pretrained.resolve_model("tumvi") == tmp_path / "tumvi"


def test_provenance_records_split_and_data_checksums(tmp_path):
    seq = tmp_path / "MH_03_medium"
    imu = seq / "mav0" / "imu0" / "data.csv"
    imu.parent.mkdir(parents=True)
    imu.write_bytes(b"#timestamp,w\n1,2\n")
    p = pretrained.provenance([seq], "cpu-quick", 7)
    assert p["split"] == ["MH_03_medium"] and p["preset"] == "cpu-quick" and p["seed"] == 7
    assert p["data_sha256"] == {"MH_03_medium/mav0/imu0/data.csv":
                                hashlib.sha256(b"#timestamp,w\n1,2\n").hexdigest()}
    json.dumps(p)  # goes into config.json


@pytest.mark.parametrize("name", pretrained.shipped())
def test_shipped_model_reproduces_its_recorded_open_loop_number(name, data_root, tmp_path):
    model = pretrained.resolve_model(name)
    ref = pretrained.read_reference(model)
    assert pretrained.sha256(model / "state_dict.pt") == ref["weights_sha256"]
    meta = json.loads((model / "config.json").read_text())["meta"]
    assert meta["provenance"]["split"] and meta["provenance"]["data_sha256"]
    seq = next(p for p in (data_root / meta["domain"]["dataset"]).iterdir()
               if p.name == ref["sequence"])
    now = pretrained.open_loop_number(model, seq)
    assert now["aoe_mean_deg"] == pytest.approx(ref["aoe_mean_deg"], rel=1e-6, abs=1e-9)
    assert now["aoe_max_deg"] == pytest.approx(ref["aoe_max_deg"], rel=1e-6, abs=1e-9)
    for key in ("linear_accel_mean_mps2", "ode_accel_bias_mean_mps2", "noise_log_psd_mean"):
        assert now[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-9), key
