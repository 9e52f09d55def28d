"""Open-loop integration (``lbdu integrate``): closed form, mode consistency, CLI."""

import json

import numpy as np
import pytest
import torch

from lbdu_gtsam import so3
from lbdu_gtsam.cli import main
from lbdu_gtsam.model_dir import save_model
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.training.openloop import corrected_imu, open_loop
from lbdu_gtsam.types import EUROC_NOISE, GroundTruth, ImuSamples, Sequence

torch.set_num_threads(1)


R0 = so3.exp(np.array([0.2, 0.1, -0.3]))
W_WORLD = np.array([0.1, -0.2, 0.3])


def _constant_rate_sequence(b, n=2001):
    """``R_WB(t) = Exp(w t) R0``: body rate ``R0^T w`` (constant); the gyro reads it + ``b``."""
    t_ns = np.arange(n, dtype=np.int64) * 5_000_000
    R = so3.exp(np.arange(n)[:, None] * 0.005 * W_WORLD) @ R0
    acc = np.einsum("nji,j->ni", R, [0.0, 0.0, 9.81])  # at rest in the world
    gt = GroundTruth(t_ns, np.zeros((n, 3)), so3.quat_from_matrix(R), np.zeros((n, 3)))
    imu = ImuSamples(t_ns, np.tile(R0.T @ W_WORLD + b, (n, 1)), acc)
    return Sequence("synthetic", None, imu, EUROC_NOISE, gt, dataset="euroc")


def test_aoe_closed_form():
    # an offset along the (constant) body rate axis accumulates as |b| t exactly
    b = 1e-3 * R0.T @ W_WORLD / np.linalg.norm(W_WORLD)
    seq = _constant_rate_sequence(b)
    res = open_loop(seq, seq.imu.gyro_radps, seq.imu.accel_mps2, full=True)
    np.testing.assert_allclose(res["aoe_deg"], np.degrees(1e-3 * res["t_s"]), atol=1e-9)
    assert res["aoe_max_deg"] == pytest.approx(np.degrees(1e-3 * 10.0), rel=1e-9)
    # without the offset: no error at all, and strapdown stays at rest
    seq0 = _constant_rate_sequence(np.zeros(3))
    r0 = open_loop(seq0, seq0.imu.gyro_radps, seq0.imu.accel_mps2, full=True)
    assert r0["aoe_max_deg"] < 1e-9 and r0["pos_max_m"] < 1e-9


def _untrained_dir(tmp_path):
    m = ImuModel(ModelConfig(width=8, noise_hidden=4,
                             noise_log_psd0=[0.0] * 6))
    return save_model(m, tmp_path / "model")


def test_untrained_learned_equals_raw_static_and_linear_equals_raw(euroc_root, tmp_path):
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import load_model

    seq = load_sequence(euroc_root / "V1_03_difficult")
    model = load_model(_untrained_dir(tmp_path))
    for a, b in zip(corrected_imu(seq, "learned", model), corrected_imu(seq, "raw-static")):
        np.testing.assert_array_equal(a, b)  # the same b0 rule, f = 0
    for a, b in zip(corrected_imu(seq, "linear", model), corrected_imu(seq, "raw")):
        np.testing.assert_array_equal(a, b)


def test_cli_json_plot_and_errors(euroc_root, tumvi_root, tmp_path, capsys):
    seq = euroc_root / "V1_03_difficult"
    assert main(["integrate", "--data", str(seq), "--mode", "raw-static", "--json",
                 "--plot", str(tmp_path / "aoe.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert 0 < out["aoe_mean_deg"] < out["aoe_max_deg"] and (tmp_path / "aoe.png").stat().st_size > 0
    assert main(["integrate", "--data", str(seq), "--mode", "raw", "--json"]) == 0
    raw = json.loads(capsys.readouterr().out)
    # EuRoC's gyro bias (~0.08 rad/s on z) dominates: removing the static estimate helps a lot
    assert raw["aoe_mean_deg"] > 5 * out["aoe_mean_deg"]
    assert main(["integrate", "--data", str(tumvi_root / "dataset-room4_512_16"),
                 "--mode", "raw-static"]) == 2
    assert "starts at rest" in capsys.readouterr().err
    assert main(["integrate", "--data", str(seq), "--mode", "learned"]) == 2
    assert main(["integrate", "--data", str(seq), "--mode", "learned", "--model", str(tmp_path)]) == 2
