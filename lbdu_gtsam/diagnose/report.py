"""Files of a diagnosis: ``report.md``, ``diagnosis.json``, ``calibration.json``, plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lbdu_gtsam.diagnose.pipeline import Diagnosis


def _fmt_axes(row: dict) -> str:
    return ", ".join(f"{a['axis']} {a['estimate']:.3g} ± {a['stderr']:.2g}" for a in row["axes"])


def markdown(d: Diagnosis) -> str:
    j = d.json
    out = [f"# IMU residual diagnosis: {', '.join(j['data'])}", "",
           f"Model: {j['model']}. Method: {j['method']['rows']}; nuisance: "
           f"{j['method']['nuisance']}; {j['method']['test']} at alpha = {j['method']['alpha']}.",
           "", "## Claims", ""] + [f"- {c}" for c in j["claims"]] + [
           "", "Ground-truth error is not part of the model's covariance, so a FAILS at short "
           "windows can be the reference's noise rather than the IMU's.", "",
           "## Ranked effects (first step, nuisance only)", "",
           "| rank | effect | estimate ± stderr (per axis) | unit | explained | p (Holm) | accepted |",
           "|---|---|---|---|---|---|---|"]
    for r in j["ranked_effects"]:
        out.append(f"| {r['rank']} | {r['name']} | {_fmt_axes(r)} | {r['unit']} | "
                   f"{r['explained_variance']:.3f} | {r['p_holm']:.2g} | "
                   f"{'yes' if r['accepted'] else ''} |")
    out += ["", "Accepted (joint estimates): " + (", ".join(
        f"{r['name']} ({_fmt_axes(r)})" for r in j["accepted_joint"]) or
        "none: no candidate is significant after Holm correction."), "",
        "## Fix", "", f"{j['fix']['fitted_on']}. Terms: " + (", ".join(
            f"{t['name']} = {np.round(t['value'], 6).tolist()} {t['unit']}"
            for t in j["fix"]["terms"]) or "none") + ".", "",
        "| sequence | horizon s | AOE before deg | AOE after deg | APE before m | APE after m |",
        "|---|---|---|---|---|---|"]
    for e in j["before_after_open_loop"]:
        b, a = e["before"], e["after"]
        out.append(f"| {e['sequence']} | {e['horizon_s']:g} | {b['aoe_deg']:.4f} | "
                   f"{a['aoe_deg']:.4f} | {b['ape_m']:.4f} | {a['ape_m']:.4f} |")
    out += ["", f"VIO: {j['vio']}.", "", "## Residual statistics (nuisance bias removed)", "",
            "| window s | block | chi2/dof | verdict | Ljung-Box p (x,y,z) | rms (x,y,z) |",
            "|---|---|---|---|---|---|"]
    for st in j["statistics"]:
        for name, b in st["blocks"].items():
            lb = ", ".join(f"{a['ljung_box_p']:.2g}" for a in b["axes"])
            rms = ", ".join(f"{a['rms']:.3g}" for a in b["axes"])
            out.append(f"| {st['window_s']:g} | e_{name} | {b['chi2_per_dof']:.3g} | "
                       f"{b['verdict']} | {lb} | {rms} |")
    return "\n".join(out) + "\n"


def plots(d: Diagnosis, out: Path) -> list[str]:
    """Residual against the fitted contribution of each accepted effect (weighted rows)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    des = d.problem.design
    names = []
    base = des.nuisance
    e0 = des.y - base @ np.linalg.lstsq(base, des.y, rcond=None)[0]
    for t in d.selection.accepted:
        X = des.columns[t.name]
        contrib = X @ t.theta
        fig, ax = plt.subplots(figsize=(5, 4))
        ax.plot(contrib, e0, ".", ms=2, alpha=0.4, label="before (nuisance only)")
        ax.plot(contrib, e0 - contrib, ".", ms=2, alpha=0.4, label="after removing the effect")
        ax.set_xlabel(f"{t.name}: fitted contribution (scaled rows)")
        ax.set_ylabel("residual (scaled rows)")
        ax.legend()
        fig.tight_layout()
        name = f"residual_vs_{t.name}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)
    return names


def write(d: Diagnosis, out: str | Path) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d.json["plots"] = plots(d, out)
    (out / "diagnosis.json").write_text(json.dumps(d.json, indent=2))
    d.calibration.save(out / "calibration.json")
    (out / "report.md").write_text(markdown(d))
    return out
