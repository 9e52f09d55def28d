"""The two pictures of one run, written by ``lbdu run`` and ``lbdu eval --plot``:

- ``trajectory.png``: top (x-y) and side (x-z) views of the estimate over the ground
  truth, the visual outage drawn thick;
- ``errors.png``: position (m) and orientation (deg) error per axis over time, with the
  estimator's ±3σ band from ``cov_diag`` where there is one.

Errors follow the estimator contract's error state (``p = p^ + dp`` in the world
frame, ``R = R^ Exp(dtheta)``, :class:`lbdu_gtsam.estimator.EstimatorResult`):
``dp = p_gt - p^``, ``dtheta = Log(R^^T R_gt)``. The band is drawn only for an
unaligned estimate (one started from the ground truth, which shares its world
frame): an alignment moves the errors out of the frame the covariance describes.

Figures are ``matplotlib.figure.Figure`` objects rendered by Agg, no pyplot state.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimatorResult
from lbdu_gtsam.eval.metrics import AlignedPair, aligned_pair
from lbdu_gtsam.io.atomic import atomic_path
from lbdu_gtsam.types import GroundTruth, Sequence

DPI = 100
AXES = "xyz"


@dataclass(frozen=True)
class RunView:
    """What both figures draw: the associated, aligned pair on a clock ``t_s`` (s from
    ``t0_ns``), the ground-truth path ``gt_p_WB`` over the estimate's span, and per-row
    ``sigma`` (M,6) = [sigma_theta rad, sigma_p m] or None."""

    pair: AlignedPair
    t_s: np.ndarray
    gt_p_WB: np.ndarray
    sigma: np.ndarray | None
    outage: tuple[float, float] | None
    title: str
    clock: str

    @property
    def aligned(self) -> bool:
        return self.pair.alignment.method != "none"


def run_view(est: GroundTruth, gt: GroundTruth, *, t0_ns: int | None = None,
             cov_diag: np.ndarray | None = None, outage: tuple[float, float] | None = None,
             align_method: str = "se3", association: str = "nearest", max_diff_s: float = 0.01,
             title: str = "") -> RunView:
    """Associate and align ``est`` to ``gt`` as the metrics do. ``t0_ns``: the clock's zero
    (default: the first associated stamp); ``outage`` ``(start_s, duration_s)`` on that
    clock; ``cov_diag`` (len(est),15) rows at ``est.t_ns``."""
    pair = aligned_pair(est, gt, align_method=align_method, association=association,
                        max_diff_s=max_diff_s)
    clock = "time from the sequence start (s)" if t0_ns is not None else \
        "time from the first estimate (s)"
    t0 = int(pair.t_ns[0]) if t0_ns is None else int(t0_ns)
    sigma = None
    if cov_diag is not None and align_method == "none":
        rows = np.searchsorted(est.t_ns, pair.t_ns)
        cov = np.asarray(cov_diag)[rows]
        sigma = np.sqrt(np.c_[cov[:, 0:3], cov[:, 6:9]])
    # Only the stretch of ground truth the estimate covers: a 30 s run of a long sequence.
    span = (gt.t_ns >= pair.t_ns[0]) & (gt.t_ns <= pair.t_ns[-1])
    return RunView(pair, (pair.t_ns - t0) * 1e-9, gt.p_WB[span], sigma, outage, title, clock)


def _figure(w: float, h: float):
    from matplotlib.figure import Figure
    # Fixed margins (set per figure) instead of a layout engine: a third of the time.
    return Figure(figsize=(w, h), dpi=DPI)


def _title(ax, text: str, size: float) -> None:
    # An explicit y skips matplotlib's automatic title placement, the slowest part of
    # drawing these small figures.
    ax.set_title(text, fontsize=size, y=1.0)


def _outage_mask(v: RunView) -> np.ndarray | None:
    if v.outage is None:
        return None
    return (v.t_s >= v.outage[0]) & (v.t_s < v.outage[0] + v.outage[1])


def _est_label(v: RunView) -> str:
    m = v.pair.alignment.method
    return "estimate (unaligned)" if m == "none" else f"estimate ({m.upper()}-aligned)"


def trajectory_figure(v: RunView):
    """Top and side views, ground truth under the estimate, the outage segment thick."""
    fig = _figure(10.0, 4.4)
    in_outage = _outage_mask(v)
    for k, (i, j, name) in enumerate(((0, 1, "top view"), (0, 2, "side view"))):
        ax = fig.add_subplot(1, 2, k + 1)
        ax.plot(v.gt_p_WB[:, i], v.gt_p_WB[:, j], color="0.2", lw=1.0, label="ground truth")
        p = v.pair.p_est
        ax.plot(p[:, i], p[:, j], color="C0", lw=1.0, label=_est_label(v))
        if in_outage is not None and in_outage.any():
            ax.plot(p[in_outage, i], p[in_outage, j], color="C3", lw=3.0, solid_capstyle="butt",
                    label=f"estimate in the outage ({v.outage[0]:g}-"
                    f"{v.outage[0] + v.outage[1]:g} s)")
        ax.plot(*p[0, [i, j]], "o", color="C2", ms=5, label="start")
        ax.set_xlabel(f"{AXES[i]} (m)")
        ax.set_ylabel(f"{AXES[j]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        _title(ax, f"{name} ({AXES[i]}-{AXES[j]})", 10)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=8, loc="best", framealpha=0.8)
    fig.suptitle(f"{v.title}: trajectory" if v.title else "trajectory", fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.11, top=0.87, wspace=0.2)
    return fig


def axis_errors(v: RunView) -> np.ndarray:
    """(M,6) = [dtheta deg, dp m] per axis (module doc), after the view's alignment."""
    pr = v.pair
    dtheta = np.degrees(so3.log(np.swapaxes(pr.R_est, 1, 2) @ pr.R_gt))
    return np.c_[dtheta, pr.p_gt - pr.p_est]


def errors_figure(v: RunView):
    """2x3 grid over time: position error per axis (top), orientation error (bottom)."""
    fig = _figure(10.0, 5.0)
    axes = fig.subplots(2, 3, sharex=True)
    err = axis_errors(v)
    scale = np.r_[np.full(3, np.degrees(1.0)), np.ones(3)]
    for r, (cols, what, unit) in enumerate(((slice(3, 6), "position", "m"),
                                            (slice(0, 3), "orientation", "deg"))):
        for c, col in enumerate(range(6)[cols]):
            ax = axes[r, c]
            if v.outage is not None:
                ax.axvspan(v.outage[0], v.outage[0] + v.outage[1], color="0.88", zorder=0,
                           label="visual outage")
            if v.sigma is not None:
                s = 3 * v.sigma[:, col] * scale[col]
                ax.fill_between(v.t_s, -s, s, color="C0", alpha=0.25, lw=0,
                                label="±3σ (estimator)")
            ax.plot(v.t_s, err[:, col], color="C3", lw=0.9, label="error")
            ax.axhline(0.0, color="k", lw=0.5)
            _title(ax, f"{what} error {AXES[c]} ({unit})", 9)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(f"error ({unit})")
            if r == 1:
                ax.set_xlabel(v.clock)
    axes[0, 0].legend(fontsize=7, loc="best", framealpha=0.8)
    pos = np.linalg.norm(err[:, 3:], axis=1)
    rot = np.linalg.norm(err[:, :3], axis=1)
    frame = ("unaligned: the estimate started from the ground truth" if not v.aligned
             else f"after {v.pair.alignment.method.upper()} alignment")
    band = "" if v.sigma is not None else "; no covariance band" + (
        " (aligned estimate)" if v.aligned else "")
    fig.suptitle(f"{v.title + ': ' if v.title else ''}error = ground truth - estimate "
                 f"({frame}{band}); RMSE {np.sqrt(np.mean(pos ** 2)):.3f} m, "
                 f"{np.sqrt(np.mean(rot ** 2)):.2f} deg", fontsize=9)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.1, top=0.88, wspace=0.25, hspace=0.25)
    return fig


def write_for_run(seq: Sequence, result: EstimatorResult, out_dir: Path, *, unaligned: bool,
                  outage: str | None = None, estimator: str = "") -> list[Path]:
    """``lbdu run``'s ``trajectory.png`` and ``errors.png`` in ``out_dir``; none without a
    ground truth covering the estimate. ``unaligned``: the run started from the ground
    truth (``--init gt``), so the estimate is drawn in its own frame with its ±3σ band."""
    from lbdu_gtsam.vision.protocols import parse_outage

    finite = np.isfinite(result.p_WB).all() and np.isfinite(result.q_WB_wxyz).all()
    if seq.gt is None or not finite or seq.gt.covered(result.t_ns).sum() < 3:
        return []  # no reference, or a diverged estimate: metrics.json says why
    est = GroundTruth(result.t_ns, result.p_WB, result.q_WB_wxyz)
    try:
        v = run_view(est, seq.gt, t0_ns=seq.t0_ns, cov_diag=result.cov_diag,
                     outage=parse_outage(outage) if outage else None,
                     align_method="none" if unaligned else "se3",
                     title=f"{seq.name}, {estimator}" if estimator else seq.name)
    except DataError:
        return []  # nothing to associate or align
    out_dir = Path(out_dir)
    return write_run_figures(v, out_dir / "trajectory.png", out_dir / "errors.png")


def write_run_figures(v: RunView, trajectory_png: Path, errors_png: Path) -> list[Path]:
    """Render both figures of ``v`` to PNG; returns the two paths."""
    paths = [Path(trajectory_png), Path(errors_png)]
    for fig, path in zip((trajectory_figure(v), errors_figure(v)), paths):
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=DPI)
    return paths
