"""Results are never overwritten silently, never half-written, never from an absurd option:
``--out``/``--overwrite``, the experiment lock, atomic writes (a full disk in ``lbdu
convert``), ``lbdu report`` on a broken run directory, the numeric option types (issue 16)."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval.experiments import EXPERIMENTS, plan
from lbdu_gtsam.eval.grid import dumps
from lbdu_gtsam.eval.experiments import write_report
from lbdu_gtsam.io.tum import read_tum
from lbdu_gtsam.sim.simulate import simulate


def one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err
    return err


def tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=6.0, seed=3)
    return out


# --- lbdu run --out ---------------------------------------------------------------------

def test_run_refuses_a_non_empty_out_and_overwrite_empties_it(sim_dir, tmp_path, capsys):
    out = tmp_path / "run"
    base = ["run", "--data", str(sim_dir), "--duration", "3", "--out", str(out)]
    assert main(base) == 0
    first = (out / "trajectory.tum").read_text()
    capsys.readouterr()
    # A second run, here another estimator, is refused and leaves the first run's files.
    assert main(base + ["--estimator", "smoother"]) == 2
    one_line_error(capsys, str(out), "not empty", "--overwrite")
    assert (out / "trajectory.tum").read_text() == first
    assert not (out / "trajectory_smoothed.tum").exists()
    # --overwrite empties the folder first: nothing of the MSCKF run (or stray files) stays.
    (out / "notes.txt").write_text("left by someone")
    (out / "sub").mkdir()
    assert main(base + ["--estimator", "smoother", "--overwrite"]) == 0
    names = set(tree(out))
    assert "notes.txt" not in names and "sub" not in names
    assert {"trajectory.tum", "trajectory_smoothed.tum", "metrics.json", "run.json"} <= names
    assert json.loads((out / "run.json").read_text())["config"]["estimator"] == "smoother"
    assert len(read_tum(out / "trajectory.tum")) > 0
    assert not [n for n in names if ".tmp" in n]          # no temporary left behind


def test_run_out_that_is_a_file_is_a_one_line_error(sim_dir, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep me")
    assert main(["run", "--data", str(sim_dir), "--duration", "3", "--out", str(f)]) == 2
    one_line_error(capsys, str(f), "not a folder")
    assert f.read_text() == "keep me"


def test_overwrite_never_empties_a_folder_holding_the_input(sim_dir, capsys):
    # --out the data's parent: emptying it would delete the sequence itself.
    before = tree(sim_dir)
    assert main(["run", "--data", str(sim_dir), "--duration", "3", "--out", str(sim_dir.parent),
                 "--overwrite"]) == 2
    one_line_error(capsys, "refusing")
    assert tree(sim_dir) == before
    # Nor one holding the track file the run reads.
    out = sim_dir.parent / "run_with_tracks"
    out.mkdir()
    (out / "tracks.npz").write_bytes(b"tracks")
    assert main(["run", "--data", str(sim_dir), "--vision", f"tracks:{out / 'tracks.npz'}",
                 "--out", str(out), "--overwrite"]) == 2
    one_line_error(capsys, "refusing")
    assert (out / "tracks.npz").read_bytes() == b"tracks"


@pytest.mark.parametrize("argv", [
    ["diagnose", "--data", "SEQ"],
    ["demo"],
    ["train", "--data", "SEQ", "--dataset", "euroc"],
], ids=["diagnose", "demo", "train"])
def test_other_result_folders_are_refused_when_not_empty(argv, sim_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.md").write_text("an earlier result")
    argv = [str(sim_dir) if a == "SEQ" else a for a in argv] + ["--out", str(out)]
    assert main(argv) == 2
    one_line_error(capsys, str(out), "not empty", "--overwrite")
    assert (out / "report.md").read_text() == "an earlier result"


def test_train_resume_keeps_the_folder_and_excludes_overwrite(sim_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"earlier")
    base = ["train", "--data", str(sim_dir), "--dataset", "euroc", "--out", str(out)]
    assert main(base + ["--resume", "--overwrite"]) == 2
    one_line_error(capsys, "choose one")
    # --resume goes on to the data (here no EuRoC train split: a clean error), folder intact.
    assert main(base + ["--resume"]) == 2
    one_line_error(capsys, "split needs")
    assert (out / "checkpoint.pt").read_bytes() == b"earlier"


# --- lbdu experiment: lock and resume ------------------------------------------------------

def test_a_second_experiment_on_a_locked_out_fails_at_once(sim_dir, tmp_path, capsys):

    out = tmp_path / "exp"
    out.mkdir()
    # Another process holds the folder's lock, as a running `lbdu experiment` does.
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys; f = open(sys.argv[1], 'a+'); "
         "fcntl.flock(f, fcntl.LOCK_EX); f.write('4242'); f.flush(); print('held', flush=True); "
         "sys.stdin.read()", str(out / ".lock")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        argv = ["experiment", "filter-vs-smoother", "--data", str(sim_dir.parent),
                "--sequences", sim_dir.name, "--estimators", "msckf", "--repeats", "1",
                "--duration", "2", "--out", str(out)]
        assert main(argv) == 2
        one_line_error(capsys, str(out), "another `lbdu experiment`", "4242")
        assert tree(out) == [".lock"]                     # nothing was run or written
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)


def test_experiment_refuses_a_foreign_non_empty_out(sim_dir, tmp_path, capsys):
    out = tmp_path / "exp"
    out.mkdir()
    (out / "thesis.tex").write_text("not an experiment")
    argv = ["experiment", "filter-vs-smoother", "--data", str(sim_dir.parent), "--sequences",
            sim_dir.name, "--out", str(out)]
    assert main(argv) == 2
    one_line_error(capsys, "not empty", "--overwrite")
    assert (out / "thesis.tex").read_text() == "not an experiment"


# --- atomic writes ----------------------------------------------------------------------

def test_atomic_path_replaces_whole_or_leaves_the_old_file(tmp_path):
    from lbdu_gtsam.io.atomic import atomic_path, write_text

    target = tmp_path / "metrics.json"
    write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old" and tree(tmp_path) == ["metrics.json"]
    with atomic_path(target) as tmp:
        tmp.write_text("new")
        assert target.read_text() == "old"                # not visible before the rename
    assert target.read_text() == "new" and tree(tmp_path) == ["metrics.json"]
    # np.save keeps the name it is given (the suffix matters to it).
    with atomic_path(tmp_path / "a.npy") as tmp:
        np.save(tmp, np.arange(3))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.arange(3))


def test_atomic_path_turns_a_full_disk_into_a_one_line_data_error(tmp_path):
    from lbdu_gtsam.io.atomic import atomic_path

    target = tmp_path / "trajectory.tum"
    with pytest.raises(DataError, match=r"trajectory.tum: cannot write \(No space left"):
        with atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert tree(tmp_path) == []


@pytest.mark.parametrize("to, name", [("ros1", "v.bag"), ("ros2", "v_sqlite"),
                                      ("ros2-mcap", "v_mcap")])
def test_convert_on_a_full_disk_leaves_no_partial_bag(euroc_root, tmp_path, monkeypatch, capsys,
                                                      to, name):
    from lbdu_gtsam.io import rosbag

    serialize = rosbag._MsgFactory.serialize
    calls = []

    def failing(self, msg):
        calls.append(1)
        if len(calls) > 150:                               # after some messages were written
            raise OSError(errno.ENOSPC, "No space left on device")
        return serialize(self, msg)

    monkeypatch.setattr(rosbag._MsgFactory, "serialize", failing)
    out = tmp_path / name
    assert main(["convert", str(euroc_root / "MH_04_difficult"), "--to", to, "--duration", "2",
                 "--out", str(out)]) == 2
    one_line_error(capsys, str(out), "No space left on device", "nothing was written")
    assert len(calls) > 150
    assert tree(tmp_path) == []                            # no bag, no temporary


# --- lbdu report on a broken run directory -------------------------------------------------

@pytest.fixture()
def openloop_run(tmp_path) -> Path:
    """An open-loop run directory as `lbdu experiment` writes it (config, metrics, series)."""
    seqs = {"V1_01_easy": {"path": "x", "dataset": "euroc"},
            "MH_04_difficult": {"path": "y", "dataset": "euroc"}}
    cells = plan(EXPERIMENTS["open-loop"], seqs, ["integrate"], repeats=1)
    t = np.linspace(0.0, 10.0, 50)
    rows = []
    for i, c in enumerate(cells):
        rows.append({"cell": c.to_json(), "metrics": {"aoe_mean_deg": 1.0 + i,
                                                      "aoe_max_deg": 2.0 + i}})
        d = tmp_path / "cells" / c.key
        d.mkdir(parents=True)
        np.savez_compressed(d / "series.npz", t_s=t, aoe_deg=(1 + i) * t / 10,
                            pos_err_m=(1 + i) * t ** 2)
    config = {"experiment": "open-loop", "data": "d", "sequences": seqs,
              "estimators": ["integrate"], "repeats": 1, "models": {},
              "git": {"commit": None, "dirty": None}, "cells": [c.key for c in cells]}
    (tmp_path / "config.json").write_text(dumps(config))
    (tmp_path / "metrics.json").write_text(dumps({"cells": rows, "failed": []}))
    return tmp_path


def test_report_on_a_truncated_series_names_the_file_and_keeps_the_figures(openloop_run, capsys):
    assert main(["report", str(openloop_run)]) == 0
    figs = tree(openloop_run / "figures")
    assert "openloop_V1_01.png" in figs and "openloop_MH_04.pdf" in figs
    capsys.readouterr()
    series = next((openloop_run / "cells").glob("*V1_01*")) / "series.npz"
    series.write_bytes(series.read_bytes()[: series.stat().st_size // 2])
    assert main(["report", str(openloop_run)]) == 2
    one_line_error(capsys, str(series), "unreadable")
    assert tree(openloop_run / "figures") == figs          # the earlier figures, untouched
    assert not [p for p in openloop_run.iterdir() if ".tmp" in p.name]


def test_report_with_a_missing_series_removes_the_stale_figures_and_fails(openloop_run, capsys):
    assert main(["report", str(openloop_run)]) == 0
    capsys.readouterr()
    for s in (openloop_run / "cells").glob("*V1_01*/series.npz"):
        s.unlink()
    missing = sorted((openloop_run / "cells").glob("*V1_01*"))
    assert main(["report", str(openloop_run)]) == 2
    one_line_error(capsys, str(missing[0] / "series.npz"), f"{len(missing)} finished cells")
    figs = tree(openloop_run / "figures")
    # MH_04 redrawn; V1_01's figure, which only the missing series could draw, is gone.
    assert "openloop_MH_04.png" in figs
    assert not [f for f in figs if "V1_01" in f]
    assert "V1_01" in (openloop_run / "tables.md").read_text()   # the table is metrics.json's
    with pytest.raises(DataError, match="series.npz: not found"):
        write_report(openloop_run)


# --- numeric options --------------------------------------------------------------------

BAD_OPTIONS = [
    (["run", "--data", "nowhere", "--out", "o", "--duration", "nan"], "--duration"),
    (["run", "--data", "nowhere", "--out", "o", "--duration", "-1"], "--duration"),
    (["run", "--data", "nowhere", "--out", "o", "--duration", "inf"], "--duration"),
    (["run", "--data", "nowhere", "--out", "o", "--window", "0"], "--window"),
    (["run", "--data", "nowhere", "--out", "o", "--seed", "-1"], "--seed"),
    (["experiment", "nominal", "--data", "nowhere", "--out", "o", "--workers", "0"], "--workers"),
    (["experiment", "nominal", "--data", "nowhere", "--out", "o", "--duration", "nan"],
     "--duration"),
    (["diagnose", "--data", "nowhere", "--out", "o", "--window", "0"], "--window"),
    (["diagnose", "--data", "nowhere", "--out", "o", "--alpha", "2"], "--alpha"),
    (["convert", "nowhere", "--to", "ros1", "--out", "o.bag", "--start", "inf"], "--start"),
    (["eval", "a.tum", "b.tum", "--delta", "nan"], "--delta"),
    (["demo", "--out", "o", "--threads", "0"], "--threads"),
    (["train", "--data", "nowhere", "--dataset", "euroc", "--out", "o", "--threads", "0"],
     "--threads"),
    (["simulate", "--out", "o", "--duration", "-5"], "--duration"),
    (["features", "simulate", "--data", "nowhere", "--seed", "0", "--out", "o.npz",
      "--outlier-fraction", "1.5"], "--outlier-fraction"),
]


@pytest.mark.parametrize("argv, flag", BAD_OPTIONS, ids=[" ".join(a[:1] + a[-2:])
                                                        for a, _ in BAD_OPTIONS])
def test_bad_numbers_are_refused_before_any_work(argv, flag, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"lbdu {argv[0]}") and f"argument {flag}:" in last, last
    assert tree(tmp_path) == []                            # nothing created


def test_the_option_types_accept_what_they_should():
    import argparse

    from lbdu_gtsam.cli import args

    assert args.positive_float("0.5") == 0.5 and args.nonneg_float("0") == 0.0
    assert args.positive_int("3") == 3 and args.nonneg_int("0") == 0
    assert args.fraction("1") == 1.0 and args.probability("0.01") == 0.01
    for f, bad in ((args.positive_float, "0"), (args.positive_float, "1e999"),
                   (args.nonneg_float, "-0.1"), (args.nonneg_float, "NaN"),
                   (args.positive_int, "2.5"), (args.fraction, "-inf"),
                   (args.probability, "1")):
        with pytest.raises(argparse.ArgumentTypeError):
            f(bad)
