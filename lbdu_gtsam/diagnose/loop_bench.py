"""``lbdu bench loop``: undeclared effects through the whole loop, on real data, with a
learned model (the slow check of issue 14; not in CI).

Each planted case copies the raw IMU of one EuRoC test sequence (``--data``, cropped
to ``--duration`` s from its start, which EuRoC spends at rest) and plants one effect
with :mod:`lbdu_gtsam.effects`, declared nowhere: a 1 % gyro scale, a 5 ms IMU time
offset, a 1e-3 rad/s per m/s^2 g-sensitivity. For each case (and the unplanted copy,
the negative control):

1. diagnose under the learned model M (``--model``), the fix fitted on the first
   half, as ``lbdu diagnose --model M`` without ``--train``;
2. write M2 = M + the accepted fix (:func:`lbdu_gtsam.diagnose.fold.write_model`);
3. run the MSCKF and the smoother on the held-out second half (started there from
   the ground truth) under M and under M2
   (:func:`lbdu_gtsam.diagnose.loop.vio_before_after`), on the simulated tracks of each
   of ``--repeats`` seeds, each seed's tracks the same for every run.

Pass criteria: the planted effect ranked first; its estimate, less the same
estimate on the unplanted copy (the data's own effects under M), within 20 % of the
planted size on every axis; each estimator's APE under M2 on the planted copy
within 10 % of its APE under M on the unplanted copy. Negative control: M2 fitted on
the unplanted copy changes each estimator's APE by less than 5 %. The APE criteria
are on the median over the seeds of the paired ratio (the same seed's tracks on both
sides): on V1_01's second half one seed's MSCKF APE under M alone ranges from 0.06 to
0.13 m between seeds, so one seed cannot tell a 5 % change.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.types import Sequence

PLANTS: tuple[tuple[str, float], ...] = (("gyro_scale", 0.01), ("imu_time_offset", 0.005),
                                         ("gyro_g_sensitivity", 1e-3))
ESTIMATORS = ("msckf", "smoother")
SIZE_TOL, APE_BACK_TOL, CONTROL_TOL = 0.20, 0.10, 0.05
SEEDS = 5  # default vision seeds (module doc)


@dataclass(frozen=True)
class CaseResult:
    """One planted case (``effect`` None: the control)."""

    effect: str | None
    planted: float
    ranked_first: str
    planted_rank: int                  # 1-based rank of the planted effect (0: control)
    size_axes: tuple[float, ...]       # planted part of the estimate, per axis
    accepted: tuple[str, ...]
    ape_m: dict[str, tuple[float, ...]]   # under M on this copy, per seed
    ape_m2: dict[str, tuple[float, ...]]  # under M2 on this copy, per seed


def median_ratio(num: tuple[float, ...], den: tuple[float, ...]) -> float:
    """Median over seeds of the paired ratio ``num / den``, less one."""
    return float(np.median(np.asarray(num) / np.asarray(den))) - 1.0


def plant(seq: Sequence, name: str | None, value: float) -> Sequence:
    from lbdu_gtsam.effects import EFFECTS

    if name is None:
        return seq
    return dataclasses.replace(seq, imu=EFFECTS[name]().apply(seq.imu, value))


def crop(seq: Sequence, seconds: float | None) -> Sequence:
    if seconds is None:
        return seq
    n = int(np.searchsorted(seq.imu.t_ns, seq.imu.t_ns[0] + int(seconds * 1e9)))
    return dataclasses.replace(seq, imu=seq.imu.slice(0, n))


def _estimate(doc: dict, name: str) -> np.ndarray:
    row = next(r for r in doc["ranked_effects"] if r["name"] == name)
    return np.array([a["estimate"] for a in row["axes"]])


def run_case(seq: Sequence, name: str | None, value: float, m_dir: Path, work: Path,
             vos: list, control_doc: dict | None) -> tuple[CaseResult, dict]:
    """Diagnose, fold and rerun the estimators on one planted copy of ``seq``, once per
    vision options of ``vos`` (one per seed)."""
    from lbdu_gtsam.diagnose import fold, loop, pipeline
    from lbdu_gtsam.diagnose.bindings import ModelBinding

    s = plant(seq, name, value)
    binding = ModelBinding(m_dir, "learned", [s])
    d = pipeline.diagnose_raw([s], None, pipeline.Options(), binding, "learned")
    m2 = fold.write_model(m_dir, work / f"m2_{name or 'control'}", d.fix)
    split = pipeline._split([s], None)
    runs = [e for vo in vos for q, t in split.held_out
            for e in loop.vio_before_after(q, vo, m_dir, m2, t)]
    ape = {side: {est: tuple(e[side]["metrics"].get("ape_m", float("nan")) for e in runs
                             if e["estimator"] == est) for est in ESTIMATORS}
           for side in ("before", "after")}
    size: tuple[float, ...] = ()
    if name is not None and control_doc is not None:
        size = tuple((_estimate(d.json, name) - _estimate(control_doc, name)).tolist())
    ranked = [r["name"] for r in d.json["ranked_effects"]]
    first = ranked[0] if ranked else "none"
    rank = ranked.index(name) + 1 if name in ranked else 0
    return CaseResult(name, value, first, rank, size, tuple(d.json["accepted"]), ape["before"],
                      ape["after"]), d.json


def table(control: CaseResult, cases: list[CaseResult]) -> tuple[list[str], bool]:
    """The pass/fail table (markdown) and whether every criterion passed."""
    out = ["| case | ranked first (planted's rank) | size (planted part, per axis) | rel. error | "
           + " | ".join(f"{e} APE m, median over seeds: M clean / M planted / M2 planted "
                        "(median paired change vs M clean; vs M2 clean)" for e in ESTIMATORS)
           + " | pass |", "|---|---|---|---|" + "---|" * len(ESTIMATORS) + "---|"]
    rows = [_case_row(c, control) for c in cases] + [_control_row(control)]
    return out + [r for r, _ in rows], all(ok for _, ok in rows)


def _case_row(c: CaseResult, control: CaseResult) -> tuple[str, bool]:
    """One planted case: ranked first, sized within SIZE_TOL, M2's APE back near M clean."""
    rel = max(abs(v / c.planted - 1.0) for v in c.size_axes)
    back = [median_ratio(c.ape_m2[e], control.ape_m[e]) for e in ESTIMATORS]
    checks = [c.ranked_first == c.effect, rel <= SIZE_TOL,
              all(abs(b) <= APE_BACK_TOL for b in back)]
    vs_loop = [median_ratio(c.ape_m2[e], control.ape_m2[e]) for e in ESTIMATORS]
    cells = [f"{np.median(control.ape_m[e]):.4f} / {np.median(c.ape_m[e]):.4f} / "
             f"{np.median(c.ape_m2[e]):.4f} ({100 * b:+.1f} %; {100 * x:+.1f} %)"
             for e, b, x in zip(ESTIMATORS, back, vs_loop)]
    verdict = ["PASS" if ok else "FAIL" for ok in checks]
    row = (f"| {c.effect}={c.planted:g} | {c.ranked_first} ({c.planted_rank}) {verdict[0]} | "
           + ", ".join(f"{v:.4g}" for v in c.size_axes)
           + f" | {100 * rel:.1f} % {verdict[1]} | " + " | ".join(cells) + f" {verdict[2]} | "
           + ("PASS" if all(checks) else "FAIL") + " |")
    return row, all(checks)


def _control_row(control: CaseResult) -> tuple[str, bool]:
    """The negative control: M2 of the unplanted data changes its APE by < CONTROL_TOL."""
    change = [median_ratio(control.ape_m2[e], control.ape_m[e]) for e in ESTIMATORS]
    ok = all(abs(x) < CONTROL_TOL for x in change)
    row = (f"| control (unplanted; accepted: {', '.join(control.accepted) or 'none'}) | "
           f"{control.ranked_first} | – | – | "
           + " | ".join(f"{np.median(control.ape_m[e]):.4f} / – / "
                        f"{np.median(control.ape_m2[e]):.4f} ({100 * x:+.1f} %)"
                        for e, x in zip(ESTIMATORS, change))
           + f" | {'PASS' if ok else 'FAIL'} |")
    return row, ok


def bench_loop(args: argparse.Namespace) -> int:
    """The bench (module doc); prints the table, exits 1 when a criterion fails."""
    from lbdu_gtsam.diagnose.innovations import VisionOptions
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.io.asl import load_sequence

    data = args.data or os.environ.get("LBDU_DATA")
    if not data or not args.model:
        raise DataError("lbdu bench loop", "needs --data (a EuRoC test sequence folder) and "
                        "--model (a learned EuRoC model directory)")
    seq = crop(load_sequence(data), args.duration)
    seeds = args.repeats or SEEDS
    vos = [VisionOptions("simulate", ESTIMATORS, seed=k) for k in range(seeds)]
    with tempfile.TemporaryDirectory(prefix="lbdu-loop-") as work:
        control, control_doc = run_case(seq, None, 0.0, Path(args.model), Path(work), vos, None)
        cases = [run_case(seq, n, v, Path(args.model), Path(work), vos, control_doc)[0]
                 for n, v in PLANTS]
    lines, ok = table(control, cases)
    header = [f"lbdu bench loop: {seq.name}, first {len(seq.imu) / seq.imu.rate_hz:.0f} s, "
              f"model {args.model}; fix fitted on the first half, estimators on the second "
              f"(simulated tracks, seeds 0-{seeds - 1})", ""]
    if args.json:
        print(json.dumps({"control": dataclasses.asdict(control),
                          "cases": [dataclasses.asdict(c) for c in cases], "pass": ok}, indent=2))
    else:
        print("\n".join(header + lines))
    return 0 if ok else 1
