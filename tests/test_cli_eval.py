"""``lbdu eval`` in-process, on TUM files written here against real ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.cli import main
from lbdu_gtsam.eval.metrics import evaluate
from lbdu_gtsam.io.asl import load_groundtruth
from lbdu_gtsam.io.tum import read_tum, write_tum

NOISE_M = 0.01


@pytest.fixture(scope="module")
def mh04(euroc_root):
    return euroc_root / "MH_04_difficult"


@pytest.fixture()
def est_file(tmp_path, mh04):
    """MH_04's ground truth at 20 Hz, moved by a rigid transform, 1 cm noise per axis."""
    gt = load_groundtruth(mh04)
    idx = np.arange(0, len(gt), 10)
    rng = np.random.default_rng(7)
    A = so3.exp(np.array([0.2, -0.1, 1.0]))
    p = (gt.p_WB[idx] + rng.normal(0.0, NOISE_M, (len(idx), 3))) @ A.T + [1.0, 2.0, 3.0]
    path = tmp_path / "est.tum.txt"
    write_tum(path, gt.t_ns[idx], p, so3.quat_from_matrix(A @ gt.R_WB[idx]))
    return path


def run_json(capsys, argv):
    assert main(argv + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_matches_library_and_expected_noise(capsys, est_file, mh04):
    out = run_json(capsys, ["eval", str(est_file), str(mh04)])
    ev = evaluate(read_tum(est_file), load_groundtruth(mh04))
    for key, value in ev.to_dict().items():
        if isinstance(value, str):
            assert out[key] == value, key
        else:
            np.testing.assert_allclose(out[key], value, rtol=1e-12, err_msg=key)
    # Independent expectation: after SE(3) alignment only the 3-axis noise is left.
    assert out["ape_m"] == pytest.approx(NOISE_M * np.sqrt(3), rel=0.05)
    # Orientations were moved rigidly, without noise: what is left is the alignment's
    # rotation error from noisy positions, ~1 cm / sqrt(N) over a 10 m extent ~ 1e-3 deg.
    assert out["aoe_deg"] < 0.01
    assert out["n_associated"] == len(read_tum(est_file))
    assert out["align"] == "se3" and out["association"] == "nearest"


def test_options_reach_the_metrics(capsys, est_file, mh04):
    gt_csv = mh04 / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    argv = ["eval", str(est_file), str(gt_csv), "--align", "none", "--delta", "2.5",
            "--assoc", "interp"]
    out = run_json(capsys, argv)
    ev = evaluate(read_tum(est_file), load_groundtruth(gt_csv), align_method="none",
                  delta_m=2.5, association="interp")
    assert out["ape_m"] == pytest.approx(ev.absolute.ape_m, rel=1e-12)
    assert out["rpe_m"] == pytest.approx(ev.relative.rpe_m, rel=1e-12)
    assert out["delta_m"] == 2.5 and out["align"] == "none" and out["association"] == "interp"
    assert out["ape_m"] > 1.0  # the 1-2-3 m offset is not aligned away


def test_tum_ground_truth_and_text_output(capsys, euroc_root, tmp_path):
    d = euroc_root / "V1_01_easy" / "mav0" / "state_groundtruth_estimate0"
    gt = load_groundtruth(d / "data.csv")
    est = tmp_path / "v101.tum.txt"
    write_tum(est, gt.t_ns, gt.p_WB, gt.q_WB_wxyz)
    assert main(["eval", str(est), str(d / "groundtruth.tum.txt"), "--align", "sim3"]) == 0
    text = capsys.readouterr().out
    ev = evaluate(read_tum(est), read_tum(d / "groundtruth.tum.txt"), align_method="sim3")
    for name, value in (("APE", ev.absolute.ape_m), ("AOE", ev.absolute.aoe_deg),
                        ("RPE", ev.relative.rpe_m), ("ROE", ev.relative.roe_deg)):
        line = next(ln for ln in text.splitlines() if ln.startswith(name))
        assert float(line.split()[1]) == pytest.approx(value, abs=1e-4)
    assert f"{ev.n_associated} poses" in text and "scale" in text


def test_malformed_estimate_is_a_one_line_error(capsys, tmp_path, mh04):
    bad = tmp_path / "bad.tum.txt"
    bad.write_text("# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0\n")
    assert main(["eval", str(bad), str(mh04)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(bad) in err and "line 3" in err and "expected 8 columns" in err


def test_estimate_on_another_clock_is_a_one_line_error(capsys, tmp_path, mh04):
    est = tmp_path / "late.tum.txt"
    n = 20
    write_tum(est, np.arange(n, dtype=np.int64) * 50_000_000, np.random.default_rng(0)
              .normal(size=(n, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))
    assert main(["eval", str(est), str(mh04)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "association" in err and "same clock" in err
