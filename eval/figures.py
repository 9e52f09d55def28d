"""Experiment figures (matplotlib ``Figure`` objects, no pyplot state), each saved as PNG and PDF.

Inputs are plain arrays; :mod:`lbdu_gtsam.eval.report` picks them from the saved
cell series. Times are seconds from the sequence start.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from lbdu_gtsam.io.atomic import atomic_path

# (t_s, median, lo, hi): one method's curve with its band over repeats (lo = hi = median
# for one repeat).
Band = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _figure(w: float, h: float):
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h))


def save(fig, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf``; returns both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    with atomic_path(paths[0]) as tmp:
        fig.savefig(tmp, dpi=150)
    # A fixed creation date keeps regenerated PDFs byte-identical.
    with atomic_path(paths[1]) as tmp:
        fig.savefig(tmp, metadata={"CreationDate": None})
    return paths


def band_over_repeats(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> Band:
    """Median and min/max across repeats of ``(t_s, y)`` curves, on the first repeat's stamps
    (the others interpolated there; repeats of one cell share the camera stamps)."""
    t0 = series[0][0]
    ys = np.stack([np.interp(t0, t, y, left=np.nan, right=np.nan) for t, y in series])
    return t0, np.nanmedian(ys, 0), np.nanmin(ys, 0), np.nanmax(ys, 0)


def _shade(ax, span: tuple[float, float] | None) -> None:
    if span is not None:
        ax.axvspan(span[0], span[0] + span[1], color="0.85", zorder=0, label="outage")


def trajectory_xy(gt_xy: np.ndarray, est: Mapping[str, tuple[np.ndarray, np.ndarray]],
                  stem: Path, *, outage: tuple[float, float] | None = None,
                  title: str = "") -> list[Path]:
    """XY of the ground truth and of each aligned estimate ``{label: (t_s, p_xy)}``; the outage
    segment ``(start_s, duration_s)`` of every estimate drawn thick."""
    fig = _figure(5.2, 4.6)
    ax = fig.add_subplot()
    ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="k", lw=1.0, label="ground truth")
    for n, (label, (t, xy)) in enumerate(est.items()):
        line, = ax.plot(xy[:, 0], xy[:, 1], lw=0.9, color=f"C{n}", label=label)
        if outage is not None:
            m = (t >= outage[0]) & (t < outage[0] + outage[1])
            ax.plot(xy[m, 0], xy[m, 1], lw=3.0, color=line.get_color())
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    ax.set_title(title + (f" (thick: outage {outage[0]:g}-{outage[0] + outage[1]:g} s)"
                          if outage else ""), fontsize=9)
    return save(fig, stem)


def trajectory_xy_panels(gt_xy: np.ndarray, est: Mapping[str, tuple[np.ndarray, np.ndarray]],
                         stem: Path, *, outage: tuple[float, float] | None = None,
                         title: str = "") -> list[Path]:
    """One panel per estimate ``{label: (t_s, p_xy)}`` (two columns), each over the ground
    truth, with the estimate's outage segment ``(start_s, duration_s)`` thick. Each panel
    has its own scale: one diverged estimate does not shrink the others to a dot."""
    n = len(est)
    cols = min(2, n)
    rows = -(-n // cols)
    # Panels shaped like the ground truth (equal axes): a long, narrow path wastes no space.
    extent = np.ptp(gt_xy, axis=0)
    panel_h = float(np.clip(4.0 * extent[1] / max(extent[0], 1e-9) + 0.7, 2.0, 5.0))
    fig = _figure(4.2 * cols, panel_h * rows + 0.5)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, (label, (t, xy)) in zip(axes.flat, est.items()):
        ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="k", lw=0.9, label="ground truth")
        ax.plot(xy[:, 0], xy[:, 1], color="C0", lw=0.9, label="estimate")
        if outage is not None:
            m = (t >= outage[0]) & (t < outage[0] + outage[1])
            ax.plot(xy[m, 0], xy[m, 1], color="C3", lw=2.5,
                    label=f"estimate in the outage ({outage[0]:g}-{outage[0] + outage[1]:g} s)")
        ax.set_title(label, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    axes[0, 0].legend(frameon=False, fontsize=7)
    fig.suptitle(title, fontsize=10)
    return save(fig, stem)


def error_over_time(panels: Sequence[tuple[str, Mapping[str, Band]]], stem: Path, *,
                    outage: tuple[float, float] | None = None,
                    top_track: tuple[np.ndarray, np.ndarray, str] | None = None,
                    title: str = "") -> list[Path]:
    """Stacked panels ``(ylabel, {label: band})``: median lines with min-max bands; the outage
    shaded; an optional ``top_track = (t_s, y, ylabel)`` (e.g. the pixel shift) above them."""
    n = len(panels) + (top_track is not None)
    ratios = ([0.5] if top_track is not None else []) + [1.0] * len(panels)
    fig = _figure(7.0, 1.2 + 2.0 * sum(ratios))
    axes = fig.subplots(n, 1, sharex=True, gridspec_kw={"height_ratios": ratios}, squeeze=False)[:, 0]
    if top_track is not None:
        t, y, lab = top_track
        axes[0].plot(t, y, color="k", lw=0.8)
        axes[0].set_ylabel(lab, fontsize=8)
        axes[0].grid(alpha=0.3)
        axes = axes[1:]
    for ax, (ylabel, curves) in zip(axes, panels):
        _shade(ax, outage)
        for c, (label, (t, med, lo, hi)) in enumerate(curves.items()):
            ax.plot(t, med, lw=0.9, color=f"C{c}", label=label)
            if np.any(hi > lo):
                ax.fill_between(t, lo, hi, color=f"C{c}", alpha=0.25, lw=0)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(frameon=False, fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.axes[0].set_title(title, fontsize=9)
    return save(fig, stem)


def grouped_bars(groups: Sequence[str], values: Mapping[str, Sequence[tuple[float, float, float]]],
                 ax, ylabel: str) -> None:
    """Bars per group and method: height = median, error bar = [min, max] over repeats."""
    width = 0.8 / max(1, len(values))
    x = np.arange(len(groups))
    for m, (label, v) in enumerate(values.items()):
        med, lo, hi = (np.array([e[i] for e in v], float) for i in range(3))
        pos = x + (m - (len(values) - 1) / 2) * width
        ax.bar(pos, med, width * 0.9, color=f"C{m}", label=label,
               yerr=np.vstack([med - lo, hi - med]), capsize=2)
    ax.set_xticks(x, list(groups))
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def outage_summary(durations: Sequence[str], ape: Mapping, recovery: Mapping,
                   pos_err: Mapping[str, Band], outage: tuple[float, float], stem: Path,
                   title: str = "") -> list[Path]:
    """The paper's outage figure: (a) APE per duration, (b) recovery RPE per duration,
    (c) position error over time (pre-outage alignment) for one duration, outage shaded."""
    fig = _figure(7.0, 7.5)
    a, b, c = fig.subplots(3, 1)
    grouped_bars(durations, ape, a, "(a) APE (m)")
    a.legend(frameon=False, fontsize=8)
    grouped_bars(durations, recovery, b, "(b) recovery RPE (m)")
    b.set_xlabel("outage duration")
    _shade(c, outage)
    for n, (label, (t, med, lo, hi)) in enumerate(pos_err.items()):
        c.plot(t, med, lw=0.9, color=f"C{n}", label=label)
        if np.any(hi > lo):
            c.fill_between(t, lo, hi, color=f"C{n}", alpha=0.25, lw=0)
    c.set_xlabel("time (s)")
    c.set_ylabel("(c) position error (m)")
    c.grid(alpha=0.3)
    a.set_title(title, fontsize=9)
    return save(fig, stem)


def _six_panels(draw: Callable, names: Sequence[str], stem: Path, title: str) -> list[Path]:
    """A 2x3 grid over time, one panel per component ``i`` of a 6-vector: ``draw(ax, i)``
    plots it, titled ``names[i]``; the legend goes in the first panel."""
    fig = _figure(9.0, 4.8)
    axes = fig.subplots(2, 3, sharex=True)
    for i, ax in enumerate(axes.flat):
        draw(ax, i)
        ax.set_title(names[i], fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(frameon=False, fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title, fontsize=9)
    return save(fig, stem)


def bias_tracks(t_s: np.ndarray, est: Mapping[str, tuple[np.ndarray, np.ndarray]],
                b_gt: np.ndarray | None, stem: Path, title: str = "") -> list[Path]:
    """Estimated biases ``{label: (t_s, b (M,6))}`` against the ground-truth bias (M,6) if any."""
    def draw(ax, i: int) -> None:
        if b_gt is not None:
            ax.plot(t_s, b_gt[:, i], color="k", lw=1.0, label="ground truth")
        for n, (label, (t, b)) in enumerate(est.items()):
            ax.plot(t, b[:, i], lw=0.8, color=f"C{n}", label=label)

    names = [f"b_g{c} (rad/s)" for c in "xyz"] + [f"b_a{c} (m/s²)" for c in "xyz"]
    return _six_panels(draw, names, stem, title)


def sigma_vs_error(t_s: np.ndarray, err: np.ndarray, sigma: np.ndarray, stem: Path,
                   title: str = "") -> list[Path]:
    """Unaligned errors (M,6) = [dtheta (rad), dp (m)] per axis inside the predicted ±3 sigma."""
    scale = np.r_[np.full(3, np.degrees(1.0)), np.ones(3)]

    def draw(ax, i: int) -> None:
        s = 3 * sigma[:, i] * scale[i]
        ax.fill_between(t_s, -s, s, color="C0", alpha=0.25, lw=0, label="±3σ predicted")
        ax.plot(t_s, err[:, i] * scale[i], color="C3", lw=0.8, label="actual error")

    names = [f"dθ{c} (deg)" for c in "xyz"] + [f"dp{c} (m)" for c in "xyz"]
    return _six_panels(draw, names, stem, title)


def nees_over_time(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], stem: Path, *,
                   dof: int = 3, ylabel: str = "NEES", title: str = "") -> list[Path]:
    """NEES ``{label: (t_s, nees)}`` (log scale) with the 95 % chi-square interval of ``dof``."""
    from scipy.stats import chi2

    fig = _figure(7.0, 3.2)
    ax = fig.add_subplot()
    lo, hi = chi2.ppf([0.025, 0.975], dof)
    ax.axhspan(lo, hi, color="0.85", zorder=0, label=f"95 % χ²({dof})")
    ax.axhline(dof, color="k", lw=0.6)
    for n, (label, (t, v)) in enumerate(curves.items()):
        ax.plot(t, v, lw=0.8, color=f"C{n}", label=label)
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    ax.set_title(title, fontsize=9)
    return save(fig, stem)
