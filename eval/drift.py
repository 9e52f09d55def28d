"""Relative translational drift over sub-trajectories, and its box plot (the paper's RPE figure).

For a sub-trajectory length ``d`` (2.5, 5, 7.5 and 10 % of the total
ground-truth path length), every ground-truth start index gives one segment
(:func:`~lbdu_gtsam.eval.metrics.segment_pairs`) and one drift value
``e = ||p_e|| / d * 100 %``, ``p_e`` the translation of
``T_e = dT_gt^-1 dT_est``. Dividing by the nominal ``d`` rather than the
segment's own length follows the paper and KITTI's devkit; KITTI starts a
segment every 10 frames, here every frame does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.eval.metrics import path_length, relative_errors
from lbdu_gtsam.io.atomic import atomic_path

DRIFT_FRACTIONS = (0.025, 0.05, 0.075, 0.10)


@dataclass(frozen=True)
class DriftResult:
    """Drift (%) of every segment of ``length_m`` (= ``fraction`` of the total path)."""

    fraction: float
    length_m: float
    drift_pct: np.ndarray

    @property
    def mean_pct(self) -> float:
        return float(np.mean(self.drift_pct)) if len(self.drift_pct) else float("nan")


def relative_drift(p_est: np.ndarray, R_est: np.ndarray, p_gt: np.ndarray, R_gt: np.ndarray,
                   fractions: Sequence[float] = DRIFT_FRACTIONS) -> list[DriftResult]:
    """Drift for each fraction of the ground-truth path length; associated, aligned poses."""
    total = path_length(p_gt)
    out = []
    for f in fractions:
        if not 0.0 < f <= 1.0:
            raise ValueError(f"drift fraction must be in (0, 1], got {f}")
        d = f * total
        rel = relative_errors(p_est, R_est, p_gt, R_gt, d)
        out.append(DriftResult(float(f), d, rel.trans_err_m / d * 100.0))
    return out


def plot_drift_boxplot(results: Mapping[str, Sequence[DriftResult]] | Sequence[DriftResult],
                       path: str | Path, *, title: str | None = None) -> Path:
    """Box plot of drift per sub-trajectory length, one box per method and length.

    ``results``: one method's :func:`relative_drift` output, or ``{method: output}``
    for methods on the same sequence. Boxes span the 25th-75th percentiles,
    whiskers the 10th-90th, as in the paper. Writes ``path`` (format from its suffix).
    """
    # Figure without pyplot: no global state, no display backend needed.
    from matplotlib.figure import Figure

    runs = dict(results) if isinstance(results, Mapping) else {"estimate": list(results)}
    if not runs:
        raise ValueError("no drift results to plot")
    # Methods share the fractions of path length; their lengths in metres can differ a
    # little (a smoother reports keyframes only, so its ground-truth path is sampled coarser).
    fractions = [r.fraction for r in next(iter(runs.values()))]
    lengths = [r.length_m for r in next(iter(runs.values()))]
    n_methods = len(runs)
    width = 0.8 / n_methods
    fig = Figure(figsize=(1.6 + 1.4 * len(lengths) * max(1, n_methods / 2), 3.6))
    ax = fig.add_subplot()
    for m, (name, res) in enumerate(runs.items()):
        if [r.fraction for r in res] != fractions:
            raise ValueError(f"method {name!r} was evaluated at other fractions than the first")
        pos = np.arange(len(res)) + (m - (n_methods - 1) / 2) * width
        # An empty segment list (path too short) gets an empty box, not a crash.
        data = [r.drift_pct if len(r.drift_pct) else [np.nan] for r in res]
        bp = ax.boxplot(data, positions=pos, widths=width * 0.85, whis=(10, 90),
                        showfliers=False, patch_artist=True,
                        medianprops={"color": "k"})
        color = f"C{m}"
        for box in bp["boxes"]:
            box.set(facecolor=color, alpha=0.6)
        ax.plot([], [], color=color, lw=6, alpha=0.6, label=name)
    ax.set_xticks(np.arange(len(lengths)),
                  [f"{100 * f:g} %\n{d:.1f} m" for f, d in zip(fractions, lengths)])
    ax.set_xlabel("sub-trajectory length (% of the path; m for the first method)")
    ax.set_ylabel("relative translation drift (%)")
    ax.grid(axis="y", alpha=0.3)
    if n_methods > 1:
        ax.legend(frameon=False)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=150)
    return path
