"""Markdown tables in the paper's layout: methods side by side, best in bold, a Mean row,
and the reduction of the proposed method against the baseline in percent."""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

# value(row, method, metric) -> list of per-repeat values (empty when missing)
ValueFn = Callable[[str, str, str], Sequence[float]]


def _finite(values: Sequence[float]) -> list[float]:
    return [float(x) for x in values if x is not None and math.isfinite(x)]


def summarize(values: Sequence[float]) -> tuple[float, float, float]:
    """(median, min, max) over the finite repeats; NaN when there are none.

    Missing or non-finite repeats (a diverged run) are excluded here and shown
    by :func:`method_table` as ``(k/n)``, so they never vanish from a table.
    """
    v = np.asarray(_finite(values), dtype=float)
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    return float(np.median(v)), float(v.min()), float(v.max())


def _cell(med: float, lo: float, hi: float, bold: bool, digits: int, show_range: bool,
          n_ok: int, n: int) -> str:
    s = "–" if math.isnan(med) else f"{med:.{digits}f}"
    if bold and not math.isnan(med):
        s = f"**{s}**"
    if show_range and hi > lo:
        s += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    if n_ok < n:
        s += f" ({n_ok}/{n} finite)"
    return s


def method_table(rows: list[str], methods: list[str], metrics: list[str], value: ValueFn, *,
                 mean_row: bool = True, reduction: tuple[str, str] | None = None,
                 digits: int = 3, show_range: bool = True, best: str | None = "min") -> str:
    """One row per item (sequence, duration...), columns ``method x metric``.

    Cells show the median over repeats with [min, max]; the lowest median per
    row and metric is bold. ``reduction=(baseline, proposed)`` appends, per
    metric, ``100 (baseline - proposed) / baseline`` computed on the medians.
    ``best``: 'min' (errors), 'max' (e.g. a realtime factor) or None (no bold, for
    quantities with a target value such as NEES).
    """
    header = ["", *[f"{m} {k}" for m in methods for k in metrics]]
    if reduction:
        header += [f"red. {k} %" for k in metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    raw = {(r, m, k): list(value(r, m, k)) for r in rows for m in methods for k in metrics}
    table = {key: summarize(v) for key, v in raw.items()}
    counts = {key: (len(_finite(v)), len(v)) for key, v in raw.items()}
    out_rows = list(rows)
    if mean_row and len(rows) > 1:
        for m in methods:
            for k in metrics:
                meds = [table[(r, m, k)][0] for r in rows]
                mean = float(np.mean(meds)) if not any(math.isnan(x) for x in meds) else math.nan
                table[("Mean", m, k)] = (mean, mean, mean)
        out_rows.append("Mean")
    for r in out_rows:
        cells = [r]
        for m in methods:
            for k in metrics:
                med, lo, hi = table[(r, m, k)]
                meds = [table[(r, mm, k)][0] for mm in methods
                        if not math.isnan(table[(r, mm, k)][0])]
                top = (min if best == "min" else max)(meds, default=math.nan) if best else math.nan
                cells.append(_cell(med, lo, hi, med == top and len(methods) > 1, digits,
                                   show_range and r != "Mean", *counts.get((r, m, k), (1, 1))))
        if reduction:
            base, prop = reduction
            for k in metrics:
                b, p = table[(r, base, k)][0], table[(r, prop, k)][0]
                cells.append("–" if math.isnan(b) or math.isnan(p) or b == 0
                             else f"{100.0 * (b - p) / b:+.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
