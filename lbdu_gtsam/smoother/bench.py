"""``lbdu bench smoother``: real-time factor of the fixed-lag smoother, Python vs
native IMU factors, in one run.

On one full EuRoC sequence (default V1_02, or ``--data``) with semi-synthetic
tracks, the smoother runs on the same problem and window with each IMU factor:
``combined`` (GTSAM's native ``CombinedImuFactor``, the reference), ``native``
(``ImuFactor`` + ``BetweenFactorConstantBias``), ``learned`` (the project's Python
``LearnedImuFactor`` + ``NeuralBiasFactor`` on the random-walk model, i.e. the
same math as ``native``) and, with ``--model``, the learned noise alone and the
learned bias ODE and noise.
It also measures what one IMU factor costs per Levenberg-Marquardt iteration as the
estimate grows (:func:`callback_cost`), Python against native.
Real-time factor = sequence span / smoother time, by the wall clock and by the
process's CPU time (GTSAM may use several threads; on a shared machine the wall
clock counts other jobs); ratios = time / combined's time, both ways.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from lbdu_gtsam.types import Sequence

DEFAULT_SEQUENCE = "V1_02_medium"


def _sequence(args: argparse.Namespace) -> Path:
    from lbdu_gtsam.errors import DataError
    root = args.data or os.environ.get("LBDU_DATA")
    if not root:
        raise DataError("--data", "give a EuRoC sequence folder (or set LBDU_DATA)")
    root = Path(root)
    for cand in (root / "euroc" / DEFAULT_SEQUENCE, root / DEFAULT_SEQUENCE):
        if cand.is_dir():
            return cand
    return root


def measure(seq: "Sequence", model_dir: Path | None) -> dict:
    """Smoother seconds, real-time factor and APE per IMU-factor variant."""
    from lbdu_gtsam.choices import ImuFactor
    from lbdu_gtsam.estimator import EstimationProblem
    from lbdu_gtsam.eval.metrics import evaluate
    from lbdu_gtsam.imu_model import bind
    from lbdu_gtsam.initial_state import from_ground_truth
    from lbdu_gtsam.options import EstimatorOptions
    from lbdu_gtsam.smoother.fixed_lag import run_smoother
    from lbdu_gtsam.smoother.graph import GraphOptions
    from lbdu_gtsam.types import GroundTruth
    from lbdu_gtsam.vision.synth import simulate_tracks

    tracks = simulate_tracks(seq, seed=0)
    variants = [("combined", "raw", "fixed"), ("native", "raw", "fixed"),
                ("learned", "raw", "fixed")]
    if model_dir is not None:   # the learned noise alone, then with the learned bias
        variants += [("learned", "raw", "learned"), ("learned", "learned", "learned")]
    rows = {}
    for imu_factor, bias, noise in variants:
        model = bind(seq.imu, model_dir, bias=bias, noise=noise, noise_params=seq.noise)
        x0 = from_ground_truth(seq, model)
        t0, cpu0 = time.perf_counter(), time.process_time()
        options = EstimatorOptions(smoother=GraphOptions(imu_factor=ImuFactor(imu_factor)))
        res = run_smoother(EstimationProblem(seq, model, tracks, x0, options))
        secs, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        span = res.span_s(x0.t_ns)
        traj = GroundTruth(res.t_ns, res.p_WB, res.q_WB_wxyz)
        ape = evaluate(traj, seq.gt).to_dict()["ape_m"]
        rows[f"{imu_factor} ({bias}/{noise})"] = {
            "seconds": secs, "cpu_s": cpu, "span_s": span, "realtime_factor": span / secs,
            "realtime_factor_cpu": span / cpu,
            "keyframes": len(res.t_ns), "resets": len(res.resets), "ape_m": ape}
    ref = rows["combined (raw/fixed)"]
    for r in rows.values():
        r["ratio_to_combined"] = r["seconds"] / ref["seconds"]
        r["ratio_to_combined_cpu"] = r["cpu_s"] / ref["cpu_s"]
    return {"sequence": seq.name, "model": str(model_dir) if model_dir else None, "rows": rows}


def callback_cost(seq: "Sequence", sizes: tuple[int, ...] = (50, 300, 600, 1200),
                  factors: int = 20, reps: int = 10) -> dict[int, dict[str, float]]:
    """CPU microseconds per IMU factor per Levenberg-Marquardt iteration, for the Python
    ``LearnedImuFactor`` and GTSAM's native ``ImuFactor`` on the same 0.2 s interval,
    in a graph of ``n`` variables (``sizes``; the others are points with priors).

    Each cost is the time of ``factors`` copies of the factor minus that of the graph
    without them: what a Python callback costs as the estimate grows, which is why
    the fixed-lag window keeps its variables few (smart factors, no landmark keys).
    """
    import gtsam
    from gtsam.symbol_shorthand import B, L, V, X

    from lbdu_gtsam.factors.interval import ImuInterval
    from lbdu_gtsam.factors.learned_imu import learned_imu_factor
    from lbdu_gtsam.imu_model import bind_raw

    t0 = int(seq.imu.t_ns[len(seq.imu) // 2])
    interval = ImuInterval(bind_raw(seq.imu, seq.noise), t0, t0 + 200_000_000, np.zeros(6))
    keys = (X(0), V(0), X(1), V(1), B(0))
    variants = {"python": learned_imu_factor(interval, *keys),
                "native": gtsam.ImuFactor(*keys, interval.pim)}
    out: dict[int, dict[str, float]] = {}
    for n in sizes:
        values, base = gtsam.Values(), gtsam.NonlinearFactorGraph()
        for key, val, prior in ((X(0), gtsam.Pose3(), gtsam.PriorFactorPose3),
                                (X(1), gtsam.Pose3(), gtsam.PriorFactorPose3),
                                (V(0), np.zeros(3), gtsam.PriorFactorVector),
                                (V(1), np.zeros(3), gtsam.PriorFactorVector),
                                (B(0), gtsam.imuBias.ConstantBias(), gtsam.PriorFactorConstantBias)):
            values.insert(key, val)
            dim = 3 if prior is gtsam.PriorFactorVector else 6
            base.add(prior(key, val, gtsam.noiseModel.Isotropic.Sigma(dim, 1.0)))
        for k in range(n - len(keys)):
            values.insert(L(k), np.zeros(3))
            base.add(gtsam.PriorFactorPoint3(L(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))

        def cpu_per_iteration(graph) -> float:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(1)
            c = time.process_time()
            for _ in range(reps):
                gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
            return (time.process_time() - c) / reps

        t_base = cpu_per_iteration(base)
        out[n] = {}
        for name, factor in variants.items():
            graph = gtsam.NonlinearFactorGraph(base)
            for _ in range(factors):
                graph.add(factor)
            out[n][name] = 1e6 * (cpu_per_iteration(graph) - t_base) / factors
    return out


def bench(args: argparse.Namespace) -> int:
    from lbdu_gtsam.io.asl import load_sequence

    seq = load_sequence(_sequence(args))
    out = measure(seq, Path(args.model) if args.model else None)
    out["callback_cost_us"] = callback_cost(seq)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"fixed-lag smoother on {out['sequence']} (semi-synthetic tracks, seed 0); "
          "targets: >= 5x real time, <= 1.5x combined")
    print(f"{'IMU factor':<28}{'seconds':>9}{'CPU s':>8}{'x real (wall)':>15}{'x real (CPU)':>14}"
          f"{'/ comb. wall':>13}{'/ comb. CPU':>12}{'APE m':>8}{'resets':>8}")
    for name, r in out["rows"].items():
        print(f"{name:<28}{r['seconds']:>9.1f}{r['cpu_s']:>8.1f}{r['realtime_factor']:>15.2f}"
              f"{r['realtime_factor_cpu']:>14.2f}{r['ratio_to_combined']:>13.2f}"
              f"{r['ratio_to_combined_cpu']:>12.2f}{r['ape_m']:>8.3f}"
              f"{r['resets']:>8d}")
    print("IMU factor cost per Levenberg-Marquardt iteration vs variables in the estimate "
          "(CPU us per factor)")
    print(f"{'variables':>10}{'python':>10}{'native':>10}{'python extra':>14}")
    for n, c in out["callback_cost_us"].items():
        print(f"{n:>10}{c['python']:>10.0f}{c['native']:>10.0f}{c['python'] - c['native']:>14.0f}")
    return 0
