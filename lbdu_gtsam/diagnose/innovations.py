"""Estimator consistency with vision: the MSCKF's innovations, the smoothers' factor errors.

The estimators run on each diagnosed sequence through the runner's problem
(:func:`lbdu_gtsam.runner.build_problem`: same model, tracks and initial state as
``lbdu run``), with the IMU model of the diagnosis (raw, or the learned bias and
noise; the estimators have no Linear-only mode, so ``--mode linear`` runs them raw).
The consistency runs use the IMU as is; :func:`fix_before_after` runs each
estimator twice more on held-out data, before and after the diagnosis's fix, with
the same tracks.

- ``msckf``: every feature tested at the filter's chi^2 gate
  (:class:`~lbdu_gtsam.estimator.Innovations`), ``chi2 = r^T S^-1 r`` against its
  ``dof``. *All tested*: the pooled ``sum chi2 / sum dof``, and a binomial test of
  the count above the 95 % quantile (the gate's rejections: 5 % expected; the
  tracker's outliers add to both). *Accepted*: a test the outliers do not drive.
  Their chi2 is truncated at the gate ``q``, so each one's mean is
  ``E[X | X <= q] = d F_{d+2}(q) / F_d(q)`` and its second moment
  ``d (d+2) F_{d+4}(q) / F_d(q)`` (``F_d`` the chi^2 cdf); the sum is tested against
  the summed means with a normal approximation. A filter that rejects nearly every
  feature has few accepted ones left to test: read that one with the rejections.
- ``smoother`` and ``batch``: the factors' whitened errors at the optimum, grouped
  by kind (:mod:`lbdu_gtsam.smoother.residuals`), each group's ``sum chi2`` against
  its summed first-order dof ``d_i - h_i`` (leverage-corrected; chi^2 with that
  fractional dof). The fixed-lag smoother keeps only its last window, so its
  statistics cover the final ``lag_s`` seconds (the marginal prior of what went
  before is in the linear system, but not tested); the batch covers the whole run.

Each statistic ends in :meth:`lbdu_gtsam.diagnose.stats.Consistency.verdict`:
``HOLDS``, ``FAILS (overconfident)`` (the claimed noise is too small) or ``FAILS
(conservative)``. Features of one update, and factors of one graph, share the state
error, so they are not exactly independent: a verdict near the level is weak.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats as sps

from lbdu_gtsam.choices import Integration
from lbdu_gtsam.diagnose import stats
from lbdu_gtsam.diagnose.calibration import GRAVITY_TERM, ImuCalibration
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import Innovations
from lbdu_gtsam.options import EstimatorOptions
from lbdu_gtsam.types import Sequence

GATE_QUANTILE = 0.95
MIN_TAIL_DOF = 0.5  # factors keeping less dof than this have no usable 95 % quantile
GROUPS = ("imu", "bias", "vision", "prior", "rest")
ESTIMATORS = ("msckf", "smoother", "batch")


@dataclass(frozen=True)
class VisionOptions:
    """``vision``: the runner's ``--vision`` (simulate, tracks:FILE, klt);
    ``options``: the estimators' settings; ``duration_s``: stop the
    estimators this long after the start (None: the whole sequence); ``integration``:
    the estimators' scheme (None: the model's, :func:`lbdu_gtsam.imu_model.bind`)."""

    vision: str = "simulate"
    estimators: tuple[str, ...] = ESTIMATORS
    seed: int = 0
    duration_s: float | None = None
    options: EstimatorOptions = field(default_factory=EstimatorOptions)
    alpha: float = 0.01
    integration: Integration | None = None

    def __post_init__(self) -> None:
        bad = [e for e in self.estimators if e not in ESTIMATORS]
        if bad or not self.estimators:
            raise DataError("--estimators", f"expected some of {', '.join(ESTIMATORS)}, "
                            f"got {', '.join(self.estimators) or 'none'}")


def _row(c: stats.Consistency, alpha: float, **extra) -> dict:
    return {"chi2": c.chi2, "dof": c.dof, "chi2_per_dof": c.ratio, "p": c.p,
            "verdict": c.verdict(alpha) if c.dof else "NOT TESTED (nothing to test)", **extra}


def pooled(chi2: np.ndarray, dof: np.ndarray, alpha: float = 0.01) -> dict:
    """``sum chi2`` against chi^2(``sum dof``); over the items keeping at least
    ``MIN_TAIL_DOF``, the fraction above their own 95 % quantile (0.05 expected) and
    ``median_ratio``, the median of ``chi2_i / median(chi^2(dof_i))`` (1 expected):
    a few gross errors move the sum and the tail, a wrong noise scale moves the median."""
    chi2, dof = np.asarray(chi2, float), np.asarray(dof, float)
    tail = dof >= MIN_TAIL_DOF
    above = chi2[tail] > sps.chi2.ppf(GATE_QUANTILE, dof[tail])
    ok = bool(tail.any())
    return _row(stats.chi2_test(float(chi2.sum()), float(dof.sum())), alpha, n=len(chi2),
                frac_above_q95=float(above.mean()) if ok else float("nan"),
                median_ratio=float(np.median(chi2[tail] / sps.chi2.median(dof[tail])))
                if ok else float("nan"), n_tail=int(tail.sum()))


def gated(chi2: np.ndarray, dof: np.ndarray, alpha: float = 0.01) -> dict:
    """Accepted features' ``sum chi2`` against its expectation under truncation at
    the gate (module doc); ``dof`` here is that expectation, ``chi2_per_dof`` the ratio."""
    chi2, d = np.asarray(chi2, float), np.asarray(dof, float)
    if not len(chi2):
        return _row(stats.Consistency(float("nan"), 0, float("nan")), alpha, n=0)
    q = sps.chi2.ppf(GATE_QUANTILE, d)
    F = sps.chi2.cdf(q, d)
    m1 = d * sps.chi2.cdf(q, d + 2) / F
    m2 = d * (d + 2) * sps.chi2.cdf(q, d + 4) / F
    z = (chi2.sum() - m1.sum()) / np.sqrt(np.sum(m2 - m1 ** 2))
    c = stats.Consistency(float(chi2.sum()), float(m1.sum()), float(2.0 * sps.norm.sf(abs(z))))
    return _row(c, alpha, n=len(chi2), z=float(z))


def exceedances(chi2: np.ndarray, dof: np.ndarray, alpha: float = 0.01) -> dict:
    """Binomial test of the count above the 95 % quantile against 5 % of ``n``;
    ``chi2_per_dof`` here is that count over its expectation."""
    n = len(chi2)
    k = int(np.sum(chi2 > sps.chi2.ppf(GATE_QUANTILE, dof)))
    p = sps.binomtest(k, n, 1.0 - GATE_QUANTILE).pvalue if n else float("nan")
    c = stats.Consistency(float(k), (1.0 - GATE_QUANTILE) * n, float(p))
    return _row(c, alpha, n=n, above=k, frac_above_q95=k / n if n else float("nan"))


def msckf_statistics(inn: Innovations, gate_on: bool, alpha: float = 0.01) -> dict:
    """``all_tested``, ``exceedances`` (the gate's rejections) and ``accepted``
    statistics of the filter's gate record (module doc)."""
    acc = inn.accepted.astype(bool)
    accepted = (gated if gate_on else pooled)(inn.chi2[acc], inn.dof[acc], alpha)
    return {"all_tested": pooled(inn.chi2, inn.dof, alpha),
            "exceedances": exceedances(inn.chi2, inn.dof, alpha), "accepted": accepted,
            "accepted_test": "gate-truncated chi2" if gate_on else "chi2 (gate off)",
            "rejected_fraction": float(1.0 - acc.mean()) if len(acc) else float("nan")}


def factor_statistics(fr, alpha: float = 0.01) -> dict:
    """Per group of :data:`GROUPS`: pooled test of the used factors against their
    leverage-corrected dof; plus the raw dimensions and the unused (invalid) count."""
    out = {}
    for g in GROUPS:
        m = fr.kind == g
        if not m.any():
            continue
        u = m & fr.used
        out[g] = {**pooled(fr.chi2[u], fr.expected_chi2[u], alpha),
                  "dim": int(fr.dim[u].sum()), "unused": int((m & ~fr.used).sum())}
    return out


def _problem(seq: Sequence, vo: VisionOptions, model_dir: str | Path | None, mode: str,
             start_ns: int | None = None):
    from lbdu_gtsam.runner import RunConfig, build_problem

    learned = mode == "learned"
    cfg = RunConfig(data=seq.path, model=Path(model_dir) if learned else None,
                    bias="learned" if learned else "raw", noise="learned" if learned else "fixed",
                    vision=vo.vision, seed=vo.seed, duration_s=vo.duration_s,
                    options=vo.options, start_ns=start_ns, integration=vo.integration)
    return build_problem(cfg, seq)


def _model_note(mode: str) -> str:
    model = "learned bias and noise" if mode == "learned" else "raw"
    return model + (" (the estimators have no Linear-only mode)" if mode == "linear" else "")


def estimator_consistency(seq: Sequence, vo: VisionOptions, model_dir: str | Path | None = None,
                          mode: str = "raw") -> list[dict]:
    """:func:`run_estimators` on the runner's problem for ``seq`` under ``vo``."""
    problem, _ = _problem(seq, vo, model_dir, mode)
    return run_estimators(problem, vo.estimators, vo.alpha, {"model": _model_note(mode)})


def tracks_digest(tracks) -> str:
    """SHA-1 of a :class:`~lbdu_gtsam.vision.tracks.FeatureTracks`' stamps, ids and pixels."""
    h = hashlib.sha1()
    for a in (tracks.frame_t_ns, tracks.obs_frame, tracks.obs_track, tracks.uv_px,
              tracks.xy_norm):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def fix_before_after(seq: Sequence, calib: ImuCalibration, vo: VisionOptions,
                     model_dir: str | Path | None = None, mode: str = "raw",
                     start_ns: int | None = None) -> list[dict]:
    """APE/RPE/AOE of each estimator on ``seq`` from ``start_ns`` (None: the runner's
    start), before and after ``calib``: the IMU as is, then ``calib.apply``-ed.

    The after problem is the before one with the corrected samples, the model bound
    to them and the initial bias the runner's rule gives on them; the tracks (the very
    object) and the options (end stamp, extrinsics) are the before problem's, so the
    two runs differ in the IMU alone. ``gravity_magnitude`` is not a sample term: this
    after-the-fact fix leaves it out (listed in ``not_applied``); a model written with
    ``--write-model`` carries it to the estimators."""
    from lbdu_gtsam.diagnose.pipeline import with_imu

    before, _ = _problem(seq, vo, model_dir, mode, start_ns)
    if before.tracks is None:
        raise DataError("--vision", "the VIO before/after needs feature tracks (not 'none')")
    corrected, _ = _problem(with_imu(seq, calib), dataclasses.replace(vo, vision="none"),
                            model_dir, mode, start_ns)
    after = dataclasses.replace(corrected, tracks=before.tracks, options=before.options,
                                end_ns=before.end_ns)
    notes = {"model": _model_note(mode),
             "applied": [n for n, _ in calib.terms if n != GRAVITY_TERM],
             "not_applied": [n for n, _ in calib.terms if n == GRAVITY_TERM]}
    return run_before_after(seq, vo, before, after, notes)


def run_before_after(seq: Sequence, vo: VisionOptions, before, after, notes: dict
                     ) -> list[dict]:
    """Each estimator of ``vo`` on the ``before`` and ``after`` problems (the same tracks):
    their metrics, spans and the tracks' SHA-1, with ``notes`` on what differs."""
    from lbdu_gtsam.runner import evaluate, load_estimator

    out = []
    for name in vo.estimators:
        entry: dict = {"sequence": seq.name, "estimator": name,
                       "start_s": float(before.x0.t_ns - seq.t0_ns) * 1e-9,
                       "seed": vo.seed, "notes": notes}
        for side, problem in (("before", before), ("after", after)):
            res = load_estimator(name)(problem)
            entry[side] = {"metrics": evaluate(problem.seq, res),
                           "span_s": res.span_s(problem.x0.t_ns),
                           "tracks_sha1": tracks_digest(problem.tracks)}
        out.append(entry)
    return out


@dataclass(frozen=True)
class Estimators:
    """The estimator runs of ``lbdu diagnose --vision``: ``vision`` on the IMU model of
    ``model_dir`` under ``mode`` (a :class:`~lbdu_gtsam.choices.ModelMode`)."""

    vision: VisionOptions
    model_dir: str | Path | None = None
    mode: str = "raw"
    # The raw sequences by name, where the diagnosis reads them through the model's fixed
    # calibration (folded effects): the runner's ``bind`` applies it again, so the
    # estimators get the raw samples (:meth:`_raw`).
    raw: dict[str, Sequence] = field(default_factory=dict)

    def _raw(self, seq: Sequence) -> Sequence:
        r = self.raw.get(seq.name)
        return r if r is not None and len(r.imu) == len(seq.imu) else seq

    def consistency(self, seq: Sequence) -> list[dict]:
        """:func:`estimator_consistency` on the whole of ``seq``, without the fix."""
        return estimator_consistency(self._raw(seq), self.vision, self.model_dir, self.mode)

    def before_after(self, seq: Sequence, calib: ImuCalibration,
                     start_ns: int | None = None) -> list[dict]:
        """:func:`fix_before_after`; for a model that already folds effects, its own
        fix goes after them: M against a temporary M + fix (:mod:`.loop`)."""
        raw = self._raw(seq)
        if raw is seq or self.mode != "learned":
            return fix_before_after(raw, calib, self.vision, self.model_dir, self.mode, start_ns)
        import tempfile

        from lbdu_gtsam.diagnose import fold, loop
        from lbdu_gtsam.fixed_calibration import FixedCalibration, FoldedEffect

        fix = FixedCalibration(tuple(FoldedEffect(n, tuple(map(float, v)), (0.0,) * len(v), (),
                                                  "diagnosis fix") for n, v in calib.terms))
        with tempfile.TemporaryDirectory(prefix="lbdu-fix-") as tmp:
            m2 = fold.write_model(self.model_dir, Path(tmp) / "m2", fix)
            return loop.vio_before_after(raw, self.vision, Path(self.model_dir), m2, start_ns)


def run_estimators(problem, estimators: tuple[str, ...], alpha: float = 0.01,
                   notes: dict | None = None) -> list[dict]:
    """One entry per estimator run on ``problem`` (an
    :class:`~lbdu_gtsam.estimator.EstimationProblem` with tracks): its statistics
    (module doc), APE/RPE against the ground truth and what they cover (``notes``)."""
    from lbdu_gtsam.runner import evaluate, load_estimator
    from lbdu_gtsam.smoother.batch import optimize_batch
    from lbdu_gtsam.smoother.fixed_lag import FixedLagVio
    from lbdu_gtsam.smoother.residuals import factor_residuals

    if problem.tracks is None:
        raise DataError("--vision", "estimator consistency needs feature tracks (not 'none')")
    out = []
    for name in estimators:
        entry: dict = {"sequence": problem.seq.name, "estimator": name, "notes": dict(notes or {})}
        if name == "msckf":
            res = load_estimator(name)(problem)
            gate_on = problem.options.msckf.chi2_gate
            entry["msckf"] = msckf_statistics(res.innovations, gate_on, alpha)
            entry["notes"]["covers"] = "every feature tested at the gate, whole run"
        elif name == "smoother":
            fl = FixedLagVio(problem)
            res = fl.run()
            if fl.smoother is None:
                entry["notes"]["covers"] = "nothing: the run ended without a window"
            else:
                fr = factor_residuals(fl.smoother.getFactors(), fl.smoother.calculateEstimate())
                entry["factors"] = factor_statistics(fr, alpha)
                entry["notes"]["covers"] = (
                    f"the final fixed-lag window only (last {fl.opts.lag_s:g} s; earlier "
                    "factors are marginalized and their errors are gone)")
                entry["notes"]["resets"] = len(res.resets)
        else:
            res, graph, est = optimize_batch(problem)
            entry["factors"] = factor_statistics(factor_residuals(graph, est), alpha)
            entry["notes"]["covers"] = "the whole run's graph at the LM optimum"
            if res.batch_failed:
                entry["notes"]["covers"] = f"the initial values: LM failed ({res.batch_failed})"
        entry["metrics"] = evaluate(problem.seq, res)
        entry["span_s"] = res.span_s(problem.x0.t_ns)
        out.append(entry)
    return out


def claims(entries: list[dict]) -> list[str]:
    """Plain sentences: is each estimator's noise claim borne out on this data."""
    def line(what: str, d: dict, dof_name: str = "dof") -> str:
        return (f"{what}: {d['verdict']} (chi2/{dof_name} = {d['chi2_per_dof']:.3g}, "
                f"n = {d['n']}, p = {d['p']:.2g})")

    out = []
    for e in entries:
        where = f"{e['estimator']} on {e['sequence']}"
        if "msckf" in e:
            m = e["msckf"]
            dof_name = "E (gate-truncated)" if m["accepted_test"].startswith("gate") else "dof"
            out.append(line(f"{where}: visual noise claim (accepted features)", m["accepted"],
                            dof_name))
            x = m["exceedances"]
            out.append(f"{where}: visual noise claim (features above the 95 % quantile): "
                       f"{x['verdict']} ({100 * x['frac_above_q95']:.1f} % of n = {x['n']}, 5 % "
                       f"expected, p = {x['p']:.2g}; tracker outliers add to it); all tested: "
                       f"chi2/dof = {m['all_tested']['chi2_per_dof']:.3g}, median ratio "
                       f"{m['all_tested']['median_ratio']:.3g}")
        for g, d in e.get("factors", {}).items():
            tail = (f"; {100 * d['frac_above_q95']:.1f} % above their 95 % quantile (5 % "
                    f"expected), median ratio {d['median_ratio']:.3g} (1 expected)"
                    if d["n_tail"] else f"; each keeps < {MIN_TAIL_DOF:g} dof, no tail test")
            out.append(line(f"{where}: {g} factors", d, "dof (leverage-corrected)") + tail)
    return out
