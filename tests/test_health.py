"""Diverged runs (``lbdu_gtsam.health``): said on stderr and in metrics.json, exit 3,
counted as diverged by the experiments; GTSAM's and the MSCKF's failures as one-line errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.health import DIVERGED_EXIT, MAX_IMU_ONLY_S
from lbdu_gtsam.model_dir import save_model
from lbdu_gtsam.models import ImuModel, ModelConfig
from lbdu_gtsam.runner import RunConfig, run
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.types import ImuSamples


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("health")
    seq = simulate(d / "seq", duration_s=20.0, seed=3)
    # Finite weights (the loader refuses non-finite ones) whose noise densities
    # overflow: exp(1e4) is inf.
    m = ImuModel(ModelConfig(width=8, noise_hidden=4, noise_log_psd0=[0.0] * 6))
    with torch.no_grad():
        for dec in (m.noise.d_g, m.noise.d_a):
            dec[2].bias.fill_(1e4)
    return d / "seq", seq, save_model(m, d / "inf_noise_model")


def test_a_non_finite_msckf_state_stops_the_run_with_the_diverged_exit(sim, tmp_path, capsys):
    """Non-finite learned noise (overflowing weights): the filter stops at the first
    non-finite state and says when; it used to end in scipy's ValueError traceback."""
    d, _, model = sim
    out = tmp_path / "o"
    with pytest.warns(UserWarning, match="diverged: non_finite at 0.05 s"):
        rc = main(["run", "--data", str(d), "--noise", "learned", "--model", str(model),
                   "--duration", "2", "--out", str(out)])
    assert rc == DIVERGED_EXIT
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("lbdu run: error: the estimate diverged "
                                                   "(non_finite at 0.05 s: the MSCKF state")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["diverged"] == "non_finite"


def test_smoother_resets_make_the_run_diverged(sim, tmp_path, capsys):
    """Broken weights under the smoother: every window fails (GTSAM's indeterminant
    system), it resets; the run used to end with exit 0 and a plausible APE."""
    d, _, model = sim
    out = tmp_path / "o"
    with pytest.warns(UserWarning, match="diverged: reset at"):
        rc = main(["run", "--estimator", "smoother", "--data", str(d), "--noise", "learned",
                   "--model", str(model), "--duration", "2", "--out", str(out)])
    assert rc == DIVERGED_EXIT
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["diverged"] == "reset" and len(metrics["resets"]) > 1
    assert "Indeterminate linear system" in metrics["resets"][0]["reason"]
    assert "Thrown when" not in metrics["resets"][0]["reason"]


def test_a_failing_first_smoother_window_is_a_one_line_error(sim, tmp_path, monkeypatch):
    from lbdu_gtsam.smoother import fixed_lag

    class Failing:
        def __init__(self, *a):
            pass

        def update(self, *a):
            raise RuntimeError("Indeterminant linear system\n near variable x0")

    monkeypatch.setattr(fixed_lag.gtsam, "IncrementalFixedLagSmoother", Failing)
    d, seq, _ = sim
    with pytest.raises(DataError, match=r"^smoother: the first window \(t = 0\.00 s\) failed: "
                       r"Indeterminant linear system near variable x0$"):
        run(RunConfig(data=d, estimator="smoother", duration_s=2.0), tmp_path, seq)


def test_an_implausible_state_is_diverged(sim, tmp_path):
    """One accel sample of 2e4 m/s^2 (the readers are bypassed): 100 m/s at once."""
    d, seq, _ = sim
    a = seq.imu.accel_mps2.copy()
    a[800] = 2e4
    bad = dataclasses.replace(seq, imu=ImuSamples(seq.imu.t_ns, seq.imu.gyro_radps, a))
    with pytest.warns(UserWarning, match="diverged: implausible at 4.0"):
        _, metrics = run(RunConfig(data=d, duration_s=6.0), tmp_path, bad)
    assert metrics["diverged"] == "implausible"
    assert metrics["divergence"][0].startswith("implausible at 4.0")


def _early_vision(monkeypatch, end_s: float):
    """``--vision simulate`` whose tracks stop ``end_s`` s in (as KLT on V1_01's 4.7 s)."""
    from lbdu_gtsam import runner
    make = runner.make_tracks

    def early(seq, vision, seed, *args):
        tracks, notes = make(seq, vision, seed, *args)
        return tracks.keep_frames(tracks.frame_t_ns <= seq.t0_ns + int(end_s * 1e9)), notes
    monkeypatch.setattr(runner, "make_tracks", early)


def test_vision_ending_early_warns_and_long_imu_only_coasting_is_diverged(
        sim, tmp_path, monkeypatch, capsys):
    d, seq, _ = sim
    _early_vision(monkeypatch, 2.0)
    with pytest.warns(UserWarning, match=r"vision ends 1[78]\.\d s before the estimates"):
        rc = main(["run", "--data", str(d), "--out", str(tmp_path / "o")])
    assert rc == DIVERGED_EXIT
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["diverged"] == "imu_only" and m["vision_end_s"] == pytest.approx(2.0, abs=0.06)
    assert m["imu_only_tail_s"] > MAX_IMU_ONLY_S and m["imu_only_s"] == m["imu_only_tail_s"]
    assert "imu_only" in capsys.readouterr().err
    # 10 s without vision (the outage experiment's longest) is judged on its errors.
    with pytest.warns(UserWarning, match="vision ends"):
        _, m = run(RunConfig(data=d, duration_s=12.0), tmp_path / "p", seq)
    assert m["diverged"] is None and m["imu_only_tail_s"] == pytest.approx(10.0, abs=0.06)


def test_experiment_cells_count_a_diverged_run_as_diverged(sim, tmp_path, monkeypatch):
    from lbdu_gtsam.eval.cells import run_cell
    from lbdu_gtsam.eval.grid import Cell
    from lbdu_gtsam.eval.tables import method_table

    d, _, _ = sim
    _early_vision(monkeypatch, 2.0)
    cell = Cell("t", "simA", "msckf", "raw", "fixed", 0)
    with pytest.warns(UserWarning):
        m = run_cell(cell, tmp_path, {"sequences": {"simA": {"path": str(d), "dataset": "sim"}}})
    assert m["diverged"] == "imu_only" and math.isnan(m["ape_m"])
    assert np.isfinite(m["as_measured"]["ape_m"])
    md = method_table(["A"], ["msckf"], ["APE"], lambda r, k, q: [0.1, m["ape_m"]])
    assert "(1/2 finite)" in md


def test_the_median_repeat_of_a_report_never_is_a_diverged_one():
    from lbdu_gtsam.eval.grid import Cell
    from lbdu_gtsam.eval.report import _median_repeat

    class Rows:
        def where(self, **kw):
            return [(Cell("t", "s", "msckf", "raw", "fixed", i), {"ape_m": a})
                    for i, a in enumerate([math.nan, 0.3, 0.1])]
    assert _median_repeat(Rows()).repeat == 1        # median of 0.1, 0.3 and a diverged run
