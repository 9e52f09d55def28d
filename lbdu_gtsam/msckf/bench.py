"""``lbdu bench msckf``: real-time factor of the MSCKF, raw vs learned IMU model, and
``lbdu run`` against it, measured side by side in one run.

On one EuRoC sequence (default V1_01, or ``--data``; ``--duration S``: its first S
s) with semi-synthetic tracks, the filter runs on the problem ``lbdu run --estimator
msckf`` builds (:func:`lbdu_gtsam.runner.build_problem`, the same start, tracks and
end): random-walk bias + datasheet noise, the random-walk bias + learned noise (what
the learned noise alone costs), then the learned bias ODE + learned noise (``--model``;
without one, an untrained model of the default architecture, which costs the same to
evaluate). The measurement runs in a child process with the
thread settings every ``lbdu`` command gets (:mod:`lbdu_gtsam.threads`: one
thread unless the user set one), so the numbers are what a user gets.

Then, in the same run, the user's command itself: ``lbdu run --estimator msckf`` on
the same segment, started with the environment as the user gave it (no thread
variable unless the user set one), its filter time read from its ``timing.json``.
The two alternate ``--repeats`` times so that both see the same load; the table
gives medians. Real-time factor = estimated span / filter time, by the wall clock
and by the process's CPU time (which other jobs on a shared machine inflate much
less than the wall clock).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from lbdu_gtsam.threads import environment_as_given, user_threads


def _sequence(args: argparse.Namespace) -> Path:
    from lbdu_gtsam.errors import DataError
    given = args.data or os.environ.get("LBDU_DATA")
    if not given:
        raise DataError("--data", "give a EuRoC sequence folder (or set LBDU_DATA)")
    root = Path(given)
    return root / "euroc" / "V1_01_easy" if (root / "euroc" / "V1_01_easy").is_dir() else root


@dataclass
class FilterTiming:
    """One filter run: stage seconds (wall), CPU seconds, estimated span."""

    span_s: float
    bind_s: float
    propagation: float
    bias_model: float
    update: float
    total: float
    cpu_s: float
    features_used: int

    @property
    def realtime_factor(self) -> float:
        return self.span_s / self.total

    @property
    def realtime_factor_cpu(self) -> float:
        return self.span_s / self.cpu_s


def measure(seq_dir: Path, model_dir: Path | None, duration_s: float | None) -> dict:
    """Raw and learned filters on the problem ``lbdu run`` builds; seconds per stage."""
    from lbdu_gtsam.estimator import EstimationProblem
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.initial_state import from_ground_truth
    from lbdu_gtsam.msckf.filter import run_msckf
    from lbdu_gtsam.runner import RunConfig, build_problem

    problem, _ = build_problem(RunConfig(data=seq_dir, duration_s=duration_s))
    t0 = time.perf_counter()
    bind(problem.seq.imu, None, noise_params=problem.seq.noise)
    t_bind = time.perf_counter() - t0
    model, model_note = _learned_model(model_dir)
    rows = {"raw": asdict(_time_filter(run_msckf, problem, t_bind))}
    for name, bias in (("noise", "raw"), ("learned", "learned")):
        t0 = time.perf_counter()
        bound = bind(problem.seq.imu, model, bias=bias, noise="learned",
                     noise_params=problem.seq.noise)
        p = EstimationProblem(problem.seq, bound, problem.tracks,
                              from_ground_truth(problem.seq, bound), problem.options,
                              problem.end_ns, problem.imu_gaps)
        rows[name] = asdict(_time_filter(run_msckf, p, time.perf_counter() - t0))
    tracks = problem.tracks
    return {"sequence": problem.seq.name, "model": model_note,
            "obs_per_frame": tracks.num_obs / max(tracks.num_frames, 1), "runs": rows}


def _learned_model(model_dir: Path | None):
    if model_dir is not None:
        return model_dir, str(model_dir)
    import torch

    from lbdu_gtsam.models import ImuModel, ModelConfig
    torch.manual_seed(0)
    return ImuModel(ModelConfig()), "untrained default architecture"


def _time_filter(run_msckf, problem, bind_s: float) -> FilterTiming:
    from lbdu_gtsam.runner import frozen_heap

    with frozen_heap():   # as lbdu run runs its estimator
        cpu0 = time.process_time()
        res = run_msckf(problem)
        cpu = time.process_time() - cpu0
    t = res.timing_s
    return FilterTiming(res.span_s(problem.x0.t_ns), bind_s, t["propagation"], t["bias_model"],
                        t["update"], t["total"], cpu, int(res.diagnostics["features_used"]))


@dataclass
class UserRun:
    """``lbdu run --estimator msckf`` as a user starts it: whole-command wall and CPU
    seconds, and the filter's real-time factors from its ``timing.json``."""

    command_wall_s: float
    command_cpu_s: float
    span_s: float
    realtime_factor: float
    realtime_factor_cpu: float


def time_user_run(seq_dir: Path, duration_s: float | None) -> UserRun:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "lbdu_gtsam", "run", "--estimator", "msckf",
               "--data", str(seq_dir), "--out", tmp]
        if duration_s is not None:
            cmd += ["--duration", str(duration_s)]
        ru0 = os.times()
        t0 = time.perf_counter()
        out = subprocess.run(cmd, env=environment_as_given(), capture_output=True, text=True)
        wall = time.perf_counter() - t0
        ru1 = os.times()
        if out.returncode != 0:
            raise RuntimeError(f"lbdu run failed ({out.returncode}): {out.stderr.strip()}")
        timing = json.loads((Path(tmp) / "timing.json").read_text())
    cpu = (ru1.children_user - ru0.children_user) + (ru1.children_system - ru0.children_system)
    return UserRun(wall, cpu, timing["span_s"], timing["realtime_factor"],
                   timing["realtime_factor_cpu"])


def _bench_child(seq_dir: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "lbdu_gtsam.msckf.bench", str(seq_dir),
           json.dumps({"model": str(args.model) if args.model else None,
                       "duration_s": args.duration})]
    out = subprocess.run(cmd, env=dict(os.environ), capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"bench child failed ({out.returncode}): {out.stderr.strip()}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench(args: argparse.Namespace) -> int:
    seq_dir = _sequence(args)
    benches, users = [], []
    for _ in range(args.repeats or 3):
        benches.append(_bench_child(seq_dir, args))
        users.append(time_user_run(seq_dir, args.duration))
    if args.json:
        print(json.dumps({"bench": benches, "lbdu_run": [asdict(u) for u in users]}, indent=2))
        return 0
    _print_filter_table(benches)
    _print_user_run(benches, users)
    return 0


def _median_rows(benches: list[dict], name: str) -> dict:
    rows = [b["runs"][name] for b in benches]
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def _print_filter_table(benches: list[dict]) -> None:
    r = benches[0]
    raw, noi, lrn = (_median_rows(benches, k) for k in ("raw", "noise", "learned"))
    threads = ", ".join(f"{k}={v}" for k, v in user_threads().items()) or "none set (1 thread)"
    print(f"MSCKF on {r['sequence']} ({raw['span_s']:.1f} s, {r['obs_per_frame']:.0f} obs/frame, "
          f"semi-synthetic tracks), thread variables {threads}; learned model: {r['model']}; "
          f"medians of {len(benches)} run(s)")
    print(f"{'stage [s]':<16}{'raw':>10}{'+noise':>10}{'ratio':>8}{'learned':>10}{'ratio':>8}")
    for k in ("propagation", "bias_model", "update", "total"):
        print(f"{k:<16}{raw[k]:>10.2f}{noi[k]:>10.2f}{noi[k] / raw[k]:>8.2f}"
              f"{lrn[k]:>10.2f}{lrn[k] / raw[k]:>8.2f}")
    # Binding runs the noise net over the sequence once, before the filter.
    print(f"{'bind (once)':<16}{raw['bind_s']:>10.2f}{noi['bind_s']:>10.2f}{'':>8}"
          f"{lrn['bind_s']:>10.2f}")
    print(f"{'CPU time':<16}{raw['cpu_s']:>10.2f}{noi['cpu_s']:>10.2f}"
          f"{noi['cpu_s'] / raw['cpu_s']:>8.2f}{lrn['cpu_s']:>10.2f}"
          f"{lrn['cpu_s'] / raw['cpu_s']:>8.2f}")
    r_t, n_t, l_t = FilterTiming(**raw), FilterTiming(**noi), FilterTiming(**lrn)
    for label, f in (("x real (wall)", lambda t: t.realtime_factor),
                     ("x real (CPU)", lambda t: t.realtime_factor_cpu)):
        print(f"{label:<16}{f(r_t):>9.1f}x{f(n_t):>9.1f}x{f(n_t) / f(r_t):>8.2f}"
              f"{f(l_t):>9.1f}x{f(l_t) / f(r_t):>8.2f}")
    for what, row, target in (("the learned noise", noi, 15), ("learned bias + noise", lrn, 30)):
        print(f"{what} adds {100 * (row['total'] / raw['total'] - 1):.0f}% filter wall time, "
              f"{100 * (row['cpu_s'] / raw['cpu_s'] - 1):.0f}% CPU time (target <= +{target}%)")
    print("target: raw >= 20x real time")


def _print_user_run(benches: list[dict], users: list[UserRun]) -> None:
    """The user's ``lbdu run`` against the bench's raw filter, run by run and in median."""
    print("lbdu run --estimator msckf on the same segment, environment as given "
          "(alternating with the bench):")
    print(f"{'run':<6}{'bench x (wall)':>15}{'lbdu run x':>12}{'ratio':>7}"
          f"{'bench x (CPU)':>15}{'lbdu run x':>12}{'ratio':>7}{'command [s]':>13}")
    pairs = [(FilterTiming(**b["runs"]["raw"]), u) for b, u in zip(benches, users)]
    for i, (f, u) in enumerate(pairs, 1):
        print(f"{i:<6}{f.realtime_factor:>14.1f}x{u.realtime_factor:>11.1f}x"
              f"{u.realtime_factor / f.realtime_factor:>7.2f}{f.realtime_factor_cpu:>14.1f}x"
              f"{u.realtime_factor_cpu:>11.1f}x{u.realtime_factor_cpu / f.realtime_factor_cpu:>7.2f}"
              f"{u.command_wall_s:>13.1f}")
    wall = statistics.median(u.realtime_factor / f.realtime_factor for f, u in pairs)
    cpu = statistics.median(u.realtime_factor_cpu / f.realtime_factor_cpu for f, u in pairs)
    print(f"lbdu run / bench, median: {wall:.2f} by wall, {cpu:.2f} by CPU (target 0.8-1.2)")


if __name__ == "__main__":
    opts = json.loads(sys.argv[2])
    model_arg = Path(opts["model"]) if opts["model"] else None
    print(json.dumps(measure(Path(sys.argv[1]), model_arg, opts["duration_s"])))
