"""The loop report: model M against M2 (M plus the folded fix) on the held-out split.

``diagnosis.json``'s ``loop`` and report.md's last section, written by
``lbdu diagnose --model M --write-model M2``. Both sides read the same raw
held-out samples and go through their own model directory's measurement path
(:meth:`~lbdu_gtsam.diagnose.bindings.ModelBinding.calibrate`, ``bind``), M2 read
back from disk, so the comparison tests the written model, not the in-memory fix.
Per side:

- ``residuals``: chi^2/dof of the e_R, e_v, e_p window residuals at the trace window
  after the per-segment bias nuisance (:func:`~.pipeline.residual_statistics`);
- ``effects``: the catalogue's tests on the held-out data (rank, F, Holm p) and
  what forward selection accepts;
- ``open_loop``: RMS AOE/APE over 1 s and 5 s windows (the per-segment bias
  re-estimated, as the pipeline's before/after), and over the whole evaluated span
  from its first ground-truth sample (the model's own bias only, no nuisance);
- ``vio``: APE/RPE of each estimator from the same start with the same tracks
  (the very object), seed and options.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from lbdu_gtsam.diagnose.bindings import ModelBinding
from lbdu_gtsam.diagnose.pipeline import (Options, SegmentBias, _effect_rows, _split,
                                          open_loop_errors, residual_statistics, trace)
from lbdu_gtsam.diagnose.regression import Selection
from lbdu_gtsam.diagnose.residuals import gt_at_imu, window_residuals
from lbdu_gtsam.types import Sequence


def whole_span_errors(seq: Sequence, binding: ModelBinding) -> dict:
    """Open-loop error at the end of the longest ground-truth-covered run of ``seq``
    (already calibrated by ``binding``) from its first sample: ``aoe_deg``, ``ape_m``,
    ``span_s``; the model's bias only (no per-segment nuisance)."""
    gt = gt_at_imu(seq)
    ok = np.r_[False, gt.ok, False]
    edges = np.flatnonzero(np.diff(ok.astype(int)))
    runs = edges.reshape(-1, 2)
    i0, i1 = runs[np.argmax(runs[:, 1] - runs[:, 0])]
    L = int(i1 - i0 - 1)
    wr = window_residuals(seq, gt, np.array([i0]), L, binding(seq), with_cov=False,
                          gravity=binding.gravity_mps2)
    return {"aoe_deg": float(np.degrees(np.linalg.norm(wr.r[0, :3]))),
            "ape_m": float(np.linalg.norm(wr.r[0, 6:])), "span_s": wr.duration_s}


def _side(data: list[Sequence], train: list[Sequence] | None, binding: ModelBinding,
          opts: Options) -> dict:
    """Residual statistics, effect tests and open-loop errors of the held-out part of raw
    ``data`` under ``binding``. The whole sequences are calibrated, then split: a bias
    ramp runs from the sequence's first sample, as where it was fitted."""
    seqs = _split([binding.calibrate(s) for s in data], train).evaluate
    g = binding.gravity_mps2
    problem, sel = trace(seqs, opts, binding, g)
    bias = SegmentBias(problem, Selection(), opts.segment_s)
    st = residual_statistics(seqs, opts.trace_window_s, bias, binding, g)
    accepted = {t.name for t in sel.accepted}
    open_loop = [{"sequence": s.name, "horizon_s": h, **open_loop_errors(s, h, bias, binding, g)}
                 for s in seqs for h in opts.horizons_s]
    open_loop += [{"sequence": s.name, "horizon_s": "whole", **whole_span_errors(s, binding)}
                  for s in seqs]
    return {"residuals": {b: {k: st["blocks"][b][k] for k in ("chi2_per_dof", "dof", "verdict")}
                          for b in ("R", "v", "p")},
            "window_s": opts.trace_window_s,
            "effects": _effect_rows(sel.tests[0] if sel.tests else [], accepted),
            "accepted": [t.name for t in sel.accepted], "open_loop": open_loop,
            "gravity_mps2": g}


def vio_before_after(seq: Sequence, vo, m_dir: Path, m2_dir: Path,
                     start_ns: int | None = None) -> list[dict]:
    """Each estimator of ``vo`` on raw ``seq`` from ``start_ns`` under M and under M2
    (learned bias and noise), the tracks of M's problem reused for M2's; ``notes`` say
    which folded effects M2 adds."""
    from lbdu_gtsam.model_dir import load_model

    n_m = len(load_model(m_dir).calibration.effects)
    added = [e.name for e in load_model(m2_dir).calibration.effects[n_m:]]
    from lbdu_gtsam.diagnose.innovations import _problem, run_before_after

    before, _ = _problem(seq, vo, m_dir, "learned", start_ns)
    after, _ = _problem(seq, dataclasses.replace(vo, vision="none"), m2_dir, "learned", start_ns)
    after = dataclasses.replace(after, tracks=before.tracks, options=before.options,
                                end_ns=before.end_ns)
    notes = {"model": "learned bias and noise: M, then M2", "applied": added, "not_applied": []}
    return run_before_after(seq, vo, before, after, notes)


def compare(data: list[Sequence], train: list[Sequence] | None, before: ModelBinding,
            after: ModelBinding, opts: Options, m_dir: str | Path, m2_dir: str | Path,
            vo=None) -> dict:
    """The loop report (module doc) of raw ``data`` (``train``: as the diagnosis split
    them); ``vo``: the estimators' :class:`~.innovations.VisionOptions`, or None."""
    split = _split(data, train)
    doc = {"evaluated_on": split.evaluated, "before_model": str(m_dir),
           "after_model": str(m2_dir),
           "before": _side(data, train, before, opts), "after": _side(data, train, after, opts)}
    if vo is None:
        doc["vio"] = "not run (no --vision)"
    elif after.mode != "learned":
        doc["vio"] = "not run: the estimators use the model in --mode learned only"
    else:
        doc["vio"] = [e for s, t in split.held_out
                      for e in vio_before_after(s, vo, Path(m_dir), Path(m2_dir), t)]
    return doc


def markdown(doc: dict) -> list[str]:
    """report.md's loop section."""
    b, a = doc["before"], doc["after"]
    out = ["", "## The loop: M against M2 on the held-out data", "",
           f"M = `{doc['before_model']}`, M2 = `{doc['after_model']}` (M plus the folded fix), "
           f"both on {doc['evaluated_on']}, each through its own model directory.", "",
           f"| residual ({b['window_s']:g} s windows) | chi2/dof M | chi2/dof M2 |", "|---|---|---|"]
    out += [f"| e_{k} | {b['residuals'][k]['chi2_per_dof']:.3g} | "
            f"{a['residuals'][k]['chi2_per_dof']:.3g} |" for k in ("R", "v", "p")]
    out += ["", f"Accepted on the held-out data: M {', '.join(b['accepted']) or 'none'}; "
            f"M2 {', '.join(a['accepted']) or 'none'}.", "",
            "| effect | F (M) | p Holm (M) | F (M2) | p Holm (M2) |", "|---|---|---|---|---|"]
    after_rows = {r["name"]: r for r in a["effects"]}
    for r in b["effects"]:
        r2 = after_rows.get(r["name"], {})
        out.append(f"| {r['name']} | {r['f']:.3g} | {r['p_holm']:.2g} | "
                   f"{r2.get('f', float('nan')):.3g} | {r2.get('p_holm', float('nan')):.2g} |")
    out += ["", "| sequence | horizon | AOE M deg | AOE M2 deg | APE M m | APE M2 m |",
            "|---|---|---|---|---|---|"]
    for x, y in zip(b["open_loop"], a["open_loop"]):
        h = x["horizon_s"] if x["horizon_s"] == "whole" else f"{x['horizon_s']:g} s"
        out.append(f"| {x['sequence']} | {h} | {x['aoe_deg']:.4g} | {y['aoe_deg']:.4g} | "
                   f"{x['ape_m']:.4g} | {y['ape_m']:.4g} |")
    if isinstance(doc["vio"], str):
        return out + ["", f"VIO: {doc['vio']}."]
    out += ["", "| sequence | estimator | start s | APE M m | APE M2 m | RPE M m | RPE M2 m |",
            "|---|---|---|---|---|---|---|"]
    for e in doc["vio"]:
        m0, m1 = e["before"]["metrics"], e["after"]["metrics"]
        cells = [f"{m.get(k, float('nan')):.4g}" for k in ("ape_m", "rpe_m") for m in (m0, m1)]
        out.append(f"| {e['sequence']} | {e['estimator']} | {e['start_s']:.1f} | "
                   + " | ".join(cells) + " |")
    return out
