"""Build the regression of window residuals onto the candidate catalogue.

Rows: ``e_R`` and ``e_p`` of every non-overlapping window at its quarter points
(``POINTS``), so a window contributes 24 rows. Position is used rather than
velocity because mocap positions are far better than any ground-truth velocity;
the start velocity's error is a per-window nuisance ``dv`` (body frame at the
window start, ``d e_p(t) / d dv = t I``), removed by projecting every window's
position rows onto the complement of ``t`` (Frisch-Waugh), so it costs no columns.

Each row (point, component) is scaled by a robust (MAD) scale of its
nuisance-only residual, so radians and metres weigh alike; the HAC covariance
keeps the inference valid whatever the weights.

Nuisance: a constant gyro and accel bias per segment of ``segment_s`` seconds
(per sequence), estimated jointly with every candidate. Its column is the
Jacobian of the residual with respect to a bias subtracted from every sample of
the window, the same first-order model as the candidates'.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lbdu_gtsam.diagnose.candidates import CANDIDATES, Candidate, InputData
from lbdu_gtsam.diagnose.regression import Design, hac_fit
from lbdu_gtsam.diagnose.residuals import (GtAtImu, InputModel, gt_at_imu, input_jacobian,
                                           window_starts)
from lbdu_gtsam.types import GRAVITY_MPS2, ImuSamples, Sequence, seconds

COMPONENTS = (0, 1, 2, 6, 7, 8)  # e_R xyz, e_p xyz in [e_R, e_v, e_p]
POSITION = (3, 4, 5)  # where e_p sits in COMPONENTS
POINTS = (0.25, 0.5, 0.75, 1.0)  # fractions of the window
EXCITATION = 5.0


@dataclass
class SeqWindows:
    """One sequence's traced windows, P points and C = len(COMPONENTS) components:
    residuals ``r`` (W,P,C), bias Jacobian ``bias_cols`` (W,P,C,6), candidate columns
    name -> (W,P,C,q), ``t_pts`` (W,P) s since each window's start, ``segment`` id and
    ``t0_s`` start time (s since the sequence's first sample) per window."""

    name: str
    r: np.ndarray
    bias_cols: np.ndarray
    cand_cols: dict[str, np.ndarray]
    t_pts: np.ndarray
    segment: np.ndarray
    t0_s: np.ndarray
    starts: np.ndarray


@dataclass
class TraceProblem:
    """All sequences' windows stacked, plus what is needed to read the fit back."""

    windows: list[SeqWindows]
    design: Design
    row_scale: np.ndarray
    n_segments: int
    candidates: dict[str, Candidate] = field(default_factory=dict)


def seq_windows(seq: Sequence, model: InputModel, length: int, segment_s: float,
                candidates: dict[str, Candidate], gt: GtAtImu | None = None,
                span: tuple[int, int] | None = None,
                gravity: float = GRAVITY_MPS2) -> SeqWindows:
    """Windows of ``length`` steps over ``span`` (sample index range) of ``seq``;
    ``gravity`` (m/s^2) the magnitude the residuals integrate with."""
    gt = gt_at_imu(seq) if gt is None else gt
    i0, i1 = span if span is not None else (0, len(seq.imu))
    starts = window_starts(gt.ok, length, i0, i1)
    if len(starts) == 0:
        raise ValueError(f"{seq.name}: no {length}-sample window with full ground truth")
    points = np.maximum(1, np.round(np.asarray(POINTS) * length).astype(int))
    r, J = input_jacobian(seq, gt, starts, length, model, points, COMPONENTS, gravity)
    idx = starts[:, None] + np.arange(length + 1)[None, :]
    data = InputData.from_imu(seq.imu, gt.R_WB)
    noisy = InputData.from_imu(_with_noise(seq), gt.R_WB)
    cols = {}
    for name, cand in candidates.items():
        D = cand.directions(data)
        D = D * _excited(D, cand.directions(noisy) - D)[None, :, None]
        cols[name] = np.einsum("wpcls,wlqs->wpcq", J, D[idx])
    t = seconds(seq.imu.t_ns, seq.t0_ns)
    t0 = t[starts]
    seg = np.floor((t0 - t0[0]) / segment_s).astype(int)
    # Bias is subtracted from the inputs, so its column is minus the summed Jacobian.
    return SeqWindows(seq.name, r, -J.sum(axis=3), cols, t[starts[:, None] + points] - t0[:, None],
                      seg, t0, starts)


def _with_noise(seq: Sequence, seed: int = 0) -> ImuSamples:
    """The samples plus one more draw of the sensor's white noise (fixed seed)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / seq.imu.rate_hz
    n = len(seq.imu)
    g = rng.standard_normal((n, 3)) * seq.noise.gyro_noise / np.sqrt(dt)
    a = rng.standard_normal((n, 3)) * seq.noise.accel_noise / np.sqrt(dt)
    return ImuSamples(seq.imu.t_ns, seq.imu.gyro_radps + g, seq.imu.accel_mps2 + a)


def _excited(D: np.ndarray, D_noise: np.ndarray) -> np.ndarray:
    """(q,) 1 where a parameter's direction varies with the motion at least
    ``EXCITATION`` times more than with sensor noise, else 0.

    A direction made of noise alone (an axis the motion never excites, e.g. a
    multirotor's horizontal specific force) correlates with the residual's own
    noise and would read as a large, "significant" effect; it is not identifiable,
    so its column is dropped (estimate 0, reported as unexcited)."""
    ok = np.all(np.isfinite(D), axis=(1, 2)) & np.all(np.isfinite(D_noise), axis=(1, 2))
    D, D_noise = D[ok], D_noise[ok]  # attitude-based directions are NaN off ground truth
    sig = np.sqrt(np.mean(np.sum((D - D.mean(0)) ** 2, axis=2), axis=0))
    noise = np.sqrt(np.mean(np.sum(D_noise ** 2, axis=2), axis=0))
    return (sig > EXCITATION * noise).astype(float)


def _velocity_projector(t_pts: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(W, P*C, P*C) projections removing the per-window start-velocity error from
    the (weighted) position rows; ``weight`` (P,C) row weights."""
    W, P = t_pts.shape
    C = len(COMPONENTS)
    M = np.tile(np.eye(P * C), (W, 1, 1))
    for c in POSITION:
        a = np.zeros((W, P, C))
        a[:, :, c] = t_pts * weight[None, :, c]
        a = a.reshape(W, P * C)
        M -= np.einsum("wi,wj->wij", a, a) / np.einsum("wi,wi->w", a, a)[:, None, None]
    return M


def _rows(windows: list[SeqWindows], weight: np.ndarray, n_seg: int
          ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Weighted, velocity-projected ``y``, nuisance and candidate rows of all windows."""
    ys, nuis, cand, seg_offset = [], [], {}, 0
    for w in windows:
        W, P, C = w.r.shape
        M = _velocity_projector(w.t_pts, weight)
        wt = weight.reshape(-1)
        ys.append(np.einsum("wij,wj->wi", M, w.r.reshape(W, -1) * wt).reshape(-1))
        N = np.zeros((W, P * C, 6 * n_seg))
        for k in range(W):
            c = 6 * (seg_offset + w.segment[k])
            N[k, :, c:c + 6] = w.bias_cols[k].reshape(P * C, 6)
        nuis.append(np.einsum("wij,wjq->wiq", M, N * wt[None, :, None]).reshape(W * P * C, -1))
        for name, X in w.cand_cols.items():
            Xw = X.reshape(W, P * C, -1) * wt[None, :, None]
            cand.setdefault(name, []).append(np.einsum("wij,wjq->wiq", M, Xw).reshape(W * P * C, -1))
        seg_offset += int(w.segment.max()) + 1
    return (np.concatenate(ys), np.concatenate(nuis),
            {k: np.concatenate(v) for k, v in cand.items()})


def stack(windows: list[SeqWindows], candidates: dict[str, Candidate] | None = None
          ) -> TraceProblem:
    """Stack sequences into one :class:`Design` (segments never span sequences)."""
    P, C = windows[0].r.shape[1:]
    n_seg = sum(int(w.segment.max()) + 1 for w in windows)
    y, nuis, _ = _rows(windows, np.ones((P, C)), n_seg)
    e = (y - nuis @ np.linalg.lstsq(nuis, y, rcond=None)[0]).reshape(-1, P, C)
    # Robust per-row scale of the nuisance-only residual (MAD -> sigma).
    scale = 1.4826 * np.median(np.abs(e - np.median(e, axis=0)), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    y, nuis, cand = _rows(windows, 1.0 / scale, n_seg)
    n_win = [len(w.r) for w in windows]
    group = np.repeat(np.arange(sum(n_win)), P * C)
    series = np.concatenate([np.full(n, i) for i, n in enumerate(n_win)])
    design = Design(y, group, series, nuis, cand)
    return TraceProblem(windows, design, scale, n_seg, candidates or {})


def default_candidates(names: list[str] | None = None) -> dict[str, Candidate]:
    names = list(CANDIDATES) if names is None else names
    return {n: CANDIDATES[n]() for n in names}


def segment_biases(problem: TraceProblem, extra: list[str] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Per-segment bias ``[b_g, b_a]`` (S,6) and their HAC standard errors, from the
    nuisance fitted jointly with the ``extra`` effects. Sign: the bias as the
    sensor adds it (the nuisance coefficient is the bias to subtract, negated)."""
    d = problem.design
    X = np.c_[d.nuisance, *[d.columns[n] for n in extra]] if extra else d.nuisance
    fit = hac_fit(d.y, X, d.group, d.series)
    k = 6 * problem.n_segments
    return -fit.beta[:k].reshape(-1, 6), np.sqrt(np.maximum(np.diag(fit.cov)[:k], 0)).reshape(-1, 6)
