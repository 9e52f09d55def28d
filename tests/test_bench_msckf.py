"""``lbdu bench msckf`` times the same segment as the user's ``lbdu run``, and starts
that run with the environment the user gave (not the default this process applied)."""

import json

import pytest

from lbdu_gtsam import threads
from lbdu_gtsam.cli import main
from lbdu_gtsam.sim.simulate import simulate


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=4.0, seed=3)
    return out


def test_environment_as_given_drops_only_the_applied_default(monkeypatch):
    for k in threads.THREAD_VARS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(threads, "_given", None)
    threads.configure_threads()
    assert all(threads.os.environ[k] == "1" for k in threads.THREAD_VARS)
    env = threads.environment_as_given()
    assert not set(threads.THREAD_VARS) & set(env) and env["PATH"] == threads.os.environ["PATH"]

    for k in threads.THREAD_VARS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    monkeypatch.setattr(threads, "_given", None)
    threads.configure_threads()
    assert threads.environment_as_given()["OPENBLAS_NUM_THREADS"] == "2"
    assert threads.user_threads() == {"OPENBLAS_NUM_THREADS": "2"}


def test_bench_msckf_times_lbdu_run_on_the_same_segment(sim_dir, capsys):
    assert main(["bench", "msckf", "--data", str(sim_dir), "--duration", "2",
                 "--repeats", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    bench, user = r["bench"][0]["runs"]["raw"], r["lbdu_run"][0]
    # Same start, same end: the filter estimated the same span in both processes.
    assert abs(bench["span_s"] - user["span_s"]) < 1e-9 and 1.5 < user["span_s"] <= 2.0
    assert user["realtime_factor"] > 0 and user["command_wall_s"] > 0
    assert r["bench"][0]["runs"]["learned"]["span_s"] == bench["span_s"]
    assert r["bench"][0]["runs"]["noise"]["span_s"] == bench["span_s"]   # learned noise alone


def test_bench_msckf_table_names_the_learned_noise_row(sim_dir, capsys):
    assert main(["bench", "msckf", "--data", str(sim_dir), "--duration", "2",
                 "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "the learned noise adds" in out and "learned bias + noise adds" in out
