"""``tables.md`` and the figures of an experiment run directory, from its saved files only.

Reads ``config.json``, ``metrics.json`` and the cells' ``series.npz``
(:mod:`lbdu_gtsam.eval.cells`); never the data, never an estimator. So
``lbdu report RUN_DIR`` regenerates exactly what ``lbdu experiment`` wrote. The
``tables_*`` and ``figures_*`` functions are the paper experiments' own, named on
their :class:`lbdu_gtsam.eval.experiments.Experiment`.

Layout: in every table a method's cell is the median over repeats with
[min, max]; the lowest median of a row is bold unless the table says otherwise;
"red. %" is the reduction of the proposed method against the baseline
``100 (baseline - proposed) / baseline`` on the medians.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval import figures
from lbdu_gtsam.eval.cells import SERIES
from lbdu_gtsam.eval.labels import LEARNED_LEARNED, MODE_LABELS, RAW_FIXED, short_name
from lbdu_gtsam.eval.grid import Cell, cell_from_json
from lbdu_gtsam.eval.tables import method_table, summarize

METRICS = {"APE": "ape_m", "AOE": "aoe_deg", "RPE": "rpe_m", "ROE": "roe_deg",
           "rec. RPE": "recovery_rpe_m", "NEES pos": "nees_pos_mean",
           "NEES rot": "nees_rot_mean", "RTF": "realtime_factor",
           "AOE mean": "aoe_mean_deg", "AOE max": "aoe_max_deg", "pos mean": "pos_mean_m"}
DATASET_LABELS = {"euroc": "EuRoC", "tumvi": "TUM-VI", "sim": "simulated"}
FIG_DIR = "figures"


class Rows:
    """The finished cells of a run, with lookups by cell fields."""

    def __init__(self, run_dir: Path) -> None:
        self.dir = Path(run_dir)
        self.config = _read_json(self.dir / "config.json")
        doc = _read_json(self.dir / "metrics.json")
        self.rows: list[tuple[Cell, dict]] = [(cell_from_json(r["cell"]), r["metrics"])
                                              for r in doc["cells"]]
        self.failed: list[dict] = doc.get("failed", [])
        self.fig_dir = self.dir / FIG_DIR       # where the figures are drawn
        self.missing: list[Path] = []           # finished cells' series.npz not found

    def where(self, **kw) -> list[tuple[Cell, dict]]:
        return [(c, m) for c, m in self.rows if all(_field(c, k) == v for k, v in kw.items())]

    def values(self, metric: str, **kw) -> list[float]:
        """The metric over repeats of the cells matching ``kw`` (None-free)."""
        out = []
        for _, m in self.where(**kw):
            v = m.get("timing", {}).get(metric) if metric == "realtime_factor" else m.get(metric)
            if v is not None:
                out.append(float(v))
        return out

    def series(self, cell: Cell) -> dict[str, np.ndarray] | None:
        path = self.dir / "cells" / cell.key / SERIES
        if not path.is_file():
            if path not in self.missing:
                self.missing.append(path)
            return None
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        # A truncated or corrupt .npz fails in many ways (EOFError, BadZipFile, zlib.error,
        # the header parser's TokenError): all mean the same unreadable file.
        except Exception as e:  # noqa: BLE001
            raise DataError(path, f"unreadable ({type(e).__name__}: {e}); delete the cell "
                            "folder and rerun `lbdu experiment` to redo it") from None

    @property
    def sequences(self) -> list[str]:
        return list(self.config["sequences"])

    def dataset(self, seq: str) -> str:
        return self.config["sequences"][seq]["dataset"]


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DataError(path, "not found: expected an `lbdu experiment` run directory")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(path, f"invalid JSON: {e.msg}", line=e.lineno) from None


def _field(c: Cell, k: str):
    if k == "mode":
        return (c.bias, c.noise)
    if k == "outage_s":
        o = c.protocol_dict.get("outage")
        return float(o[1]) if o is not None else None
    return getattr(c, k)


def mode_label(mode: tuple[str, str]) -> str:
    return MODE_LABELS.get(tuple(mode), mode[0])


def _modes(rows: Rows) -> list[tuple[str, str]]:
    seen = []
    for c, _ in rows.rows:
        if (c.bias, c.noise) not in seen:
            seen.append((c.bias, c.noise))
    return seen


def _estimators(rows: Rows) -> list[str]:
    return list(dict.fromkeys(c.estimator for c, _ in rows.rows))


def _durations(rows: Rows) -> list[float]:
    return sorted({_field(c, "outage_s") for c, _ in rows.rows} - {None})


def _by_dataset(rows: Rows) -> dict[str, list[str]]:
    groups: dict[str, list[str]] = defaultdict(list)
    for s in rows.sequences:
        groups[rows.dataset(s)].append(s)
    return dict(groups)


def _reduction(modes: list) -> tuple[str, str] | None:
    if RAW_FIXED in modes and LEARNED_LEARNED in modes:
        return mode_label(RAW_FIXED), mode_label(LEARNED_LEARNED)
    return None


def _mode_table(rows: Rows, seqs: list[str], metrics: list[str], **kw) -> str:
    modes = _modes(rows)
    labels = {mode_label(m): m for m in modes}
    short = {short_name(s): s for s in seqs}
    return method_table(list(short), list(labels), metrics,
                        lambda r, m, k: rows.values(METRICS[k], sequence=short[r],
                                                    mode=labels[m], **kw),
                        reduction=_reduction(modes))


# --- tables per experiment --------------------------------------------------------------

def tables_nominal(rows: Rows) -> list[str]:
    out = []
    for est in _estimators(rows):
        for ds, seqs in _by_dataset(rows).items():
            out.append(f"### {est}: {DATASET_LABELS.get(ds, ds)} (APE m, AOE deg)\n\n"
                       + _mode_table(rows, seqs, ["APE", "AOE"], estimator=est))
    return out


def _mean_over_sequences(rows: Rows, metric: str, seqs: list[str], **kw) -> list[float]:
    """Per repeat, the mean of ``metric`` over ``seqs``; a repeat missing a sequence is left out
    (a mean over fewer sequences would not compare)."""
    per_rep: dict[int, dict[str, float]] = defaultdict(dict)
    for c, m in rows.where(**kw):
        if c.sequence in seqs and m.get(metric) is not None:
            per_rep[c.repeat][c.sequence] = float(m[metric])
    return [float(np.mean(list(v.values()))) for _, v in sorted(per_rep.items())
            if len(v) == len(seqs)]


def tables_outage(rows: Rows) -> list[str]:
    out = []
    modes = _modes(rows)
    labels = {mode_label(m): m for m in modes}
    seqs = rows.sequences
    names = ", ".join(short_name(s) for s in seqs)
    for est in _estimators(rows):
        durs = {f"{d:g} s": d for d in _durations(rows)}
        md = method_table(list(durs), list(labels), ["RPE", "ROE"],
                          lambda r, m, k: _mean_over_sequences(
                              rows, METRICS[k], seqs, estimator=est, mode=labels[m],
                              outage_s=durs[r]),
                          mean_row=False, reduction=_reduction(modes))
        out.append(f"### {est}: mean RPE (m) / ROE (deg) over {names}, per outage duration\n\n"
                   "RPE/ROE over 1 m segments of the whole trajectory (outage and recovery); "
                   "each repeat's cross-sequence mean, then median [min, max] over repeats.\n\n"
                   + md)
        per = {f"{short_name(s)} {k}": (s, d) for s in seqs for k, d in durs.items()}
        md = method_table(list(per), list(labels), ["APE", "rec. RPE"],
                          lambda r, m, k: rows.values(METRICS[k], sequence=per[r][0],
                                                      outage_s=per[r][1], estimator=est,
                                                      mode=labels[m]),
                          mean_row=False, reduction=_reduction(modes))
        out.append(f"### {est}: APE (m) and recovery RPE (m) per sequence and duration\n\n"
                   "Recovery RPE: RMSE of the 1 s relative translation errors of segments "
                   "starting in the 10 s after the images resume.\n\n" + md)
    return out


def tables_distortion(rows: Rows) -> list[str]:
    return [f"### {est}: median AOE (deg) / APE (m) RMSE under the pixel-shift ramp\n\n"
            + _mode_table(rows, rows.sequences, ["AOE", "APE"], estimator=est)
            for est in _estimators(rows)]


def tables_ablation(rows: Rows) -> list[str]:
    durs = ", ".join(f"{d:g} s" for d in _durations(rows))
    return [f"### {est}: APE / RPE (m) under a {durs} outage, bias x noise modes\n\n"
            "Table VII transposed: one row per sequence, the modes side by side.\n\n"
            + _mode_table(rows, rows.sequences, ["APE", "RPE"], estimator=est)
            for est in _estimators(rows)]


def tables_filter_vs_smoother(rows: Rows) -> list[str]:
    out = []
    ests = _estimators(rows)
    short = {short_name(s): s for s in rows.sequences}
    for mode in _modes(rows):
        def value(r, m, k, mode=mode):
            return rows.values(METRICS[k], sequence=short[r], estimator=m, mode=mode)
        lab = mode_label(mode)
        out.append(f"### {lab}: accuracy (APE m, AOE deg, RPE m)\n\n"
                   + method_table(list(short), ests, ["APE", "AOE", "RPE"], value))
        out.append(f"### {lab}: consistency (mean NEES, consistent = 3)\n\n"
                   "Position and orientation NEES from the diagonal marginals of "
                   "`cov_diag.npy` (dof 3 each; cross-axis correlations ignored, an "
                   "approximation) with the unaligned errors of the GT-initialized run, "
                   "averaged over the estimates. – : the estimator saves no covariance.\n\n"
                   + method_table(list(short), ests, ["NEES pos", "NEES rot"], value, best=None))
        out.append(f"### {lab}: runtime (realtime factor = trajectory span / estimator wall "
                   "time, higher is faster)\n\n"
                   + method_table(list(short), ests, ["RTF"], value, best="max", digits=2))
    return out


def tables_open_loop(rows: Rows) -> list[str]:
    out = []
    modes = [m for m, _ in _modes(rows)]
    for ds, seqs in _by_dataset(rows).items():
        short = {short_name(s): s for s in seqs}
        red = ("raw", "learned") if {"raw", "learned"} <= set(modes) else None
        md = method_table(list(short), modes, ["AOE mean", "AOE max", "pos mean"],
                          lambda r, m, k: rows.values(METRICS[k], sequence=short[r], bias=m),
                          reduction=red)
        out.append(f"### {DATASET_LABELS.get(ds, ds)}: open-loop integration from the GT start "
                   "(AOE deg over time, strapdown position error m)\n\n" + md)
    return out


def tables_markdown(rows: Rows, sections: list[str]) -> str:
    """``tables.md``: the run's settings and failures, then the experiment's ``sections``."""
    cfg = rows.config
    name = cfg["experiment"]
    lines = [f"# {name}", "", cfg.get("description", ""), "",
             f"- data: `{cfg['data']}`; sequences: "
             + ", ".join(short_name(s) for s in rows.sequences),
             f"- estimators: {', '.join(cfg['estimators'])}; repeats: {cfg['repeats']}; "
             f"models: {cfg['models'] or 'none (raw/fixed only)'}",
             f"- git: {cfg['git']['commit']} (dirty: {cfg['git']['dirty']})"]
    if cfg.get("duration_s"):
        lines.append(f"- each run stops {cfg['duration_s']:g} s after its start (--duration)")
    if cfg.get("missing_sequences"):
        lines.append(f"- **not found under --data, left out**: {', '.join(cfg['missing_sequences'])}")
    done, total = len(rows.rows), len(cfg.get("cells", []))
    lines.append(f"- cells: {done} finished of {total}")
    if rows.failed:
        lines.append(f"- **{len(rows.failed)} failed cells** (shown as –, and a Mean over them "
                     "as –):")
        lines += [f"  - `{f['cell']['key']}`: {f['error']}" for f in rows.failed]
    lines.append("")
    lines += sections
    return "\n".join(lines).rstrip() + "\n"


# --- figures ------------------------------------------------------------------------------

def _finite_or_inf(x: float | None) -> float:
    return float(x) if x is not None and math.isfinite(x) else math.inf


def _median_repeat(rows: Rows, **kw) -> Cell | None:
    """The repeat with the median APE (the paper shows that run), lower middle when even."""
    # A diverged repeat (APE NaN, lbdu_gtsam.eval.cells.diverged_cell) sorts last.
    cands = sorted((_finite_or_inf(m.get("ape_m")), c.repeat, c) for c, m in rows.where(**kw))
    return cands[(len(cands) - 1) // 2][2] if cands else None


def _band(rows: Rows, key: str, **kw) -> figures.Band | None:
    curves = []
    for c, _ in rows.where(**kw):
        s = rows.series(c)
        if s is not None and key in s:
            curves.append((s["t_s"], s[key]))
    return figures.band_over_repeats(curves) if curves else None


def _figures_for_group(rows: Rows, seq: str, fixed: dict, methods: dict[str, dict],
                       proto: dict, tag: str) -> list[Path]:
    """Trajectory, error-over-time, drift, bias and sigma-vs-error figures of one sequence;
    ``methods`` {label: cell filter} share the ``fixed`` filter and protocol ``proto``."""
    from lbdu_gtsam import so3
    from lbdu_gtsam.eval.drift import plot_drift_boxplot, relative_drift
    from lbdu_gtsam.vision.protocols import parse_distortion, pixel_shift_px

    out_dir = rows.fig_dir
    title = f"{short_name(seq)} {tag}"
    o = proto.get("outage")
    outage = (float(o[0]), float(o[1])) if o is not None else None
    med = {lab: _median_repeat(rows, sequence=seq, **fixed, **f) for lab, f in methods.items()}
    series = {lab: rows.series(c) for lab, c in med.items() if c is not None}
    series = {lab: s for lab, s in series.items() if s is not None}
    if not series:
        return []
    paths = []
    first = next(iter(series.values()))
    stem = f"{short_name(seq)}_{tag}".replace(" ", "_").replace("+", "")
    paths += figures.trajectory_xy(first["p_gt"][:, :2],
                                   {lab: (s["t_s"], s["p_est"][:, :2]) for lab, s in series.items()},
                                   out_dir / f"traj_{stem}", outage=outage, title=title)
    panels = []
    for key, ylabel in (("rot_err_deg", "orientation error (deg)"),
                        ("pos_err_m", "position error (m)")):
        curves = {lab: b for lab, f in methods.items()
                  if (b := _band(rows, key, sequence=seq, **fixed, **f)) is not None}
        panels.append((ylabel, curves))
    top = None
    if proto.get("distortion"):
        t = first["t_s"]
        top = (t, pixel_shift_px(t, parse_distortion(proto["distortion"])), "shift (px)")
    paths += figures.error_over_time(panels, out_dir / f"errors_{stem}", outage=outage,
                                     top_track=top, title=title + " (SE(3)-aligned; median, "
                                     "band = min-max over repeats)")
    drift = {lab: relative_drift(s["p_est"], so3.quat_to_matrix(s["q_est"]), s["p_gt"],
                                 so3.quat_to_matrix(s["q_gt"])) for lab, s in series.items()}
    for ext in ("png", "pdf"):
        paths.append(plot_drift_boxplot(drift, out_dir / f"drift_{stem}.{ext}", title=title))
    paths += figures.bias_tracks(first["t_s"], {lab: (s["t_s"], s["b_est"])
                                                for lab, s in series.items()},
                                 first.get("b_gt"), out_dir / f"bias_{stem}",
                                 title=title + ": estimated vs ground-truth bias")
    for lab, s in series.items():
        if "sigma_p" in s:
            err = np.c_[s["dtheta"], s["dp_W"]]
            sig = np.c_[s["sigma_theta"], s["sigma_p"]]
            paths += figures.sigma_vs_error(
                s["t_s"], err, sig, out_dir / f"sigma_{stem}_{lab.replace('+', '')}",
                title=f"{title} {lab}: unaligned error vs predicted 3σ (diagonal marginals)")
    return paths


def _protocols(rows: Rows) -> list[dict]:
    return list({c.protocol: c.protocol_dict for c, _ in rows.rows}.values())


def _hardest_protocol(rows: Rows) -> tuple[dict, tuple]:
    """The protocol the trajectory-style figures show, the longest outage, and its cell key."""
    proto = max(_protocols(rows), key=lambda p: (p.get("outage") or (0, 0))[1])
    return proto, tuple(sorted(proto.items()))


def figures_modes(rows: Rows) -> list[Path]:
    """Per sequence and estimator, the IMU modes side by side (:func:`_figures_for_group`)."""
    proto, pkey = _hardest_protocol(rows)
    methods = {mode_label(m): {"mode": m} for m in _modes(rows)}
    return [p for seq in rows.sequences for est in _estimators(rows)
            for p in _figures_for_group(rows, seq, {"estimator": est, "protocol": pkey},
                                        methods, proto, est)]


def figures_outage(rows: Rows) -> list[Path]:
    """:func:`figures_modes` and, per sequence and estimator, the outage summary."""
    proto, _ = _hardest_protocol(rows)
    return figures_modes(rows) + [p for seq in rows.sequences for est in _estimators(rows)
                                  for p in _figure_outage(rows, seq, est, proto)]


def figures_filter_vs_smoother(rows: Rows) -> list[Path]:
    """Per sequence and IMU mode, the estimators side by side, and their NEES over time."""
    proto, pkey = _hardest_protocol(rows)
    methods = {e: {"estimator": e} for e in _estimators(rows)}
    paths: list[Path] = []
    for seq in rows.sequences:
        for mode in _modes(rows):
            paths += _figures_for_group(rows, seq, {"mode": mode, "protocol": pkey}, methods,
                                        proto, mode_label(mode))
            paths += _figures_nees(rows, seq, mode)
    return paths


def _figures_nees(rows: Rows, seq: str, mode: tuple[str, str]) -> list[Path]:
    paths = []
    for key, what in (("nees_pos", "position"), ("nees_rot", "orientation")):
        curves = {}
        for est in _estimators(rows):
            c = _median_repeat(rows, sequence=seq, estimator=est, mode=mode)
            s = rows.series(c) if c is not None else None
            if s is not None and key in s:
                curves[est] = (s["t_s"], s[key])
        if curves:
            stem = f"nees_{key[5:]}_{short_name(seq)}_{mode_label(mode).replace('+', '')}"
            paths += figures.nees_over_time(
                curves, rows.fig_dir / stem, ylabel=f"{what} NEES (diag., dof 3)",
                title=f"{short_name(seq)} {mode_label(mode)}: {what} NEES")
    return paths


def _figure_outage(rows: Rows, seq: str, est: str, proto: dict) -> list[Path]:
    durs = _durations(rows)
    labels = {mode_label(m): m for m in _modes(rows)}

    def per_duration(metric):
        return {lab: [summarize(rows.values(metric, sequence=seq, estimator=est, mode=m,
                                            outage_s=d)) for d in durs]
                for lab, m in labels.items()}
    o = proto["outage"]
    pos = {lab: b for lab, m in labels.items()
           if (b := _band(rows, "pos_err_pre_m", sequence=seq, estimator=est, mode=m,
                          outage_s=float(o[1]))) is not None}
    return figures.outage_summary([f"{d:g} s" for d in durs], per_duration("ape_m"),
                                  per_duration("recovery_rpe_m"), pos,
                                  (float(o[0]), float(o[1])),
                                  rows.fig_dir / f"outage_{short_name(seq)}_{est}",
                                  title=f"{short_name(seq)} {est}: outage and recovery "
                                  f"((c): {o[1]:g} s outage, pre-outage alignment)")


def figures_open_loop(rows: Rows) -> list[Path]:
    paths = []
    for seq in rows.sequences:
        panels = []
        for key, ylabel in (("aoe_deg", "AOE (deg)"), ("pos_err_m", "position error (m)")):
            curves = {m: b for m, _ in _modes(rows)
                      if (b := _band(rows, key, sequence=seq, bias=m)) is not None}
            panels.append((ylabel, curves))
        if panels[0][1]:
            paths += figures.error_over_time(panels, rows.fig_dir / f"openloop_{short_name(seq)}",
                                             title=f"{short_name(seq)}: open-loop integration")
    return paths


# --- motion dependence (lbdu_gtsam.eval.motion) -------------------------------------------

_MOTION_COLUMNS = {
    "bias": [("bias_rate_gyro", f) for f in ("omega_radps", "lin_acc_mps2", "jerk_mps3")]
    + [("bias_rate_accel", f) for f in ("omega_radps", "lin_acc_mps2", "jerk_mps3")],
    "noise": [("log_psd_gyro", f) for f in ("omega_radps", "lin_acc_mps2", "vibration_mps2")]
    + [("log_psd_accel", f) for f in ("omega_radps", "lin_acc_mps2", "vibration_mps2")],
}
# Norms as ‖·‖: a '|' would split a markdown table cell.
_LABEL = {"bias_rate_gyro": "‖db_g/dt‖", "bias_rate_accel": "‖db_a/dt‖",
          "log_psd_gyro": "log q_g", "log_psd_accel": "log q_a", "omega_radps": "‖w‖",
          "lin_acc_mps2": "‖a-g‖", "jerk_mps3": "jerk", "vibration_mps2": "vibration"}


def _fmt(v: float | None, digits: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _motion_table(rows: Rows, seqs: list[str], kind: str) -> str:
    cols = _MOTION_COLUMNS[kind]
    extra = ["spread_log_psd_gyro", "spread_log_psd_accel"] if kind == "noise" else []
    head = ["sequence"] + [f"{_LABEL[o]} ~ {_LABEL[f]}" for o, f in cols] + \
        [f"spread {_LABEL[k[len('spread_'):]]}" for k in extra]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in seqs:
        got = rows.where(sequence=s)
        m = got[0][1] if got else {}
        vals = [m.get(f"rho_{o}_{f}") for o, f in cols] + [m.get(k) for k in extra]
        lines.append("| " + " | ".join([short_name(s)] + [_fmt(v) for v in vals]) + " |")
    return "\n".join(lines)


def _pairwise_table(rows: Rows, seqs: list[str]) -> str:
    from lbdu_gtsam.eval.motion import pairwise_bias_change

    db = {}
    for s in seqs:
        got = rows.where(sequence=s)
        series = rows.series(got[0][0]) if got else None
        if series is not None:
            ok = np.isfinite(series["db"]).all(1)
            db[s] = (series["t_s"][ok], series["db"][ok])
    gyro, accel = (pairwise_bias_change(db, slice(0, 3)), pairwise_bias_change(db, slice(3, 6)))
    lines = ["| pair | gyro | accel |", "|---|---|---|"]
    for (a, b), v in gyro.items():
        lines.append(f"| {short_name(a)} / {short_name(b)} | {_fmt(v)} | {_fmt(accel[(a, b)])} |")
    return "\n".join(lines)


def tables_motion(rows: Rows) -> list[str]:
    out = []
    for ds, seqs in _by_dataset(rows).items():
        label = DATASET_LABELS.get(ds, ds)
        out.append(f"### {label}: Spearman rank correlation of the bias ODE's rate with the "
                   f"motion (1 s windows)\n\n" + _motion_table(rows, seqs, "bias"))
        out.append(f"### {label}: Spearman rank correlation of the learned log-densities "
                   "with the motion, and their spread (std of the 1 s means, natural log)\n\n"
                   + _motion_table(rows, seqs, "noise"))
        out.append(f"### {label}: learned bias change, pairwise: rms ‖db_i - db_j‖ / rms ‖db‖ "
                   "over the common time (0: one common drift; about 1.4: independent)\n\n"
                   + _pairwise_table(rows, seqs))
    return out


def figures_none(rows: Rows) -> list[Path]:
    return []
