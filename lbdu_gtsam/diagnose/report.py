"""Files of a diagnosis: ``report.md``, ``diagnosis.json``, ``calibration.json``, plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lbdu_gtsam.diagnose.pipeline import Diagnosis
from lbdu_gtsam.io.atomic import atomic_path, write_text


# One line each: what the reports' metrics and modes mean.
OPEN_LOOP_TERMS = (
    "Open-loop AOE / APE: RMS orientation (deg) / position (m) error at the end of a "
    "horizon of IMU-only integration started from the ground-truth state, over all "
    "windows of that length.")
VIO_TERMS = (
    "VIO APE / AOE: RMSE of the position (m) / orientation (deg) error of a run after "
    "SE(3) alignment; RPE: mean translation error (m) over 1 m segments of "
    "ground-truth path.")
MODE_TERMS = (
    "Modes: raw = the raw IMU samples with a per-segment constant bias; linear = the "
    "model's fitted Linear calibration A u + c; learned = the learned bias ODE and noise.")


def display(value: np.ndarray | float, unit: str) -> tuple[np.ndarray, str]:
    """A parameter in the unit a reader expects: a fraction as %, ``^2`` as a superscript."""
    value = np.asarray(value, dtype=float)
    if unit == "fraction":
        return 100.0 * value, "%"
    return value, unit.replace("^2", "²")


def fmt_axes(row: dict) -> str:
    """``x 1.02 ± 0.01, y ...`` of an effect row, in its display unit (no unit name)."""
    return ", ".join(f"{a['axis']} {display(a['estimate'], row['unit'])[0]:.3g} ± "
                     f"{display(a['stderr'], row['unit'])[0]:.2g}" for a in row["axes"])


def fmt_effect(row: dict) -> str:
    """``gyro_scale (x 1.02 ± 0.01, ... %)``."""
    return f"{row['name']} ({fmt_axes(row)} {display(0.0, row['unit'])[1]})"


def fmt_term(term: dict) -> str:
    """``gyro_scale = [1, 0.98, 1.01] %``: one term of the fix."""
    value, unit = display(term["value"], term["unit"])
    return f"{term['name']} = [{', '.join(f'{x:.4g}' for x in np.atleast_1d(value))}] {unit}"


def fix_lines(j: dict) -> list[str]:
    """The accepted effects and the fix made of them, said once for both reports."""
    accepted = ", ".join(fmt_effect(r) for r in j["accepted_joint"])
    if not accepted:
        return ["Accepted effects: none: no candidate is significant after Holm correction. "
                "Fix: none."]
    fix = j["fix"]
    terms = ", ".join(fmt_term(t) for t in fix["terms"]) or "none"
    out = [f"Accepted effects (selected on all the data, joint estimates): {accepted}.", "",
           f"Fix: the accepted effects, their values refitted on the fitting data alone "
           f"({fix['fitted_on']}), that lower the evaluated data's residuals: {terms}."]
    for g in fix.get("held_out_gate", []):
        if not g["folded"]:
            out.append(f"(Not folded: {g['name']}; at its fitted value the evaluated data's "
                       f"RSS is {g['rss_with']:.4g} with it, {g['rss_without']:.4g} without.)")
    alone = fix.get("fit_accepted")
    if alone is not None and sorted(alone) != sorted(j["accepted"]):
        out.append(f"(On the fitting data alone the selection would accept: "
                   f"{', '.join(alone) or 'none'}.)")
    return out


def markdown(d: Diagnosis) -> str:
    j = d.json
    out = [f"# IMU residual diagnosis: {', '.join(j['data'])}", "",
           f"Model: {j['model']}. Method: {j['method']['rows']}; nuisance: "
           f"{j['method']['nuisance']}; {j['method']['test']} at alpha = {j['method']['alpha']}.",
           "", f"- {MODE_TERMS}", f"- {OPEN_LOOP_TERMS}", f"- {VIO_TERMS}",
           "", "## Claims", ""] + [f"- {c}" for c in j["claims"]] + [
           "", "Ground-truth error is not part of the model's covariance (beyond the floor "
           "training fitted, under a learned model), so a FAILS can be the reference's error "
           "rather than the IMU's; with a second, independent ground truth `--second-gt` "
           "splits the two.", "",
           "## Accepted effects and the fix", ""] + fix_lines(j) + [
           "", "| sequence | horizon s | AOE before deg | AOE after deg | APE before m | APE after m |",
           "|---|---|---|---|---|---|"]
    for e in j["before_after_open_loop"]:
        b, a = e["before"], e["after"]
        out.append(f"| {e['sequence']} | {e['horizon_s']:g} | {b['aoe_deg']:.4f} | "
                   f"{a['aoe_deg']:.4f} | {b['ape_m']:.4f} | {a['ape_m']:.4f} |")
    out += ["", "## Ranked effects (first step: each candidate alone against the nuisance)", "",
            "Correlated candidates rank high together; forward selection keeps the ones that "
            "stay significant given those already accepted.", "",
            "| rank | effect | estimate ± stderr (per axis) | unit | explained | p (Holm) | accepted |",
            "|---|---|---|---|---|---|---|"]
    for r in j["ranked_effects"]:
        out.append(f"| {r['rank']} | {r['name']} | {fmt_axes(r)} | {display(0.0, r['unit'])[1]} | "
                   f"{r['explained_variance']:.3f} | {r['p_holm']:.2g} | "
                   f"{'yes' if r['accepted'] else ''} |")
    out += [""] + _vio_fix(j["before_after_vio"]) + [""] + _vio(j["vio"]) + [
            "", "## Residual statistics (nuisance bias removed)", "",
            "| window s | block | chi2/dof | verdict | Ljung-Box p (x,y,z) | rms (x,y,z) |",
            "|---|---|---|---|---|---|"]
    for st in j["statistics"]:
        for name, b in st["blocks"].items():
            lb = ", ".join(f"{a['ljung_box_p']:.2g}" for a in b["axes"])
            rms = ", ".join(f"{a['rms']:.3g}" for a in b["axes"])
            out.append(f"| {st['window_s']:g} | e_{name} | {b['chi2_per_dof']:.3g} | "
                       f"{b['verdict']} | {lb} | {rms} |")
    out += _reference_split(j.get("reference_split"))
    out += ["", "## Figures", ""] + [f"![{Path(n).stem}]({n})" for n in j.get("plots", [])]
    return "\n".join(out) + "\n"


def _reference_split(rows: list[dict] | None) -> list[str]:
    """The three-cornered hat table (``--second-gt``), or nothing."""
    if not rows:
        return []
    out = ["", "## The IMU's error and the references' (two ground truths)", "",
           "Residuals of the same windows against the primary and the second ground truth; "
           "what they share is the IMU's (three-cornered hat; n/a: a negative variance "
           "estimate). Claim: the model's covariance without the ground-truth floor; "
           "ratios: variances summed over the axes.", "",
           "| window s | block | rms vs primary (x,y,z) | IMU sigma (hat) | primary ref sigma | "
           "second ref sigma | claimed sigma | primary/claim | IMU/claim |",
           "|---|---|---|---|---|---|---|---|---|"]
    f = lambda v: ", ".join("n/a" if x != x else f"{x:.3g}" for x in v)  # noqa: E731
    for e in rows:
        for name, b in e["blocks"].items():
            out.append(f"| {e['window_s']:g} | e_{name} | {f(b['rms_primary'])} | "
                       f"{f(b['sigma_imu'])} | {f(b['sigma_primary_ref'])} | "
                       f"{f(b['sigma_second_ref'])} | {f(b['sigma_claim'])} | "
                       f"{b['primary_over_claim']:.3g} | {b['imu_over_claim']:.3g} ± "
                       f"{b['imu_over_claim_se']:.2g} |")
    return out


def _num(x: float | None, fmt: str = ".3f") -> str:
    return "–" if x is None or not np.isfinite(x) else format(x, fmt)


def _metric(run: dict, key: str) -> float | None:
    return run["metrics"].get(key)


def vio_fix_summary(v: dict | str) -> str:
    """One line per diagnosis: each estimator's APE and RPE before -> after the fix."""
    if isinstance(v, str):
        return v
    return "; ".join(f"{e['estimator']} on {e['sequence']}: APE "
                     f"{_num(_metric(e['before'], 'ape_m'))} -> "
                     f"{_num(_metric(e['after'], 'ape_m'))} m, RPE "
                     f"{_num(_metric(e['before'], 'rpe_m'))} -> "
                     f"{_num(_metric(e['after'], 'rpe_m'))} m" for e in v["runs"])


def _vio_fix(v: dict | str) -> list[str]:
    if isinstance(v, str):
        return [f"VIO before/after the fix: {v}."]
    out = ["## VIO before/after the fix", "",
           f"Each estimator on {v['evaluated_on']}, twice from the same start with the same "
           f"{v['vision']} tracks (their SHA-1 per run in diagnosis.json) and seed: the IMU as "
           "is, then corrected by the fix above. APE and AOE after SE(3) alignment, RPE over "
           "the runner's distance (delta_m in diagnosis.json); lower is better.", "",
           "| sequence | estimator | start s | span s | APE m before | APE m after | "
           "RPE m before | RPE m after | AOE deg before | AOE deg after |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for e in v["runs"]:
        b, a = e["before"], e["after"]
        cells = [_num(_metric(r, k)) for k in ("ape_m", "rpe_m", "aoe_deg") for r in (b, a)]
        out.append(f"| {e['sequence']} | {e['estimator']} | {e['start_s']:.1f} | "
                   f"{b['span_s']:.1f} | " + " | ".join(cells) + " |")
    skipped = sorted({n for e in v["runs"] for n in e["notes"]["not_applied"]})
    if skipped:
        out += ["", f"Not applied to the estimators: {', '.join(skipped)} (their gravity is "
                "fixed)."]
    # A run without numbers (diverged, outside the ground truth) says why in its note.
    notes = [f"- {e['estimator']} on {e['sequence']} {side}: {e[side]['metrics']['note']}"
             for e in v["runs"] for side in ("before", "after") if "note" in e[side]["metrics"]]
    return out + ([""] + notes if notes else [])


def _vio(v: dict | str) -> list[str]:
    if isinstance(v, str):
        return [f"VIO: {v}."]
    out = ["## Estimator consistency (vision)", "", f"{v['note']}. MSCKF: chi2 of the features "
           "at its gate (accepted: against the gate-truncated mean). Smoother/batch: each "
           "factor's whitened error 2 error(values) at the optimum against its dof after the "
           "optimizer's leverage (dimension minus what fitting took). Priors on an initial state "
           "taken from the ground truth (the runner's --init gt), and no-motion factors where "
           "the platform really stands still, read conservative by construction.", ""]
    out += [f"- {c}" for c in v["claims"]]
    out += ["", "| sequence | estimator | span s | covers | APE m | RPE m |",
            "|---|---|---|---|---|---|"]
    for e in v["runs"]:
        ape, rpe = (e["metrics"].get(k) for k in ("ape_m", "rpe_m"))
        out.append(f"| {e['sequence']} | {e['estimator']} | {e['span_s']:.1f} | "
                   f"{e['notes']['covers']} | {_num(ape)} | {_num(rpe)} |")
    out += ["", "chi2/dof: pooled sum over its dof (the verdict's test); > q95: items above "
            "their own 95 % quantile (5 % expected); median ratio: median of chi2_i over the "
            "median of chi2(dof_i) (1 expected; a wrong noise scale moves it, a few gross "
            "errors do not). Accepted features: dof is the gate-truncated mean; gate "
            "rejections: the count over its expectation (5 %).", "",
            "| sequence | estimator | group | n | chi2/dof | dof | > q95 | median ratio "
            "| verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for e in v["runs"]:
        rows = ([("accepted features", e["msckf"]["accepted"]),
                 ("all tested features", e["msckf"]["all_tested"]),
                 ("gate rejections", e["msckf"]["exceedances"])] if "msckf" in e else [])
        rows += list(e.get("factors", {}).items())
        for g, d in rows:
            frac = _num(100 * d.get("frac_above_q95", float("nan")), ".1f")
            out.append(f"| {e['sequence']} | {e['estimator']} | {g} | {d['n']} | "
                       f"{_num(d['chi2_per_dof'], '.3g')} | {_num(d['dof'], '.1f')} | "
                       f"{frac}{' %' if frac != '–' else ''} | "
                       f"{_num(d.get('median_ratio'), '.3g')} | {d['verdict']} |")
    return out


# Each residual row (e_R, e_p at a window point) is divided by the robust (MAD) scale of
# its nuisance-only residual (lbdu_gtsam.diagnose.trace), so radians and metres weigh alike.
ROW_UNIT = "robust σ of the row"


def plots(d: Diagnosis, out: Path) -> list[str]:
    """Residual against the fitted contribution of each accepted effect (weighted rows)."""
    from matplotlib.figure import Figure

    des = d.problem.design
    names = []
    base = des.nuisance
    e0 = des.y - base @ np.linalg.lstsq(base, des.y, rcond=None)[0]
    for t in d.selection.accepted:
        X = des.columns[t.name]
        contrib = X @ t.theta
        fig = Figure(figsize=(5.5, 4.4))
        ax = fig.add_subplot()
        ax.plot(contrib, e0, ".", ms=2, alpha=0.4, label="before: nuisance removed")
        ax.plot(contrib, e0 - contrib, ".", ms=2, alpha=0.4, label="after: effect removed too")
        ax.set_xlabel(f"fitted {t.name} contribution ({ROW_UNIT})")
        ax.set_ylabel(f"residual ({ROW_UNIT})")
        ax.set_title(f"{t.name}: residual against its fitted contribution\n"
                     "(slope 1 before, flat after: the effect explains it)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"residual_vs_{t.name}.png"
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, dpi=100)
        names.append(name)
    return names


def write(d: Diagnosis, out: str | Path) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d.json["plots"] = plots(d, out)
    write_text(out / "diagnosis.json", json.dumps(d.json, indent=2))
    d.calibration.save(out / "calibration.json")
    text = markdown(d)
    if "loop" in d.json:  # --write-model: M against M2
        from lbdu_gtsam.diagnose import loop
        text = text.rstrip("\n") + "\n" + "\n".join(loop.markdown(d.json["loop"])) + "\n"
    write_text(out / "report.md", text)
    return out
