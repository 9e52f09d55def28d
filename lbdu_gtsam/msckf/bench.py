"""``lbdu bench msckf``: real-time factor of the MSCKF, raw vs learned IMU model, in one run.

On one full EuRoC sequence (default V1_01, or ``--data``) with semi-synthetic
tracks, the filter runs twice on the same problem: random-walk bias + datasheet
noise, then the learned bias ODE + learned noise (``--model``; without one, an
untrained model of the default architecture, which costs the same to evaluate).
The measurement runs in a child process with the thread settings every ``lbdu``
command gets (:mod:`lbdu_gtsam.threads`: one thread unless the user set one), so
the numbers are what a user gets. Real-time factor = sequence span / filter time,
by the wall clock and by the process's CPU time (which other jobs on a shared
machine inflate much less than the wall clock).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from lbdu_gtsam.threads import user_threads

def _sequence(args: argparse.Namespace) -> Path:
    from lbdu_gtsam.errors import DataError
    root = Path(args.data or os.environ.get("LBDU_DATA", "")) if (args.data or
                                                                   os.environ.get("LBDU_DATA")) else None
    if root is None:
        raise DataError("--data", "give a EuRoC sequence folder (or set LBDU_DATA)")
    return root / "euroc" / "V1_01_easy" if (root / "euroc" / "V1_01_easy").is_dir() else root


def measure(seq_dir: Path, model_dir: Path | None) -> dict:
    """Run raw and learned on the same sequence and tracks; seconds per stage."""
    import time

    from lbdu_gtsam.estimator import EstimationProblem
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.initial_state import from_ground_truth
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.msckf.filter import run_msckf
    from lbdu_gtsam.vision.synth import simulate_tracks

    seq = load_sequence(seq_dir)
    tracks = simulate_tracks(seq, seed=0)
    if model_dir is None:
        import torch

        from lbdu_gtsam.models import ImuModel, ModelConfig
        torch.manual_seed(0)
        model, model_note = ImuModel(ModelConfig()), "untrained default architecture"
    else:
        model, model_note = model_dir, str(model_dir)
    rows = {}
    for name, bias, noise in (("raw", "raw", "fixed"), ("learned", "learned", "learned")):
        t0 = time.perf_counter()
        bound = bind(seq.imu, model, bias=bias, noise=noise, noise_params=seq.noise)
        t_bind = time.perf_counter() - t0
        x0 = from_ground_truth(seq, bound)
        cpu0 = time.process_time()
        res = run_msckf(EstimationProblem(seq, bound, tracks, x0))
        cpu = time.process_time() - cpu0
        span = res.span_s(x0.t_ns)
        t = res.timing_s
        rows[name] = {"span_s": span, "bind_s": t_bind, **t, "cpu_s": cpu,
                      "realtime_factor": span / t["total"], "realtime_factor_cpu": span / cpu,
                      "features_used": res.diagnostics["features_used"]}
    return {"sequence": seq.name, "model": model_note,
            "obs_per_frame": tracks.num_obs / max(tracks.num_frames, 1), "runs": rows}


def bench(args: argparse.Namespace) -> int:
    seq_dir = _sequence(args)
    cmd = [sys.executable, "-m", "lbdu_gtsam.msckf.bench", str(seq_dir)]
    if args.model:
        cmd.append(str(args.model))
    out = subprocess.run(cmd, env=dict(os.environ), capture_output=True, text=True)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        return out.returncode
    r = json.loads(out.stdout.strip().splitlines()[-1])
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    raw, lrn = r["runs"]["raw"], r["runs"]["learned"]
    threads = ", ".join(f"{k}={v}" for k, v in user_threads().items())
    print(f"MSCKF on {r['sequence']} ({raw['span_s']:.1f} s, {r['obs_per_frame']:.0f} obs/frame, "
          f"semi-synthetic tracks), threads {threads}; learned model: {r['model']}")
    print(f"{'stage [s]':<16}{'raw':>10}{'learned':>10}{'ratio':>8}")
    for k in ("propagation", "bias_model", "update", "total"):
        print(f"{k:<16}{raw[k]:>10.2f}{lrn[k]:>10.2f}{lrn[k] / raw[k]:>8.2f}")
    # Binding runs the noise net over the sequence once, before the filter.
    print(f"{'bind (once)':<16}{raw['bind_s']:>10.2f}{lrn['bind_s']:>10.2f}{'':>8}")
    print(f"{'CPU time':<16}{raw['cpu_s']:>10.2f}{lrn['cpu_s']:>10.2f}"
          f"{lrn['cpu_s'] / raw['cpu_s']:>8.2f}")
    for key, label in (("realtime_factor", "x real (wall)"), ("realtime_factor_cpu", "x real (CPU)")):
        print(f"{label:<16}{raw[key]:>9.1f}x{lrn[key]:>9.1f}x{lrn[key] / raw[key]:>8.2f}")
    print(f"learned adds {100 * (lrn['total'] / raw['total'] - 1):.0f}% filter wall time, "
          f"{100 * (lrn['cpu_s'] / raw['cpu_s'] - 1):.0f}% CPU time "
          "(targets: raw >= 20x real time, learned <= +30%)")
    return 0


if __name__ == "__main__":
    model_arg = Path(sys.argv[2]) if len(sys.argv) > 2 else None
    print(json.dumps(measure(Path(sys.argv[1]), model_arg)))
