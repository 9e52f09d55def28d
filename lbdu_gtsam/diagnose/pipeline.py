"""The diagnosis loop: residuals, statistics, tracing, fix, before/after.

1. Trace the residuals of the ``data`` sequences onto the candidate catalogue
   (:func:`trace`, forward selection with Holm-corrected HAC tests).
2. Fit the fix: the same tracing on the ``train`` sequences, or, without them,
   on the first half of each data sequence; the accepted effects' joint estimates
   become an :class:`ImuCalibration`, less any whose fitted value does not lower the
   held-out residuals (:func:`~lbdu_gtsam.diagnose.regression.held_out_gate`; on real
   V1_01 under the shipped model an accel bias ramp fitted on the first half raised
   the second half's RSS by 13 %, and folded with the two effects that lowered it, made
   the MSCKF's APE there 50-100 % worse).
3. Evaluate on held-out data only (the data sequences when ``train`` is given,
   else the second halves): open-loop AOE/APE over fixed horizons, before and
   after the fix (its sample terms applied to the samples, a fitted
   ``gravity_magnitude`` as the integration's gravity). In both cases the
   per-segment bias is re-estimated on the evaluated data (it is a nuisance an
   estimator tracks online), so the numbers compare the calibration alone.
4. With vision (``vio``, an :class:`~lbdu_gtsam.diagnose.innovations.Estimators`):
   the estimators' consistency on the whole data sequences (without the fix), and
   ``before_after_vio``: each estimator on the same held-out data twice, the IMU as
   is and with the fix, same tracks, seed and start (the second half's first sample
   where the halves are used: pose and velocity from the ground truth, the bias by
   the runner's rule at the sequence's own start, carried there by the model). Each
   run holds its APE/RPE/AOE (``lbdu_gtsam.runner.evaluate``) and the tracks' SHA-1;
   without an accepted effect the entry says there is nothing to compare.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from lbdu_gtsam.diagnose import reference, stats
from lbdu_gtsam.diagnose.calibration import GRAVITY_TERM, ImuCalibration
from lbdu_gtsam.diagnose.candidates import CANDIDATES
from lbdu_gtsam.fixed_calibration import FixedCalibration, FoldedEffect
from lbdu_gtsam.diagnose.regression import (GateRow, Selection, forward_select,
                                            held_out_gate, joint_estimates, nested_tests)
from lbdu_gtsam.diagnose.residuals import (InputModel, RawInputs, gt_at_imu, window_residuals,
                                           window_starts, window_steps)
from lbdu_gtsam.diagnose.trace import (TraceProblem, default_candidates, segment_biases,
                                       seq_windows, stack)
from lbdu_gtsam.progress import progress
from lbdu_gtsam.types import GRAVITY_MPS2, GroundTruth, Sequence

if TYPE_CHECKING:
    from lbdu_gtsam.diagnose.bindings import ModelBinding
    from lbdu_gtsam.diagnose.innovations import Estimators

ModelFactory = Callable[[Sequence], InputModel]


def raw_model(seq: Sequence) -> InputModel:
    return RawInputs(seq.noise)


@dataclass(frozen=True)
class Options:
    """``trace_window_s``: window of the regression; ``segment_s``: bias nuisance
    segment; ``alpha``: family-wise level (Holm); ``stat_windows_s``: windows of the
    residual statistics; ``horizons_s``: open-loop evaluation horizons."""

    trace_window_s: float = 1.0
    segment_s: float = 20.0
    alpha: float = 0.01
    max_effects: int = 3
    stat_windows_s: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
    horizons_s: tuple[float, ...] = (1.0, 5.0)
    candidates: tuple[str, ...] | None = None


def with_imu(seq: Sequence, calib: ImuCalibration | None, span: tuple[int, int] | None = None
             ) -> Sequence:
    """``seq`` restricted to the sample ``span`` and with ``calib`` applied."""
    imu = seq.imu if span is None else seq.imu.slice(*span)
    if calib is not None and calib.terms:
        imu = calib.apply(imu)
    return dataclasses.replace(seq, imu=imu)


def trace(seqs: list[Sequence], opts: Options = Options(), model: ModelFactory = raw_model,
          gravity: float = GRAVITY_MPS2) -> tuple[TraceProblem, Selection]:
    """Stacked tracing problem of ``seqs`` and its forward selection; ``gravity``
    (m/s^2) the magnitude the residuals integrate with."""
    cands = default_candidates(None if opts.candidates is None else list(opts.candidates))
    wins = [seq_windows(s, model(s), window_steps(s, opts.trace_window_s), opts.segment_s,
                        cands, gravity=gravity)
            for s in progress(seqs, "diagnose: trace", unit="seq")]
    problem = stack(wins, cands)
    return problem, forward_select(problem.design, opts.alpha, opts.max_effects)


def calibration_of(sel: Selection) -> ImuCalibration:
    return ImuCalibration([(t.name, np.asarray(t.theta)) for t in sel.accepted])


class SegmentBias:
    """Per-segment bias of each traced sequence, fitted jointly with the accepted
    effects on the trace windows; looked up by time for windows of any length."""

    def __init__(self, problem: TraceProblem, sel: Selection, segment_s: float) -> None:
        b, self.stderr = segment_biases(problem, [t.name for t in sel.accepted])
        self.segment_s = segment_s
        self._by_seq, k = {}, 0
        for w in problem.windows:
            n = int(w.segment.max()) + 1
            self._by_seq[w.name] = (w.t0_s[0], b[k:k + n], self.stderr[k:k + n])
            k += n

    def at(self, name: str, t0_s: np.ndarray) -> np.ndarray:
        """(W,6) bias of sequence ``name`` for windows starting at ``t0_s``."""
        t_first, b, _ = self._by_seq[name]
        i = np.clip(np.floor((t0_s - t_first) / self.segment_s).astype(int), 0, len(b) - 1)
        return b[i]

    def segments(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self._by_seq[name][1:]


def _windows(seq: Sequence, window_s: float) -> tuple[np.ndarray, int]:
    L = window_steps(seq, window_s)
    return window_starts(gt_at_imu(seq).ok, L), L


def open_loop_errors(seq: Sequence, horizon_s: float, bias: SegmentBias,
                     model: ModelFactory = raw_model, gravity: float = GRAVITY_MPS2) -> dict:
    """RMS end-of-horizon errors of open-loop integration from the ground-truth state,
    with the per-segment bias and ``gravity`` (m/s^2): ``aoe_deg`` (|e_R|), ``ape_m``
    (|e_p|), ``n`` windows."""
    m = model(seq)
    starts, L = _windows(seq, horizon_s)
    gt = gt_at_imu(seq)
    t0 = (seq.imu.t_ns[starts] - seq.t0_ns) * 1e-9
    wr = window_residuals(seq, gt, starts, L, m, bias=bias.at(seq.name, t0), with_cov=False,
                          gravity=gravity)
    return {"aoe_deg": float(np.degrees(np.sqrt(np.mean(np.sum(wr.r[:, :3] ** 2, 1))))),
            "ape_m": float(np.sqrt(np.mean(np.sum(wr.r[:, 6:] ** 2, 1)))), "n": len(starts)}


def _whiten(r: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-block whitening of (W,9) residuals by their (W,9,9) covariance's 3x3 blocks."""
    z = np.empty_like(r)
    for b in range(3):
        s = slice(3 * b, 3 * b + 3)
        Lc = np.linalg.cholesky(cov[:, s, s] + 1e-30 * np.eye(3))
        z[:, s] = np.linalg.solve(Lc, r[:, s, None])[..., 0]
    return z


def residual_statistics(seqs: list[Sequence], window_s: float, bias: SegmentBias,
                        model: ModelFactory = raw_model, gravity: float = GRAVITY_MPS2) -> dict:
    """Mean/trend, whiteness, consistency and spectrum of end-of-window residuals after
    the per-segment bias, pooled over ``seqs``; plus the bias-walk check (steps of the
    segment biases against the claimed walk)."""
    rs, zs, ts, ser, steps_g, steps_a = [], [], [], [], [], []
    for i, seq in enumerate(seqs):
        m = model(seq)
        starts, L = _windows(seq, window_s)
        t0 = (seq.imu.t_ns[starts] - seq.t0_ns) * 1e-9
        wr = window_residuals(seq, gt_at_imu(seq), starts, L, m, bias=bias.at(seq.name, t0),
                              gravity=gravity)
        b_seg, se_seg = bias.segments(seq.name)
        segment_s = bias.segment_s
        rs.append(wr.r), zs.append(_whiten(wr.r, wr.cov)), ts.append(wr.t0_s)
        ser.append(np.full(len(starts), i))
        # Adjacent segment means of a random walk differ with variance 2 T q / 3.
        walk = m.walk_psd   # the model's claim (a learned walk, or the datasheet's)
        if len(b_seg) > 1:
            var = 2.0 * segment_s * walk / 3.0 + se_seg[1:] ** 2 + se_seg[:-1] ** 2
            z = np.diff(b_seg, axis=0) / np.sqrt(var)
            steps_g.append(z[:, :3]), steps_a.append(z[:, 3:])
    r, z, t, series = (np.concatenate(x) for x in (rs, zs, ts, ser))
    rate = 1.0 / window_s
    out: dict = {"window_s": window_s, "n_windows": len(r), "blocks": {}}
    lags = max(1, min(10, len(r) // 5))
    for b, name in enumerate(("R", "v", "p")):
        s = slice(3 * b, 3 * b + 3)
        cons = stats.consistency(z[:, s])
        axes = []
        for a in range(3):
            mt = stats.mean_trend(t, r[:, 3 * b + a], series)
            q, p_lb = stats.ljung_box(z[:, 3 * b + a], lags)
            sp = stats.spectrum(z[:, 3 * b + a], rate)
            axes.append({"mean": mt.mean, "mean_se": mt.mean_se, "mean_p": mt.mean_p,
                         "slope_per_s": mt.slope, "slope_p": mt.slope_p,
                         "ljung_box_q": q, "ljung_box_p": p_lb, "lags": lags,
                         "spectrum_peak_hz": sp.peak_hz, "spectral_flatness": sp.flatness,
                         "rms": float(np.sqrt(np.mean(r[:, 3 * b + a] ** 2)))})
        out["blocks"][name] = {"chi2": cons.chi2, "dof": cons.dof, "chi2_per_dof": cons.ratio,
                               "p": cons.p, "verdict": cons.verdict(), "axes": axes}
    for key, st in (("gyro_walk", steps_g), ("accel_walk", steps_a)):
        c = stats.consistency(np.concatenate(st)) if st else stats.Consistency(float("nan"), 0,
                                                                                float("nan"))
        out[key] = {"chi2": c.chi2, "dof": c.dof, "chi2_per_dof": c.ratio, "p": c.p,
                    "verdict": c.verdict() if c.dof else "NOT TESTED (one segment)"}
    return out


CLAIM_WINDOWS_S = (0.2, 1.0, 5.0)  # the horizons a noise claim must hold at


def claims(stats: list[dict]) -> list[str]:
    """Plain sentences on the model's claims: its gyro and accel noise at each window of
    ``stats`` (:func:`residual_statistics`, one per window length) whose length is in
    :data:`CLAIM_WINDOWS_S`, and its two bias walks (segment steps: one test, whatever
    the window)."""
    def line(what: str, d: dict) -> str:
        return (f"{what}: {d['verdict']} (chi2/dof = {d['chi2_per_dof']:.2f}, dof = {d['dof']}, "
                f"p = {d['p']:.2g})")
    at = [st for st in stats if st["window_s"] in CLAIM_WINDOWS_S]
    out = [line(f"{sensor} noise claim ({st['window_s']:g} s windows, {row})", st["blocks"][b])
           for sensor, row, b in (("gyro", "e_R", "R"), ("accel", "e_v", "v")) for st in at]
    walk = stats[0]
    return out + [line("gyro bias-walk claim (segment-to-segment bias steps)", walk["gyro_walk"]),
                  line("accel bias-walk claim (segment-to-segment bias steps)",
                       walk["accel_walk"])]


def _effect_rows(tests, accepted: set[str]) -> list[dict]:
    rows = []
    for rank, t in enumerate(tests):
        c = CANDIDATES[t.name]
        rows.append({"rank": rank + 1, "name": t.name, "unit": c.unit,
                     "axes": [{"axis": lab, "estimate": float(v), "stderr": float(e)}
                              for lab, v, e in zip(c.labels, t.theta, t.stderr)],
                     "f": t.f, "p_value": t.p, "p_holm": t.p_holm,
                     "explained_variance": t.explained, "accepted": t.name in accepted})
    return rows


@dataclass
class Diagnosis:
    """Everything the report needs; ``json`` is ``diagnosis.json``."""

    json: dict
    calibration: ImuCalibration
    problem: TraceProblem
    selection: Selection
    fix: FixedCalibration = FixedCalibration()  # the calibration with stderr and provenance


def diagnose(data: list[Sequence], train: list[Sequence] | None = None,
             opts: Options = Options(), model: ModelFactory = raw_model,
             model_name: str = "raw", vio: Estimators | None = None,
             gravity: float = GRAVITY_MPS2,
             second_gt: dict[str, GroundTruth] | None = None) -> Diagnosis:
    """The whole loop (module docstring). ``data``/``train`` need ground truth.
    ``vio``: the estimators to run with vision, or None; ``gravity``: the model's
    gravity magnitude, m/s^2 (a folded ``gravity_magnitude``, else 9.81);
    ``second_gt``: a second, independent ground truth per data sequence name, to split
    the claims' residuals between the IMU and the references
    (:mod:`~lbdu_gtsam.diagnose.reference`)."""
    problem, sel = trace(data, opts, model, gravity)
    accepted = {t.name for t in sel.accepted}
    first = sel.tests[0] if sel.tests else []
    split = _split(data, train)
    fit_problem, fit_sel = trace(split.fit, opts, model, gravity)
    # The fix is the accepted effects', their values fitted on the fitting data alone, so
    # the held-out comparison tests values it never saw.
    names = [t.name for t in sel.accepted]
    fits = dict(zip(names, joint_estimates(fit_problem.design, names)))
    gate = _gate(split.evaluate, fits, opts, model, gravity)
    folded = [g.name for g in gate if g.folded]
    calib = ImuCalibration([(n, fits[n][0]) for n in folded])
    fix = FixedCalibration(tuple(
        FoldedEffect(n, tuple(map(float, fits[n][0])), tuple(map(float, fits[n][1])),
                     tuple(s.name for s in split.fit), split.described) for n in folded))
    before_after, after_tests = _evaluate_fix(split.evaluate, calib, opts, model, gravity)
    # Bias for the statistics: the nuisance only, so unexplained effects stay visible.
    bias_data = SegmentBias(problem, Selection(), opts.segment_s)
    st_before = [residual_statistics(data, w, bias_data, model, gravity)
                 for w in opts.stat_windows_s]
    doc = {
        "data": [s.name for s in data], "train": [s.name for s in train] if train else [],
        "model": model_name, "options": dataclasses.asdict(opts),
        "method": {"rows": "e_R and e_p at window quarter points, per-window start-velocity "
                           "error projected out",
                   "nuisance": f"constant gyro+accel bias per {opts.segment_s:g} s segment",
                   "test": "HAC (Newey-West over windows) Wald F per candidate, Holm-Bonferroni, "
                           "forward selection", "alpha": opts.alpha},
        "ranked_effects": _effect_rows(first, accepted),
        "accepted": [t.name for t in sel.accepted],
        "accepted_joint": _effect_rows(sel.accepted, accepted),
        "fix": {"fitted_on": split.described, "fit_accepted": [t.name for t in fit_sel.accepted],
                "held_out_gate": [dataclasses.asdict(g) for g in gate],
                "not_folded": [g.name for g in gate if not g.folded],
                **calib.to_json(), "effects": fix.to_json()["effects"]},
        "before_after_open_loop": before_after,
        "after_fix_remaining": _effect_rows(after_tests, set()),
        "statistics": st_before,
        "claims": claims(st_before),
        "vio": "not run (no --vision): open-loop IMU integration only",
        "before_after_vio": "not run (no --vision)",
    }
    if second_gt:
        rows = reference.reference_split(data, second_gt, CLAIM_WINDOWS_S, bias_data, model,
                                         gravity)
        doc["reference_split"] = rows
        doc["claims"] = doc["claims"] + reference.claims(rows)
    if vio is not None:
        doc["vio"], doc["before_after_vio"] = _vio_sections(vio, data, calib, split)
    return Diagnosis(doc, calib, problem, sel, fix)


def diagnose_raw(data: list[Sequence], train: list[Sequence] | None, opts: Options,
                 binding: ModelBinding, model_name: str, vio: Estimators | None = None,
                 second_gt: dict[str, GroundTruth] | None = None) -> Diagnosis:
    """:func:`diagnose` of raw sequences under ``binding``: each sequence with the
    model's fixed calibration (folded effects) removed first, the residuals integrated
    with the model's gravity, as the model's stages read them."""
    fix = binding.calibrate
    return diagnose([fix(s) for s in data], [fix(s) for s in train] if train else None, opts,
                    binding, model_name, vio, binding.gravity_mps2, second_gt)


@dataclass(frozen=True)
class _Split:
    """Where the fix is fitted (``fit``) and evaluated open-loop (``evaluate``); ``held_out``:
    the (sequence, estimator start stamp or None) pairs of the VIO before/after runs;
    ``evaluated`` and ``described`` say so in words."""

    fit: list[Sequence]
    evaluate: list[Sequence]
    held_out: list[tuple[Sequence, int | None]]
    evaluated: str
    described: str


def _split(data: list[Sequence], train: list[Sequence] | None) -> _Split:
    if train:
        evaluated = "the --data sequences"
        return _Split(train, data, [(s, None) for s in data], evaluated,
                      f"fit on --train sequences, evaluated on {evaluated}")
    halves = [(len(s.imu) // 2) for s in data]
    evaluated = "the second half of each --data sequence"
    return _Split([with_imu(s, None, (0, h)) for s, h in zip(data, halves)],
                  [with_imu(s, None, (h, len(s.imu))) for s, h in zip(data, halves)],
                  # The whole sequence, started at the half: the runner's initial-bias rule
                  # needs the sequence's own start (EuRoC's at rest), not the middle of the motion.
                  [(s, int(s.imu.t_ns[h])) for s, h in zip(data, halves)], evaluated,
                  f"fit on the first half of each --data sequence, evaluated on {evaluated}")


def _gate(eval_seqs: list[Sequence], fits: dict[str, tuple[np.ndarray, np.ndarray]],
          opts: Options, model: ModelFactory, gravity: float) -> list[GateRow]:
    """:func:`held_out_gate` of the effects fitted elsewhere (``fits``: name ->
    (theta, stderr)) on the evaluated sequences' residuals."""
    if not fits:
        return []
    only = Options(**{**dataclasses.asdict(opts), "candidates": tuple(fits)})
    design = trace(eval_seqs, only, model, gravity)[0].design
    return held_out_gate(design, {n: theta for n, (theta, _) in fits.items()})


def _evaluate_fix(eval_seqs: list[Sequence], calib: ImuCalibration, opts: Options,
                  model: ModelFactory, gravity: float = GRAVITY_MPS2) -> tuple[list[dict], list]:
    """Open-loop errors of ``eval_seqs`` per horizon before and after ``calib``, and the
    candidate tests of the residual structure left after it (at the trace window)."""
    after_seqs = [with_imu(s, calib) for s in eval_seqs]
    no_effect = Options(**{**dataclasses.asdict(opts), "candidates": ()})
    p_before = trace(eval_seqs, no_effect, model, gravity)[0]
    # The fitted gravity is not a property of the samples: the after-side integrates with it.
    g_after = gravity + calib.gravity_mps2 - GRAVITY_MPS2
    p_after = trace(after_seqs, opts, model, g_after)[0]
    bias_before = SegmentBias(p_before, Selection(), opts.segment_s)
    bias_after = SegmentBias(p_after, Selection(), opts.segment_s)
    before_after = []
    for sb, sa in zip(eval_seqs, after_seqs):
        for h in opts.horizons_s:
            before_after.append({"sequence": sb.name, "horizon_s": h,
                                 "before": open_loop_errors(sb, h, bias_before, model,
                                                           gravity),
                                 "after": open_loop_errors(sa, h, bias_after, model, g_after)})
    after_tests = (nested_tests(p_after.design, p_after.design.nuisance,
                                list(p_after.design.columns)) if calib.terms else [])
    return before_after, after_tests


def _vio_sections(vio: Estimators, data: list[Sequence], calib: ImuCalibration,
                  split: _Split) -> tuple[dict, dict | str]:
    """``diagnosis.json``'s ``vio`` (the estimators' consistency on ``data``, without the
    fix) and ``before_after_vio`` (each estimator on the held-out data without and with it)."""
    from lbdu_gtsam.diagnose import innovations

    runs = [e for s in data for e in vio.consistency(s)]
    consistency = {"runs": runs, "claims": innovations.claims(runs),
                   "note": "estimators run on the --data sequences (span per run), "
                           "without the fix"}
    if any(n != GRAVITY_TERM for n, _ in calib.terms):
        return consistency, {
            "evaluated_on": split.evaluated, "vision": vio.vision.vision,
            "runs": [e for s, t in split.held_out for e in vio.before_after(s, calib, t)]}
    return consistency, ("no fix: nothing to compare" if not calib.terms else
                         "no fix the estimators apply (gravity_magnitude only; "
                         "their gravity is fixed): nothing to compare")
