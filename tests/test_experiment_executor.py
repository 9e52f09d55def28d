"""Grid seeds, local and Ray executors (identical results, caching, failure reports), tables."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from lbdu_gtsam.eval.executor import run_cells
from lbdu_gtsam.eval.grid import Cell, cell_from_json, expand, seed_for
from lbdu_gtsam.eval.tables import method_table


def _noisy_cell(cell: Cell, cell_dir: Path, ctx: dict) -> dict:
    """A stand-in estimator: a metric that depends on the seed and the mode only."""
    if cell.sequence == "boom":
        raise RuntimeError("planted failure")
    rng = np.random.default_rng(cell.seed)
    scale = {"raw": 2.0, "learned": 1.0}[cell.bias]
    return {"ape": float(scale * abs(rng.normal()) + ctx["offset"])}


def _grid() -> list[Cell]:
    return expand("t", ["MH_04", "V1_01"], ["msckf", "smoother"],
                  [("raw", "fixed"), ("learned", "learned")], repeats=2,
                  protocols=[{"outage": [50, 3]}])


def test_seed_depends_on_sequence_and_repeat_only() -> None:
    cells = _grid()
    by_seq_rep = {}
    for c in cells:
        by_seq_rep.setdefault((c.sequence, c.repeat), set()).add(c.seed)
    # Every method sees the same features in the same repeat...
    assert all(len(s) == 1 for s in by_seq_rep.values())
    # ...and repeats/sequences differ.
    assert len({next(iter(s)) for s in by_seq_rep.values()}) == len(by_seq_rep)
    # Stable across processes and machines (sha256, not the salted str hash):
    # the literal pins it, so cached sweeps stay valid across releases.
    assert seed_for("MH_04", 0) == 1695034031
    assert len({c.key for c in cells}) == len(cells)
    c = cells[3]
    assert cell_from_json(json.loads(json.dumps(c.to_json()))) == c


def test_local_pool_and_ray_agree_and_reruns_skip(tmp_path: Path) -> None:
    from ray import cloudpickle

    # Ray workers cannot import this test module by name; ship it by value.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    cells = _grid()
    serial = run_cells(_noisy_cell, cells, tmp_path / "serial", {"offset": 0.5}, workers=1)
    pool = run_cells(_noisy_cell, cells, tmp_path / "pool", {"offset": 0.5}, workers=2)
    ray_res = run_cells(_noisy_cell, cells, tmp_path / "ray", {"offset": 0.5},
                        executor="ray", workers=2)
    assert serial.results == pool.results == ray_res.results
    assert len(serial.results) == len(cells) and not serial.failed
    again = run_cells(_noisy_cell, cells, tmp_path / "pool", {"offset": 99.0}, workers=2)
    assert again.skipped == len(cells)
    assert again.results == pool.results  # cached, not recomputed with the new offset


def test_failed_cell_is_reported_not_dropped(tmp_path: Path) -> None:
    cells = expand("t", ["boom", "ok"], ["msckf"], [("raw", "fixed")], repeats=1)
    res = run_cells(_noisy_cell, cells, tmp_path, {"offset": 0.0}, workers=1)
    assert list(res.failed) == [cells[0].key]
    assert "planted failure" in res.failed[cells[0].key]
    assert json.loads((tmp_path / "failed.json").read_text()).keys() == res.failed.keys()
    assert cells[1].key in res.results


def test_method_table_bold_mean_and_reduction() -> None:
    vals = {("A", "raw", "APE"): [0.2, 0.4, 0.3], ("A", "lbdu", "APE"): [0.1, 0.1, 0.1],
            ("B", "raw", "APE"): [0.5], ("B", "lbdu", "APE"): [1.0]}
    md = method_table(["A", "B"], ["raw", "lbdu"], ["APE"], lambda r, m, k: vals[(r, m, k)],
                      reduction=("raw", "lbdu"))
    lines = md.strip().splitlines()
    row_a, row_b, mean = lines[2], lines[3], lines[4]
    assert "0.300 [0.200, 0.400]" in row_a and "**0.100**" in row_a
    assert row_a.endswith("+66.7 |")           # (0.3 - 0.1) / 0.3
    assert "**0.500**" in row_b and row_b.endswith("-100.0 |")
    assert "| Mean | **0.400** | 0.550 |" in mean  # the lower mean is bold


def test_cell_key_covers_every_field_and_normalizes_numbers() -> None:
    base = Cell("nominal", "MH_04", "msckf", "raw", "fixed", 0, (("outage", (50, 5)),))
    assert base.key == Cell("nominal", "MH_04", "msckf", "raw", "fixed", 0,
                            (("outage", (50.0, 5.0)),)).key
    others = [Cell("ablation", "MH_04", "msckf", "raw", "fixed", 0, base.protocol),
              Cell("nominal", "MH_04", "msckf", "raw", "fixed", 0, base.protocol, (("lr", 1e-3),)),
              Cell("nominal", "MH_04", "msckf", "raw", "fixed", 0, base.protocol, (("lr", 1e-2),))]
    assert len({base.key, *(c.key for c in others)}) == 4


def test_interrupted_or_foreign_results_are_not_trusted(tmp_path: Path) -> None:
    cells = expand("t", ["ok"], ["msckf"], [("raw", "fixed")], repeats=1)
    d = tmp_path / "cells" / cells[0].key
    d.mkdir(parents=True)
    (d / "result.json").write_text('{"cell": {"trunc')  # a write cut short
    res = run_cells(_noisy_cell, cells, tmp_path, {"offset": 0.0}, workers=1)
    assert res.skipped == 0 and cells[0].key in res.results
    other = expand("t", ["ok"], ["msckf"], [("learned", "fixed")], repeats=1)[0]
    (d / "result.json").write_text(json.dumps({"cell": other.to_json(), "metrics": {}}))
    with pytest.raises(ValueError, match="holds a different cell"):
        run_cells(_noisy_cell, cells, tmp_path, {"offset": 0.0}, workers=1)


def test_table_counts_diverged_repeats() -> None:
    md = method_table(["A"], ["raw", "lbdu"], ["APE"],
                      lambda r, m, k: [0.1, float("nan"), None] if m == "lbdu" else [0.2])
    assert "**0.100** (1/3 finite)" in md and "(1/1" not in md
