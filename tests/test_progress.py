"""Progress bars: on stderr when it is a terminal, nothing at all otherwise."""

from __future__ import annotations

import io
import multiprocessing
import subprocess
import sys

import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.progress import progress
from lbdu_gtsam.sim.simulate import simulate


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=6.0, seed=2)
    return out


def test_off_a_terminal_the_helper_is_a_silent_pass_through(capsys):
    assert list(progress(range(30), "counting")) == list(range(30))
    out = capsys.readouterr()
    assert out.err == "" and out.out == ""


def test_on_a_terminal_the_named_bar_goes_to_stderr(monkeypatch, capsys):
    tty = FakeTty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert list(progress(range(30), "counting", unit="step")) == list(range(30))
    assert "counting" in tty.getvalue() and "/30" in tty.getvalue()
    assert capsys.readouterr().out == ""


def test_lbdu_run_shows_the_estimator_loop_only_on_a_terminal(sim_dir, tmp_path, monkeypatch,
                                                              capsys):
    argv = ["run", "--data", str(sim_dir), "--duration", "3", "--out"]
    assert main(argv + [str(tmp_path / "quiet")]) == 0
    assert "msckf: frames" not in capsys.readouterr().err
    tty = FakeTty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(argv + [str(tmp_path / "tty")]) == 0
    assert "msckf: frames" in tty.getvalue()


def test_a_redirected_lbdu_process_writes_no_bar(sim_dir, tmp_path):
    """The CI/log case end to end: stderr a pipe, so nothing but warnings may appear."""
    res = subprocess.run([sys.executable, "-m", "lbdu_gtsam", "run", "--data", str(sim_dir),
                          "--duration", "2", "--estimator", "smoother", "--out",
                          str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "keyframes" not in res.stderr and "\r" not in res.stderr


def _bar_in_worker(_: int) -> bool:
    sys.stderr = FakeTty()  # as if the worker's stderr were the shared terminal
    return not progress(range(3), "x").disable


def test_pool_workers_never_draw_over_the_parents_bar(monkeypatch):
    """``lbdu experiment`` runs cells in worker processes that share the terminal."""
    from concurrent.futures import ProcessPoolExecutor

    monkeypatch.setattr(sys, "stderr", FakeTty())
    assert progress(range(3), "x").disable is False  # the parent draws
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork")) as pool:
        assert list(pool.map(_bar_in_worker, [0])) == [False]
