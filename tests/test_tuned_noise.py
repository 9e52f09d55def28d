"""``--noise tuned``: the 'tuned' training stage writes 12 constants into the model
directory, ``bind`` hands them to the estimators, old directories say they have none."""

import json

import numpy as np
import pytest
import torch

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.imu_model import bind
from lbdu_gtsam.model_dir import save_model
from lbdu_gtsam.runner import RunConfig, build_problem
from lbdu_gtsam.sim import simulate
from lbdu_gtsam.training.data import prepare
from lbdu_gtsam.training.trainer import PRESETS, train
from lbdu_gtsam.tuned_noise import read_tuned_noise

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tuned_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("tuned")
    seq = simulate(root / "seq", duration_s=25.0, seed=5)
    model = train([prepare(seq)], root / "model", stages=["tuned"], preset=PRESETS["cpu-quick"],
                  noise=seq.noise, dataset="sim", progress=False)
    return root, model


def test_tuned_stage_writes_constants_that_bind_gives_both_estimators(tuned_dir):
    root, model = tuned_dir
    meta = json.loads((root / "model" / "config.json").read_text())["meta"]
    assert meta["trained"] == ["tuned"] and meta["tuned_noise"]["horizons_s"] == [0.2, 0.5, 1, 2, 5]
    tuned = read_tuned_noise(root / "model")
    assert tuned.white_psd.shape == tuned.walk_psd.shape == (6,)
    assert np.all(tuned.white_psd > 0) and np.all(tuned.walk_psd > 0)
    seq_imu = simulate(None, duration_s=3.0, seed=6).imu
    for m in (root / "model", model):    # a directory, or the model train returned
        for bias in ("raw", "learned"):
            b = bind(seq_imu, m, bias=bias, noise="tuned", noise_params=simulate(None, duration_s=1.0).noise)
            np.testing.assert_array_equal(b.noise_psd, np.tile(tuned.white_psd, (len(seq_imu), 1)))
            np.testing.assert_array_equal(b.bias_walk_psd, tuned.walk_psd)
    # The runner's problem (both estimators read noise_psd and bias_walk_psd from it).
    pb, _ = build_problem(RunConfig(data=root / "seq", model=root / "model", noise="tuned",
                                    vision="none"))
    np.testing.assert_array_equal(pb.model.bias_walk_psd, tuned.walk_psd)
    np.testing.assert_array_equal(pb.model.noise_psd[0], tuned.white_psd)


def test_a_model_without_tuned_noise_says_so_in_one_line(tuned_dir, tmp_path, capsys):
    from lbdu_gtsam.model_dir import load_model

    root, _ = tuned_dir
    old = save_model(load_model(root / "model"), tmp_path / "old", {"trained": ["gyro"]})
    with pytest.raises(DataError, match="no tuned noise"):
        read_tuned_noise(old)
    assert main(["run", "--data", str(root / "seq"), "--model", str(old), "--noise", "tuned",
                 "--vision", "none", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert "has no tuned noise" in err and len(err.splitlines()) == 1
    cfg = json.loads((old / "config.json").read_text())
    cfg["meta"]["tuned_noise"] = {"white_psd": [1e-6] * 5, "walk_psd": [1e-8] * 6}
    (old / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="tuned_noise.white_psd"):
        read_tuned_noise(old)


def test_learned_floored_is_the_net_never_below_the_tuned_constants():
    """``--noise learned-floored``: per sample and axis the larger of the net's density
    and the tuned one; the net's own where it is above; the learned walk. The shipped
    TUM-VI net sits below its tuned gyro constants most of the time, so both cases occur."""
    from lbdu_gtsam.pretrained import resolve_model

    seq = simulate(preset="tumvi-like", duration_s=5, seed=2)
    model = resolve_model("tumvi")
    learned = bind(seq.imu, model, bias="raw", noise="learned", noise_params=seq.noise)
    floored = bind(seq.imu, model, bias="raw", noise="learned-floored", noise_params=seq.noise)
    tuned = read_tuned_noise(model)
    np.testing.assert_array_equal(floored.noise_psd,
                                  np.maximum(learned.noise_psd, tuned.white_psd))
    below = learned.noise_psd < tuned.white_psd
    assert below.any() and (~below).any()
    np.testing.assert_array_equal(floored.bias_walk_psd, learned.bias_walk_psd)
