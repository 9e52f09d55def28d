"""The paper's experiments (Sec. V-B..V-E) as grids of cells, and the driver that runs one.

An :class:`Experiment` holds all there is to one experiment: its test sequences, IMU
modes ``(bias, noise)``, protocols, cell function, tables and figures; adding one is
one :func:`register` call. :func:`run_experiment` resolves the sequences under
``--data``, expands the grid (:func:`lbdu_gtsam.eval.grid.expand`), runs it on an
executor (:func:`lbdu_gtsam.eval.executor.run_cells`, which caches finished cells)
and writes ``config.json``, ``metrics.json`` and, through :func:`write_report`,
``tables.md`` and the figures.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from lbdu_gtsam.choices import CameraPath, Integration
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval import report
from lbdu_gtsam.eval.cells import run_cell, run_motion_cell, run_openloop_cell
from lbdu_gtsam.eval.executor import CellFn, SweepResult, run_cells
from lbdu_gtsam.eval.grid import Cell, dumps, expand
from lbdu_gtsam.eval.labels import (LEARNED_LEARNED, LEARNED_TUNED, RAW_FIXED, RAW_TUNED,
                                    short_name)

if TYPE_CHECKING:
    from lbdu_gtsam.options import EstimatorOptions
from lbdu_gtsam.io.atomic import atomic_path, write_text

# Raw+Tuned / Learned+Tuned: the tuned-constant baseline (--noise tuned) beside each.
ABLATION_MODES = (RAW_FIXED, ("learned", "fixed"), ("raw", "learned"), LEARNED_LEARNED,
                  RAW_TUNED, LEARNED_TUNED)
MODES = (RAW_FIXED, LEARNED_LEARNED, RAW_TUNED, LEARNED_TUNED)
OPENLOOP_MODES = ("raw", "raw-static", "linear", "learned")
OUTAGE_DURATIONS_S = (1, 2, 3, 5, 10)
OUTAGE_START_S = 50.0
EUROC_TEST = ("MH_04_difficult", "V1_01_easy", "V1_03_difficult", "V2_02_medium")
TUMVI_TEST = ("dataset-room2_512_16", "dataset-room4_512_16", "dataset-room6_512_16")
MANIFEST = ("config.json", "metrics.json")

# The markdown sections of tables.md, and the figure files written (both from saved files only).
TablesFn = Callable[[report.Rows], list[str]]
FiguresFn = Callable[[report.Rows], list[Path]]


@dataclass(frozen=True)
class Experiment:
    """One experiment. ``protocols(outage_start_s)`` gives the grid's protocol dicts.

    ``cell`` runs one cell (:data:`lbdu_gtsam.eval.executor.CellFn`; a module-level
    function, so that worker processes can import it); ``tables`` and ``figures``
    make the report from the run directory. ``runs_estimators``: False when ``cell``
    runs none of :data:`lbdu_gtsam.runner.ESTIMATORS` (then ``estimators`` are fixed
    labels, not a choice); ``deterministic``: the cell ignores its seed, so one repeat.
    """

    name: str
    doc: str
    sequences: tuple[str, ...]
    modes: tuple[tuple[str, str], ...]
    tables: TablesFn
    figures: FiguresFn
    cell: CellFn = run_cell
    estimators: tuple[str, ...] = ("msckf", "smoother")
    outage_durations_s: tuple[float, ...] = ()
    distortion: str | None = None
    runs_estimators: bool = True
    deterministic: bool = False

    def protocols(self, outage_start_s: float) -> list[dict]:
        protos = [{"outage": [outage_start_s, d]} for d in self.outage_durations_s]
        if self.distortion:
            protos = [dict(p, distortion=self.distortion) for p in protos or [{}]]
        return protos or [{}]


EXPERIMENTS: dict[str, Experiment] = {}


def register(exp: Experiment) -> Experiment:
    """Make ``exp`` known to :func:`run_experiment`, ``lbdu experiment`` and ``lbdu report``."""
    if exp.name in EXPERIMENTS:
        raise ValueError(f"experiment {exp.name!r} is registered already")
    EXPERIMENTS[exp.name] = exp
    return exp


for _exp in (
    Experiment("nominal", "APE/AOE on the EuRoC and TUM-VI test sequences, Raw+Fixed vs "
               "Learned+Learned and the tuned constants (Table IV)", EUROC_TEST + TUMVI_TEST, MODES,
               tables=report.tables_nominal, figures=report.figures_modes),
    Experiment("outage", "an outage at 50 s lasting 1-10 s on the EuRoC test sequences: mean "
               "RPE/ROE per duration (Table V), APE and recovery RPE (Fig. outage)", EUROC_TEST,
               MODES, tables=report.tables_outage,
               figures=report.figures_outage, outage_durations_s=OUTAGE_DURATIONS_S),
    Experiment("distortion", "the repeated pixel-shift ramp on V2_02: median AOE/APE over "
               "repeats (Table VI, Fig. distortion)", ("V2_02_medium",),
               MODES, tables=report.tables_distortion,
               figures=report.figures_modes, distortion="paper"),
    Experiment("ablation", "a 3 s outage at 50 s on the EuRoC test sequences, bias x noise "
               "modes (Table VII)", EUROC_TEST, ABLATION_MODES, tables=report.tables_ablation,
               figures=report.figures_modes, outage_durations_s=(3,)),
    Experiment("filter-vs-smoother", "the same inputs through the MSCKF, the fixed-lag "
               "smoother and batch refinement: accuracy, NEES, realtime factor", EUROC_TEST,
               MODES, tables=report.tables_filter_vs_smoother,
               figures=report.figures_filter_vs_smoother,
               estimators=("msckf", "smoother", "batch")),
    Experiment("open-loop", "open-loop gyro and strapdown integration (lbdu integrate) on the "
               "test sequences, Raw / Raw-static / Linear / Learned (Fig. open-loop)",
               EUROC_TEST + TUMVI_TEST, tuple((m, "-") for m in OPENLOOP_MODES),
               tables=report.tables_open_loop, figures=report.figures_open_loop,
               cell=run_openloop_cell, estimators=("integrate",), runs_estimators=False,
               deterministic=True),
    Experiment("motion", "does the learned model follow the motion: rank correlations of "
               "the bias ODE's rate and of the learned log-densities with |w|, |a-g|, jerk "
               "and vibration, and the learned bias change compared between sequences",
               EUROC_TEST + TUMVI_TEST, (("learned", "learned"),), tables=report.tables_motion,
               figures=report.figures_none, cell=run_motion_cell, estimators=("model",),
               runs_estimators=False, deterministic=True),
):
    register(_exp)


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise DataError("experiment", f"unknown experiment {name!r}; expected one of "
                        f"{sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name]


def resolve_sequences(data: Path, wanted: list[str] | None, default: tuple[str, ...]
                      ) -> tuple[dict[str, dict], list[str]]:
    """``({name: {"path", "dataset"}}, missing)`` for the sequences found under ``data``.

    ``data`` is a dataset root (searched recursively) or one sequence folder (then
    that one is used). ``wanted`` names may be short (``MH_04``, ``room2``); each must
    match one folder. Default names not found are returned in ``missing``.
    """
    from lbdu_gtsam.io.asl import detect_dataset, find_sequences, is_sequence_dir

    data = Path(data)
    if not data.exists():
        raise DataError(data, "--data: folder not found")
    found = {p.name: p for p in find_sequences(data)}
    if not found:
        raise DataError(data, "--data: no ASL sequence (mav0/imu0) at or below this folder")
    missing: list[str] = []
    if wanted:
        names = []
        for w in wanted:
            hits = [n for n in found if n == w] or [n for n in found if short_name(n) == w
                                                     or n.startswith(w)]
            if len(hits) != 1:
                raise DataError(data, f"--sequences: {w!r} matches {len(hits)} sequence folders "
                                f"({', '.join(hits) or 'none'}); found: {', '.join(sorted(found))}")
            names.append(hits[0])
    elif is_sequence_dir(data):
        names = [data.name]
    else:
        names = [n for n in default if n in found]
        missing = [n for n in default if n not in found]
        if not names:
            raise DataError(data, f"--data: none of the experiment's sequences "
                            f"({', '.join(default)}) below this folder; use --sequences")
    return {n: {"path": str(found[n]), "dataset": detect_dataset(found[n])} for n in names}, missing


def plan(exp: Experiment, sequences: dict[str, dict], estimators: list[str], repeats: int,
         outage_start_s: float = OUTAGE_START_S) -> list[Cell]:
    """The experiment's cells in a fixed order. ``raw-static`` needs a start at rest, so
    open-loop skips it on non-EuRoC sequences."""
    cells: list[Cell] = []
    protos = exp.protocols(outage_start_s)
    for name, info in sequences.items():
        modes = [m for m in exp.modes
                 if not (m[0] == "raw-static" and info["dataset"] != "euroc")]
        n_rep = 1 if exp.deterministic else repeats
        cells += expand(exp.name, [name], estimators, modes, n_rep, protos)
    return cells


def parse_models(specs: list[str] | None) -> dict[str, str]:
    """``--model DIR`` (every dataset) or ``--model DATASET=DIR`` (repeatable) -> {dataset|'*': dir}."""
    from lbdu_gtsam.model_dir import load_model
    from lbdu_gtsam.pretrained import resolve_model

    models: dict[str, str] = {}
    for spec in specs or []:
        key, _, name = spec.rpartition("=") if "=" in spec else ("*", "", spec)
        path = resolve_model(name)
        load_model(path)  # a DataError now rather than in every cell
        models[key] = str(Path(path).resolve())
    return models


def _needs_model(exp: Experiment) -> bool:
    return any(b in ("learned", "linear") or n != "fixed" for b, n in exp.modes)


def git_state(root: Path) -> dict:
    """``{"commit", "dirty"}`` of the repository holding ``root``; None values outside a repo."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                text=True, check=True, timeout=10).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=root, capture_output=True, text=True, check=True,
                                timeout=10).stdout
        return {"commit": commit, "dirty": bool(status.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _versions() -> dict:
    import numpy

    import lbdu_gtsam
    out = {"python": platform.python_version(), "numpy": numpy.__version__,
           "lbdu_gtsam": lbdu_gtsam.__version__, "platform": platform.platform()}
    try:
        import gtsam
        out["gtsam"] = getattr(gtsam, "__version__", "unknown")
    except ImportError:
        out["gtsam"] = None
    return out


def run_experiment(name: str, data: Path, out: Path, *, models: dict[str, str] | None = None,
                   repeats: int = 3, estimators: list[str] | None = None,
                   sequences: list[str] | None = None, duration_s: float | None = None,
                   outage_start_s: float = OUTAGE_START_S, executor: str = "local",
                   workers: int | None = None, ray_address: str | None = None,
                   options: EstimatorOptions | None = None,
                   argv: list[str] | None = None,
                   integration: Integration | None = None,
                   camera_path: CameraPath = CameraPath.GROUND_TRUTH) -> SweepResult:
    """Run (or resume) experiment ``name`` into ``out``; returns the sweep result.

    A rerun into the same ``out`` skips finished cells; it must use the same settings
    (data, models, sequences, estimators, duration, options) or it is refused, since
    cached cells would otherwise mix with new ones. More repeats are allowed.
    ``options``: the estimators' settings; config.json records those that differ
    from the defaults. ``integration``: every cell's scheme (None: its model's, else
    midpoint; :func:`lbdu_gtsam.model_dir.resolve_integration`). ``camera_path``: what
    the cells' synthetic camera follows (:mod:`lbdu_gtsam.vision.camera_path`).
    """
    from lbdu_gtsam.options import EstimatorOptions, overrides
    from lbdu_gtsam.runner import ESTIMATORS

    exp = get_experiment(name)
    if repeats < 1:
        raise DataError("--repeats", f"expected >= 1, got {repeats}")
    estimators = list(estimators or exp.estimators)
    if exp.runs_estimators:
        unknown = [e for e in estimators if e not in ESTIMATORS]
        if unknown:
            raise DataError("--estimators", f"{', '.join(unknown)} not available; registered: "
                            f"{', '.join(sorted(ESTIMATORS))}")
    else:
        estimators = list(exp.estimators)
    models = models or {}
    seqs, missing = resolve_sequences(data, sequences, exp.sequences)
    if _needs_model(exp):
        lacking = sorted({i["dataset"] for i in seqs.values()
                          if i["dataset"] not in models and "*" not in models})
        if lacking:
            raise DataError("--model", f"experiment {name!r} runs learned modes: give a model "
                            f"directory for {', '.join(lacking)} (--model DIR or --model "
                            "DATASET=DIR)")
    cells = plan(exp, seqs, estimators, repeats, outage_start_s)
    changed = overrides(options or EstimatorOptions())
    settings = {"experiment": name, "data": str(Path(data).resolve()), "models": models,
                "sequences": seqs, "estimators": estimators, "duration_s": duration_s,
                "outage_start_s": outage_start_s, "options": changed,
                **({"integration": str(integration)} if integration is not None else {}),
                # Recorded when not the default, so that run directories from before it resume.
                **({"camera_path": str(camera_path)}
                   if camera_path != CameraPath.GROUND_TRUTH else {})}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_resume(out, settings)
    config = {**settings, "repeats": repeats, "missing_sequences": missing,
              "modes": [list(m) for m in exp.modes], "description": exp.doc,
              "executor": executor, "workers": workers, "ray_address": ray_address,
              "git": git_state(Path(__file__).resolve().parent), "versions": _versions(),
              "command": argv if argv is not None else ["python", *sys.argv],
              "cells": [c.key for c in cells]}
    write_text(out / "config.json", dumps(config) + "\n")
    ctx = {"sequences": seqs, "models": models, "duration_s": duration_s,
           "options": changed, "integration": None if integration is None else str(integration),
           "camera_path": str(camera_path)}
    res = run_cells(exp.cell, cells, out, ctx, executor=executor, workers=workers,
                    ray_address=ray_address)
    write_metrics(out, cells, res)
    write_report(out)
    return res


def _check_resume(out: Path, settings: dict) -> None:
    path = out / "config.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(path, f"invalid JSON: {e.msg}", line=e.lineno) from None
    differ = [k for k, v in settings.items() if json.loads(dumps(v)) != old.get(k)]
    if differ:
        raise DataError(path, f"this run directory was made with other settings "
                        f"({', '.join(differ)}); use a new --out, or --overwrite to start afresh",
                        field=differ[0])


def write_metrics(out: Path, cells: list[Cell], res: SweepResult) -> Path:
    """``metrics.json``: every finished cell (in grid order) with its metrics, and the failures."""
    rows = [{"cell": c.to_json(), "metrics": res.results[c.key]} for c in cells
            if c.key in res.results]
    failed = [{"cell": c.to_json(), "error": res.failed[c.key].strip().splitlines()[-1],
               "traceback": res.failed[c.key]} for c in cells if c.key in res.failed]
    path = out / "metrics.json"
    write_text(path, dumps({"cells": rows, "failed": failed}) + "\n")
    return path


def write_report(run_dir: str | Path) -> list[Path]:
    """(Re)write ``tables.md`` and ``figures/*.png|pdf`` of a run directory with its
    experiment's tables and figures; returns the paths."""
    rows = report.Rows(Path(run_dir))
    name = rows.config.get("experiment")
    if name not in EXPERIMENTS:
        raise DataError(rows.dir / "config.json", f"unknown experiment {name!r}", field="experiment")
    exp = EXPERIMENTS[name]
    tables = rows.dir / "tables.md"
    write_text(tables, report.tables_markdown(rows, exp.tables(rows)))
    # The figures are drawn into a new folder that replaces the old one whole: a figure
    # that cannot be redrawn is gone, never left stale; a failure keeps the old folder.
    with atomic_path(rows.dir / report.FIG_DIR) as staging:
        staging.mkdir()
        rows.fig_dir = staging
        figs = exp.figures(rows) if rows.rows else []
    paths = [tables] + [rows.dir / report.FIG_DIR / p.relative_to(staging) for p in figs]
    if rows.missing:
        raise DataError(min(rows.missing), f"not found ({len(rows.missing)} finished cells "
                        "lack their series.npz): tables.md rewritten, the figures drawn "
                        "without those cells and the figures that need them removed")
    return paths
