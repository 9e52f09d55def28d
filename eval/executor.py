"""Run a list of cells locally (process pool) or on Ray, with caching and failure reports.

A cell's result is written to ``OUT/cells/<key>/result.json`` when it finishes;
a rerun skips cells that have one, so an interrupted sweep resumes where it
stopped. A cell that raises is recorded with its traceback in ``failed.json``
and reported, never silently dropped.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from lbdu_gtsam.eval.grid import Cell, dumps
from lbdu_gtsam.threads import THREAD_VARS, single_threaded_env
from lbdu_gtsam.io.atomic import write_text
from lbdu_gtsam.progress import progress

# A cell function: (cell, cell_dir, context) -> JSON-able metrics dict.
CellFn = Callable[[Cell, Path, dict], dict]


@dataclass
class SweepResult:
    results: dict[str, dict]   # key -> metrics
    failed: dict[str, str]     # key -> traceback text
    skipped: int               # cells already done before this run


def _run_guarded(fn: CellFn, cell: Cell, cell_dir: str, context: dict) -> tuple[str, dict | None, str | None]:
    cell_dir_p = Path(cell_dir)
    cell_dir_p.mkdir(parents=True, exist_ok=True)
    try:
        metrics = fn(cell, cell_dir_p, context)
    except Exception:  # noqa: BLE001 - every failure is recorded and reported, not hidden
        return cell.key, None, traceback.format_exc()
    # Atomic: an interrupted sweep never leaves a half-written result behind.
    write_text(cell_dir_p / "result.json", dumps({"cell": cell.to_json(), "metrics": metrics}))
    return cell.key, metrics, None


def _cached(path: Path, cell: Cell) -> dict | None:
    """The stored metrics of ``cell``, or None when it has to run (missing or unreadable)."""
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if stored.get("cell") != json.loads(dumps(cell.to_json())):
        raise ValueError(f"{path}: holds a different cell than {cell.key}; remove it to rerun")
    return stored["metrics"]


def run_cells(fn: CellFn, cells: list[Cell], out_dir: Path, context: dict, *,
              executor: str = "local", workers: int | None = None,
              ray_address: str | None = None) -> SweepResult:
    """Run every cell not already finished under ``out_dir``; results keyed by ``Cell.key``."""
    out_dir = Path(out_dir)
    cells_dir = out_dir / "cells"
    results: dict[str, dict] = {}
    todo: list[Cell] = []
    for c in cells:
        metrics = _cached(cells_dir / c.key / "result.json", c)
        if metrics is None:
            todo.append(c)
        else:
            results[c.key] = metrics
    skipped = len(results)
    failed: dict[str, str] = {}
    jobs = [(c, str(cells_dir / c.key)) for c in todo]
    bar = progress(None, f"experiment cells ({executor})", total=len(jobs), unit="cell")
    for key, metrics, err in _dispatch(fn, jobs, context, executor, workers, ray_address):
        bar.update(1)
        if err is None:
            results[key] = metrics
        else:
            failed[key] = err
            bar.write(f"cell failed: {key}: {err.strip().splitlines()[-1]}")
    bar.close()
    if failed:
        write_text(out_dir / "failed.json", dumps(failed))
    elif (out_dir / "failed.json").exists():
        (out_dir / "failed.json").unlink()
    return SweepResult(results, failed, skipped)


def _dispatch(fn, jobs, context, executor, workers, ray_address):
    if not jobs:
        return
    if executor == "local":
        workers = workers or os.cpu_count() or 1
        if workers == 1:
            for c, d in jobs:
                yield _run_guarded(fn, c, d, context)
            return
        # Fresh (spawned) workers with one BLAS/OpenMP thread each, as Ray runs its tasks:
        # no oversubscription, and the same floating-point reductions on both executors
        # (a multi-threaded BLAS sums in another order, which changes the last digits).
        with single_threaded_env(), ProcessPoolExecutor(
                max_workers=min(workers, len(jobs)),
                mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_run_guarded, fn, c, d, context) for c, d in jobs]
            for f in as_completed(futures):
                yield f.result()
    elif executor == "ray":
        import ray

        started_here = not ray.is_initialized()
        if started_here:
            # Join a cluster when given an address, else start a local instance.
            ray.init(address=ray_address, num_cpus=None if ray_address else (workers or os.cpu_count()),
                     include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {k: "1" for k in THREAD_VARS}})
        try:
            remote = ray.remote(_run_guarded)
            pending = [remote.remote(fn, c, d, context) for c, d in jobs]
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                yield ray.get(ready[0])
        finally:
            if started_here:
                ray.shutdown()
    else:
        raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}")
