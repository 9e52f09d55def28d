"""``lbdu experiment`` / ``lbdu report``: grids, the real cell function on Ray and locally,
an end-to-end run on simulated data, and the report's tables from saved metrics."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.choices import CameraPath
from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval import figures
from lbdu_gtsam.eval.cells import SERIES, recovery_rpe, run_cell, time_pairs
from lbdu_gtsam.eval.executor import run_cells
from lbdu_gtsam.eval.experiments import (EXPERIMENTS, Experiment, plan, register,
                                         run_experiment, write_report)
from lbdu_gtsam.eval.grid import Cell, dumps, expand
from lbdu_gtsam.eval.labels import LEARNED_LEARNED, RAW_FIXED, short_name
from lbdu_gtsam.eval.report import Rows
from lbdu_gtsam.eval.tables import method_table
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.io.tum import read_tum
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.types import seconds

DURATION_S = 8.0   # each run stops 8 s after its start (2 s rest, then motion): seconds per cell


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("simdata")
    for i, name in enumerate(["simA", "simB"]):
        simulate(root / name, duration_s=9.0, seed=20 + i)
    return root


@pytest.fixture(scope="module")
def zero_model(sim_root, tmp_path_factory) -> Path:
    """A tiny model directory whose bias ODE outputs zero and whose noise net outputs the
    datasheet densities, with the datasheet as its tuned noise: 'learned' and 'tuned'
    modes must then reproduce 'raw'/'fixed' exactly."""
    import torch

    from lbdu_gtsam.model_dir import save_model
    from lbdu_gtsam.models import ImuModel, ModelConfig

    n = load_sequence(sim_root / "simA").noise
    psd0 = np.log(np.r_[np.full(3, n.gyro_noise ** 2), np.full(3, n.accel_noise ** 2)])
    model = ImuModel(ModelConfig(dataset="sim", width=8, noise_hidden=4,
                                 noise_log_psd0=psd0.tolist()))
    with torch.no_grad():
        for mlp in (model.bias.f_g, model.bias.f_a):
            mlp.out.weight.zero_()
            mlp.out.bias.zero_()
    tuned = {"white_psd": n.white_psd().tolist(), "walk_psd": n.walk_psd().tolist()}
    return save_model(model, tmp_path_factory.mktemp("model") / "zero", {"tuned_noise": tuned})


def _seqs(root: Path, names=("simA", "simB")) -> dict:
    return {n: {"path": str(root / n), "dataset": "sim"} for n in names}


def _without_timing(results: dict) -> dict:
    return {k: {kk: vv for kk, vv in v.items() if kk != "timing"} for k, v in results.items()}


def test_plans_pair_methods_on_seeds_and_follow_the_paper() -> None:
    seqs = {**{n: {"dataset": "euroc"} for n in EXPERIMENTS["outage"].sequences},
            "dataset-room2_512_16": {"dataset": "tumvi"}}
    outage = plan(EXPERIMENTS["outage"], {k: v for k, v in seqs.items() if v["dataset"] == "euroc"},
                  ["msckf", "smoother"], repeats=3)
    assert len(outage) == 4 * 5 * 2 * 4 * 3   # sequences x durations x estimators x modes x repeats
    assert {c.protocol_dict["outage"] for c in outage} == {(50.0, d) for d in (1, 2, 3, 5, 10)}
    # Every method sees the same features in a repeat; repeats differ.
    by = {}
    for c in outage:
        by.setdefault((c.sequence, c.repeat), set()).add(c.seed)
    assert all(len(s) == 1 for s in by.values()) and len({min(s) for s in by.values()}) == len(by)
    ablation = plan(EXPERIMENTS["ablation"], {"V2_02_medium": {"dataset": "euroc"}}, ["msckf"], 1)
    assert {(c.bias, c.noise) for c in ablation} == {RAW_FIXED, LEARNED_LEARNED, ("raw", "learned"),
                                                     ("learned", "fixed"), ("raw", "tuned"),
                                                     ("learned", "tuned")}
    assert {c.protocol_dict["outage"] for c in ablation} == {(50.0, 3)}
    dist = plan(EXPERIMENTS["distortion"], {"V2_02_medium": {"dataset": "euroc"}}, ["msckf"], 3)
    assert [c.protocol_dict for c in dist][:1] == [{"distortion": "paper"}] and len(dist) == 12
    ol = plan(EXPERIMENTS["open-loop"], seqs, ["integrate"], repeats=3)
    assert {c.bias for c in ol if c.sequence == "dataset-room2_512_16"} == {"raw", "linear", "learned"}
    assert len([c for c in ol if c.sequence == "MH_04_difficult"]) == 4   # deterministic: 1 repeat
    assert short_name("MH_04_difficult") == "MH_04" and short_name("dataset-room6_512_16") == "room6"


def test_recovery_rpe_of_a_constant_velocity_error() -> None:
    """GT at 1 m/s along x; after the outage the estimate drifts 0.1 m/s along y: every 1 s
    segment then has a 0.1 m relative error, before it none."""
    t = np.arange(0, 40, 0.05)
    p_gt = np.c_[t, np.zeros_like(t), np.zeros_like(t)]
    p_est = p_gt + np.c_[np.zeros_like(t), 0.1 * np.clip(t - 20, 0, None), np.zeros_like(t)]
    q = np.tile([1.0, 0, 0, 0], (len(t), 1))
    series = {"t_s": t, "p_est": p_est, "q_est": q, "p_gt": p_gt, "q_gt": q}
    assert recovery_rpe(series, (15.0, 5.0)) == pytest.approx(0.1, abs=1e-9)
    assert recovery_rpe(series, (2.0, 3.0)) == pytest.approx(0.0, abs=1e-12)
    i, j = time_pairs(t, 20.0, 30.0, 1.0)
    assert len(i) == 200 and np.allclose(t[j] - t[i], 1.0)
    assert recovery_rpe(series, (35.0, 4.9)) is None   # no 1 s segment left after it


def test_ray_reproduces_local_with_the_real_cell_function(sim_root, tmp_path) -> None:
    cells = expand("nominal", ["simA", "simB"], ["msckf"], [RAW_FIXED], repeats=2)
    ctx = {"sequences": _seqs(sim_root), "models": {}, "duration_s": DURATION_S}
    local = run_cells(run_cell, cells, tmp_path / "local", ctx, workers=2)
    ray_res = run_cells(run_cell, cells, tmp_path / "ray", ctx, executor="ray", workers=2)
    assert not local.failed and not ray_res.failed and len(local.results) == 4
    loc, ray_ = _without_timing(local.results), _without_timing(ray_res.results)
    assert loc.keys() == ray_.keys()
    for k in loc:
        # Same inputs and seeds: equal to the last digits. Bitwise equality held in most runs
        # here but not in all (1e-13 relative differences seen while the MSCKF was changing).
        assert loc[k].keys() == ray_[k].keys(), k
        for name, v in loc[k].items():
            if isinstance(v, float):
                assert v == pytest.approx(ray_[k][name], rel=1e-9, abs=1e-12), (k, name)
            else:
                assert v == ray_[k][name], (k, name)
    # The repeats really are different vision draws (else the median would mean nothing).
    a0, a1 = (local.results[c.key]["ape_m"] for c in cells[:2])
    assert a0 != a1
    d = tmp_path / "local" / "cells" / cells[0].key
    assert {"trajectory.tum", "cov_diag.npy", "bias.npy", "timing.json", "series.npz"} <= {
        p.name for p in d.iterdir()}


def test_nominal_end_to_end_and_report_regenerates(sim_root, zero_model, tmp_path, capsys) -> None:
    out = tmp_path / "nominal"
    argv = ["experiment", "nominal", "--data", str(sim_root), "--sequences", "simA",
            "--model", str(zero_model), "--out", str(out), "--repeats", "2",
            "--estimators", "msckf", "--duration", str(DURATION_S), "--workers", "2"]
    assert main(argv) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["git"]["commit"] and config["repeats"] == 2 and config["command"][:3] == ["lbdu", "experiment", "nominal"]
    assert config["sequences"]["simA"]["path"] == str(sim_root / "simA")
    rows = json.loads((out / "metrics.json").read_text())
    assert len(rows["cells"]) == 8 and rows["failed"] == []
    by = {(r["cell"]["bias"], r["cell"]["noise"], r["cell"]["repeat"]): r["metrics"]
          for r in rows["cells"]}
    # The zero model is the raw model: identical estimates, hence identical metrics.
    for rep in (0, 1):
        for mode in (("learned", "learned"), ("raw", "tuned"), ("learned", "tuned")):
            assert by[(*mode, rep)]["ape_m"] == pytest.approx(by[("raw", "fixed", rep)]["ape_m"],
                                                              rel=1e-6)
    # The table shows the median and [min, max] over the repeats of metrics.json.
    apes = sorted(by[("raw", "fixed", r)]["ape_m"] for r in (0, 1))
    md = (out / "tables.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| simA")).replace("*", "")
    assert f"| {np.median(apes):.3f} [{apes[0]:.3f}, {apes[1]:.3f}] |" in row

    # NEES recomputed from the runner's files and the sequence's ground truth.
    key = next(r["cell"]["key"] for r in rows["cells"] if r["cell"]["bias"] == "raw"
               and r["cell"]["noise"] == "fixed")
    cell_dir = out / "cells" / key
    est, cov = read_tum(cell_dir / "trajectory.tum"), np.load(cell_dir / "cov_diag.npy")
    gt = load_sequence(sim_root / "simA").gt.interpolate(est.t_ns)
    dp = gt.p_WB - est.p_WB
    dth = so3.log(np.swapaxes(est.R_WB, 1, 2) @ gt.R_WB)
    nees_p = np.mean(np.sum(dp ** 2 / cov[:, 6:9], axis=1))
    nees_r = np.mean(np.sum(dth ** 2 / cov[:, 0:3], axis=1))
    m = next(r["metrics"] for r in rows["cells"] if r["cell"]["key"] == key)
    assert m["nees_pos_mean"] == pytest.approx(nees_p, rel=1e-6)
    assert m["nees_rot_mean"] == pytest.approx(nees_r, rel=1e-6)
    np.testing.assert_array_equal(np.load(cell_dir / "bias.npy").shape, (len(est), 6))

    figs = sorted(p.name for p in (out / "figures").iterdir())
    for kind in ("traj", "errors", "drift", "bias", "sigma"):
        assert any(f.startswith(kind) and f.endswith(".png") for f in figs), kind
        assert any(f.startswith(kind) and f.endswith(".pdf") for f in figs), kind

    (out / "tables.md").unlink()
    for f in (out / "figures").iterdir():
        f.unlink()
    assert main(["report", str(out)]) == 0
    assert (out / "tables.md").read_text() == md
    assert sorted(p.name for p in (out / "figures").iterdir()) == figs

    capsys.readouterr()
    assert main(argv) == 0                      # resumed: nothing left to run
    assert "8 cells done (8 cached)" in capsys.readouterr().out
    with pytest.raises(DataError, match="other settings"):
        run_experiment("nominal", sim_root, out, sequences=["simA"], estimators=["msckf"],
                       models={"*": str(zero_model)}, duration_s=3.0)
    # The synthetic camera's path reaches every cell, and another one is another setting.
    assert json.loads((cell_dir / "run.json").read_text())["notes"]["camera_path"] == \
        "ground-truth"
    with pytest.raises(DataError, match=r"other settings \(camera_path\)"):
        run_experiment("nominal", sim_root, out, sequences=["simA"], estimators=["msckf"],
                       models={"*": str(zero_model)}, duration_s=DURATION_S,
                       camera_path=CameraPath.SMOOTHED)


def test_bad_inputs_are_data_errors(sim_root, tmp_path, capsys) -> None:
    assert main(["experiment", "ablation", "--data", str(sim_root), "--sequences", "simA",
                 "--out", str(tmp_path / "a")]) == 2
    assert "give a model directory" in capsys.readouterr().err
    assert main(["experiment", "nominal", "--data", str(sim_root), "--sequences", "nope",
                 "--out", str(tmp_path / "b")]) == 2
    assert "matches 0 sequence folders" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing")]) == 2


def test_outage_table_from_saved_metrics(tmp_path) -> None:
    """Table V: per repeat the mean over sequences, then the median over repeats."""
    rng = np.random.default_rng(0)
    seqs = {"MH_04_difficult": {"path": "x", "dataset": "euroc"},
            "V1_01_easy": {"path": "y", "dataset": "euroc"}}
    cells = plan(EXPERIMENTS["outage"], seqs, ["msckf"], repeats=3)
    rows = [{"cell": c.to_json(), "metrics": {"rpe_m": float(rng.uniform(0.01, 0.2)),
                                              "roe_deg": float(rng.uniform(0.1, 1)),
                                              "ape_m": 0.1, "recovery_rpe_m": 0.05}}
            for c in cells]
    config = {"experiment": "outage", "data": "d", "sequences": seqs, "estimators": ["msckf"],
              "repeats": 3, "models": {}, "git": {"commit": None, "dirty": None},
              "cells": [c.key for c in cells]}
    (tmp_path / "config.json").write_text(dumps(config))
    (tmp_path / "metrics.json").write_text(dumps({"cells": rows, "failed": []}))
    # No cell has its series.npz: the tables and the metrics-only figures are still
    # written, and the report says what is missing.
    with pytest.raises(DataError, match="series.npz: not found"):
        write_report(tmp_path)
    md = (tmp_path / "tables.md").read_text()

    def expected(bias: str, d: float) -> float:
        per_rep = [np.mean([r["metrics"]["rpe_m"] for r in rows
                            if (r["cell"]["bias"], r["cell"]["noise"]) == (bias, bias.replace(
                                "raw", "fixed")) and r["cell"]["repeat"] == k
                            and r["cell"]["protocol"]["outage"][1] == d]) for k in range(3)]
        return float(np.median(per_rep))

    line = next(line for line in md.splitlines() if line.startswith("| 3 s"))
    raw, lrn = expected("raw", 3), expected("learned", 3)
    cells_txt = [c.strip() for c in line.strip("|").split("|")]
    assert re.sub(r"\*|\s\[.*", "", cells_txt[1]) == f"{raw:.3f}"
    assert re.sub(r"\*|\s\[.*", "", cells_txt[3]) == f"{lrn:.3f}"
    # Columns: Raw+Fixed, Learned+Learned, Raw+Tuned, Learned+Tuned (RPE, ROE each), red. RPE.
    assert cells_txt[9] == f"{100 * (raw - lrn) / raw:+.1f}"
    assert (tmp_path / "figures" / "outage_MH_04_msckf.pdf").is_file()


def test_cell_series_keeps_only_stamps_the_ground_truth_covers(sim_root) -> None:
    from lbdu_gtsam.eval.cells import cell_series

    seq = load_sequence(sim_root / "simA")
    t = np.asarray(seq.cam_t_ns[::4], dtype=np.int64)
    t = t[t <= seq.gt.t_ns[-1]]
    gt = seq.gt.interpolate(t)
    t_ext = np.r_[t, seq.gt.t_ns[-1] + 10 ** 9]            # one estimate after the GT ends
    p = np.r_[gt.p_WB, [[1e3, 0, 0]]]
    q = np.r_[gt.q_WB_wxyz, [[1.0, 0, 0, 0]]]
    b = np.zeros((len(t_ext), 6))
    cov = np.full((len(t_ext), 15), 0.01)
    s = cell_series(seq, t_ext, p, q, b, cov, outage=(6.0, 1.0))
    assert len(s["t_s"]) == len(t)
    np.testing.assert_allclose(s["pos_err_m"], 0.0, atol=1e-9)   # the estimate is the GT
    np.testing.assert_allclose(s["pos_err_pre_m"], 0.0, atol=1e-9)
    np.testing.assert_allclose(s["b_gt"], np.c_[gt.b_g, gt.b_a])
    np.testing.assert_allclose(s["nees_pos"], 0.0, atol=1e-12)


# --- a new experiment, registered in one place -------------------------------------------

def _gyro_rate_cell(cell: Cell, cell_dir: Path, ctx: dict) -> dict:
    """The toy experiment's cell: the mean gyro rate |w| of the sequence, and |w| over time."""
    seq = load_sequence(ctx["sequences"][cell.sequence]["path"])
    w = np.linalg.norm(seq.imu.gyro_radps, axis=1)
    np.savez_compressed(cell_dir / SERIES, t_s=seconds(seq.imu.t_ns, seq.t0_ns), w=w)
    return {"w_mean": float(w.mean())}


def _gyro_rate_tables(rows: Rows) -> list[str]:
    return ["### mean gyro rate (rad/s)\n\n"
            + method_table(rows.sequences, ["raw"], ["|w|"],
                           lambda r, m, k: rows.values("w_mean", sequence=r))]


def _gyro_rate_figures(rows: Rows) -> list[Path]:
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot()
    for c, _ in rows.rows:
        s = rows.series(c)
        ax.plot(s["t_s"], s["w"], label=c.sequence)
    return figures.save(fig, rows.fig_dir / "gyro_rate")


@pytest.fixture
def gyro_rate_experiment():
    exp = register(Experiment(
        "gyro-rate", "mean gyro rate per sequence", ("simA", "simB"), (RAW_FIXED,),
        tables=_gyro_rate_tables, figures=_gyro_rate_figures, cell=_gyro_rate_cell,
        estimators=("imu",), runs_estimators=False, deterministic=True))
    yield exp
    del EXPERIMENTS[exp.name]


def test_a_registered_experiment_runs_and_reports(sim_root, gyro_rate_experiment, tmp_path,
                                                  capsys) -> None:
    """One ``register`` call is all a new experiment needs: the CLI offers it, the executor
    runs its cells, the report writes its tables and figures."""
    out = tmp_path / "gyro"
    assert main(["experiment", "gyro-rate", "--data", str(sim_root), "--out", str(out),
                 "--repeats", "3", "--workers", "1"]) == 0
    assert "2 cells done (0 cached), 0 failed" in capsys.readouterr().out
    rows = json.loads((out / "metrics.json").read_text())["cells"]
    assert [(r["cell"]["sequence"], r["cell"]["repeat"]) for r in rows] == [("simA", 0), ("simB", 0)]
    md = (out / "tables.md").read_text()
    assert md.startswith("# gyro-rate\n\nmean gyro rate per sequence")
    for name in ("simA", "simB"):
        w = np.linalg.norm(load_sequence(sim_root / name).imu.gyro_radps, axis=1).mean()
        assert f"| {name} | {w:.3f} |" in md
    png = out / "figures" / "gyro_rate.png"
    assert png.stat().st_size > 1000
    png.unlink()
    assert main(["report", str(out)]) == 0
    assert png.stat().st_size > 1000 and (out / "tables.md").read_text() == md
    with pytest.raises(ValueError, match="registered already"):
        register(gyro_rate_experiment)
