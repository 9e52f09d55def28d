"""``lbdu demo``: the toolkit end to end, in minutes, with no download.

1. Data: small simulated train and test sets (``lbdu_gtsam.sim``), or a real
   EuRoC / TUM-VI root with ``--data`` (its train and test splits).
2. Train the learned IMU models, all three stages (the ``cpu-quick`` preset; a
   shorter schedule with ``--quick``).
3. Run the MSCKF and the fixed-lag smoother, each with Raw+Fixed and
   Learned+Learned, on one test sequence with a 10 s visual outage.
4. Diagnose a sequence that carries an effect nobody declared (a +1 % gyro scale
   planted into the test IMU), and fit the fix.
5. Print a compact table; write plots and ``report.md`` under ``--out``.

Each step is named on stderr as it starts (:data:`STEPS`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.io.atomic import write_text
from lbdu_gtsam.types import Sequence

ESTIMATORS = ("msckf", "smoother")
MODES = (("raw", "fixed"), ("learned", "learned"))
PLANTED_EFFECT = ("gyro_scale", 0.01)  # +1 %: realistic for a MEMS gyro, and detectable


@dataclass(frozen=True)
class DemoPlan:
    """Sizes of one demo run. Times in s."""

    train_seeds: tuple[int, ...]
    train_s: float
    test_s: float
    outage_start_s: float
    outage_s: float
    epochs: int | None  # None: the preset's own schedule


FULL = DemoPlan(train_seeds=(1, 2, 3), train_s=90.0, test_s=70.0, outage_start_s=30.0,
                outage_s=10.0, epochs=None)
# CI's smoke run of every step: one short training sequence, one epoch per stage.
QUICK = DemoPlan(train_seeds=(1,), train_s=30.0, test_s=30.0, outage_start_s=10.0,
                 outage_s=10.0, epochs=1)


def _simulated(out: Path, plan: DemoPlan) -> tuple[list[Sequence], Sequence]:
    from lbdu_gtsam.sim import simulate

    train = [simulate(out / f"train_{s}", "euroc-like", plan.train_s, seed=s)
             for s in plan.train_seeds]
    test = simulate(out / "test", "euroc-like", plan.test_s, seed=100)
    return train, test


def _real(data: Path) -> tuple[list[Sequence], Sequence, str]:
    from lbdu_gtsam.cli.train import find_split
    from lbdu_gtsam.io.asl import detect_dataset, find_sequences, load_sequence

    dataset = next((detect_dataset(p) for p in find_sequences(data)
                    if detect_dataset(p) in ("euroc", "tumvi")), None)
    if dataset is None:
        from lbdu_gtsam.errors import DataError
        raise DataError(data, "no EuRoC or TUM-VI sequence found below (expected the "
                        "dataset root holding the train and test split folders)")
    train = [load_sequence(p) for p in find_split(data, dataset, "train")]
    test = load_sequence(find_split(data, dataset, "test")[0])
    return train, test, dataset


def _with_effect(seq: Sequence) -> Sequence:
    """``seq`` with the planted effect in its IMU, declared nowhere (the diagnosis must find it)."""
    from lbdu_gtsam.effects import EFFECTS

    name, value = PLANTED_EFFECT
    R_WB = seq.gt.interpolate(seq.imu.t_ns, strict=False).R_WB if seq.gt is not None else None
    imu = EFFECTS[name]().apply(seq.imu, value, R_WB)
    return dataclasses.replace(seq, imu=imu, name=f"{seq.name}+undeclared")


STEPS = ("make the data", "train the learned IMU models",
         "run the filter and the smoother through the outage",
         "diagnose an undeclared IMU effect", "write the figures and report.md")


def run_demo(out: Path, data: Path | None = None, quick: bool = False,
             progress: bool = True) -> dict:
    """Run every step, naming each on stderr; returns the summary that ``report.md`` shows.
    ``progress``: the training's bars (on a terminal only)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plan = QUICK if quick else FULL
    clock: dict[str, float] = {}
    with _step(1, clock, "data_s"):
        train_seqs, test, dataset = _data(out, data, plan)
    with _step(2, clock, "train_s"):
        model_dir = _train(out / "model", train_seqs, dataset, data, plan, progress)
    outage = (plan.outage_start_s, plan.outage_s)
    with _step(3, clock, "estimators_s"):
        runs, series = _estimators(out / "runs", test, model_dir, outage)
    with _step(4, clock, "diagnose_s"):
        diagnosis = _diagnose(test, out / "diagnose")
    with _step(5, clock, "figures_s"):
        figures = _plots(test, series, runs, outage, out / "figures")
    summary = {"data": "simulated" if data is None else str(data), "test_sequence": test.name,
               "outage": list(outage), "runs": runs, "planted_effect": list(PLANTED_EFFECT),
               "diagnosis": {k: diagnosis.json[k] for k in
                             ("accepted", "accepted_joint", "fix", "before_after_open_loop")},
               "time_s": clock, "figures": [str(p.relative_to(out)) for p in figures]}
    write_text(out / "report.md", markdown(summary))
    return summary


@contextmanager
def _step(k: int, clock: dict[str, float], key: str) -> Iterator[None]:
    """Name step ``k`` of :data:`STEPS` on stderr and time it into ``clock[key]``."""
    from lbdu_gtsam.progress import step

    step(k, len(STEPS), STEPS[k - 1])
    t = time.perf_counter()
    yield
    clock[key] = time.perf_counter() - t


def _data(out: Path, data: Path | None, plan: DemoPlan) -> tuple[list[Sequence], Sequence, str]:
    if data is None:
        train_seqs, test = _simulated(out / "data", plan)
        return train_seqs, test, "sim"
    return _real(Path(data))


def _train(model_dir: Path, train_seqs: list[Sequence], dataset: str, data: Path | None,
           plan: DemoPlan, progress: bool) -> Path:
    from lbdu_gtsam.training.data import prepare
    from lbdu_gtsam.training.trainer import PRESETS, train

    preset = PRESETS["cpu-quick"]
    if plan.epochs is not None:
        preset = dataclasses.replace(preset, epochs=plan.epochs, noise_epochs=plan.epochs)
    # The simulator's IMU has no scale or misalignment (none is planted in training), so
    # the demo trains the paper's form, the ODE on the raw samples. Measured with the
    # Linear front end instead (`lbdu train`'s default): MSCKF Learned+Learned 0.951 m APE
    # through the outage, against 1.035 m for Raw+Fixed.
    train([prepare(s) for s in train_seqs], model_dir, stages=["gyro", "accel", "noise"],
          preset=preset, noise=train_seqs[0].noise, dataset=dataset, progress=progress,
          meta={"demo": True, "data": str(data) if data else "simulated"},
          ode_input="raw" if data is None else "linear")
    return model_dir


def _estimators(out: Path, test: Sequence, model_dir: Path, outage: tuple[float, float]
                ) -> tuple[dict, dict]:
    """Each estimator in each mode on ``test`` through ``outage``: metrics and error series."""
    from lbdu_gtsam.eval.cells import cell_series
    from lbdu_gtsam.runner import RunConfig, run

    runs, series = {}, {}
    for est in ESTIMATORS:
        for bias, noise in MODES:
            label = f"{est} {bias}+{noise}"
            cfg = RunConfig(data=test.path, estimator=est, model=model_dir, bias=bias,
                            noise=noise, vision="simulate", outage=f"{outage[0]:g}:{outage[1]:g}",
                            seed=0)
            t_run = time.perf_counter()
            result, metrics = run(cfg, out / f"{est}_{bias}-{noise}", seq=test)
            runs[label] = {**metrics, "wall_s": time.perf_counter() - t_run}
            try:
                series[label] = cell_series(test, result.t_ns, result.p_WB, result.q_WB_wxyz,
                                            result.b, result.cov_diag, outage)
            except ValueError:
                series[label] = None  # too few estimates inside the ground truth to plot
    return runs, series


def _diagnose(test: Sequence, out: Path):
    from lbdu_gtsam.diagnose import pipeline
    from lbdu_gtsam.diagnose import report as diag_report

    diagnosis = pipeline.diagnose([_with_effect(test)])
    diag_report.write(diagnosis, out)
    return diagnosis


def _plots(seq: Sequence, series: dict, runs: dict, outage: tuple[float, float],
           out: Path) -> list[Path]:
    from lbdu_gtsam.eval import figures

    ok = {k: s for k, s in series.items() if s is not None}
    if not ok:
        return []
    panels = {f"{k}: APE {_num(runs[k].get('ape_m'), 2)} m": (s["t_s"], s["p_est"][:, :2])
              for k, s in ok.items()}
    paths = figures.trajectory_xy_panels(seq.gt.p_WB[:, :2], panels, out / "trajectory_xy",
                                         outage=outage, title=f"{seq.name}: top view, "
                                         "SE(3)-aligned estimate over the ground truth")
    band = {k: (s["t_s"], s["pos_err_pre_m"], s["pos_err_pre_m"], s["pos_err_pre_m"])
            for k, s in ok.items()}
    paths += figures.error_over_time([("position error (m)", band)], out / "position_error",
                                     outage=outage,
                                     title=f"{seq.name}: error after pre-outage alignment")
    return paths


def _num(x: float | None, digits: int = 3) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _fmt_err(e: dict) -> str:
    return f"AOE {_num(e['aoe_deg'], 3)} deg, APE {_num(e['ape_m'], 3)} m"


def results_table(runs: dict) -> str:
    lines = ["| run | APE m | AOE deg | RPE m | ROE deg | wall s |", "|---|---|---|---|---|---|"]
    for label, m in runs.items():
        lines.append(f"| {label} | {_num(m.get('ape_m'))} | {_num(m.get('aoe_deg'), 2)} | "
                     f"{_num(m.get('rpe_m'))} | {_num(m.get('roe_deg'), 2)} | "
                     f"{_num(m.get('wall_s'), 1)} |")
    return "\n".join(lines) + "\n"


METRIC_TERMS = (
    "APE / AOE: RMSE of the position (m) / orientation (deg) error over the run, after "
    "SE(3) alignment to the ground truth.",
    "RPE / ROE: mean translation (m) / rotation (deg) error over segments of 1 m of "
    "ground-truth path.",
    "raw+fixed: the raw IMU with a random-walk bias and the datasheet noise densities.",
    "learned+learned: the learned bias ODE for the bias and the learned uncertainty model "
    "for the noise.",
    "msckf: the error-state MSCKF filter; smoother: the GTSAM fixed-lag smoother.",
)


def markdown(s: dict) -> str:
    from lbdu_gtsam.diagnose.report import OPEN_LOOP_TERMS, display, fix_lines

    name, value = s["planted_effect"]
    planted, unit = display(value, "fraction")
    ba = "\n".join(f"| {r['horizon_s']:g} s | {_fmt_err(r['before'])} | {_fmt_err(r['after'])} |"
                   for r in s["diagnosis"]["before_after_open_loop"])
    figs = "\n".join(f"![{Path(f).stem}]({f})" for f in s["figures"] if f.endswith(".png"))
    terms = "\n".join(f"- {t}" for t in METRIC_TERMS)
    fix = "\n".join(fix_lines(s["diagnosis"]))
    t = s["time_s"]
    return f"""# lbdu demo

Data: {s['data']}; test sequence `{s['test_sequence']}`, visual outage
{s['outage'][0]:g}-{s['outage'][0] + s['outage'][1]:g} s (IMU only inside it).

## Filter against smoother, raw against learned

{results_table(s['runs'])}
{terms}

## Diagnosis of an undeclared effect

Planted `{name}` = {planted:+g} {unit} (every axis) into the test IMU, declared nowhere.

{fix}

{OPEN_LOOP_TERMS} Before and after the fix, on the held-out half:

| horizon | before | after |
|---|---|---|
{ba}

Full diagnosis: `diagnose/report.md`.

## Figures

{figs}

Time: data {t['data_s']:.0f} s, training {t['train_s']:.0f} s, estimators
{t['estimators_s']:.0f} s, diagnosis {t['diagnose_s']:.0f} s, figures {t['figures_s']:.0f} s.
"""
