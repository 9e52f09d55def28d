"""``lbdu demo --quick``: every step of the README's first command, end to end, no download."""

from __future__ import annotations

import json
import re

import numpy as np

from lbdu_gtsam.demo import ESTIMATORS, MODES, PLANTED_EFFECT, QUICK, STEPS, run_demo


def _record_figures(monkeypatch) -> list[dict]:
    """Every figure saved from now on: its panels' titles and axis labels, and suptitle."""
    from matplotlib.figure import Figure

    seen, save = [], Figure.savefig

    def savefig(fig, fname, *args, **kwargs):
        axes = [ax for ax in fig.axes if ax.get_visible()]
        seen.append({"file": str(fname), "suptitle": fig.get_suptitle(),
                     "titles": [ax.get_title() for ax in axes],
                     "xlabels": [ax.get_xlabel() for ax in axes],
                     "ylabels": [ax.get_ylabel() for ax in axes],
                     "lines": [len(ax.lines) for ax in axes]})
        return save(fig, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return seen


def _fix_terms(report: str) -> set[str]:
    """Effect names of the report's ``Fix:`` line (``name = [...] unit`` terms)."""
    (line,) = [ln for ln in report.splitlines() if ln.startswith("Fix:")]
    return set(re.findall(r"(\w+) = \[", line))


def test_quick_demo_runs_every_step_and_finds_the_undeclared_effect(tmp_path, monkeypatch,
                                                                   capsys):
    figures = _record_figures(monkeypatch)
    s = run_demo(tmp_path, quick=True, progress=False)
    # The five steps are named as they start.
    err = capsys.readouterr().err
    for k, name in enumerate(STEPS, 1):
        assert f"[{k}/{len(STEPS)}] {name}" in err
    # Filter against smoother, raw against learned, all through the outage.
    assert len(s["runs"]) == len(ESTIMATORS) * len(MODES)
    for label, m in s["runs"].items():
        # A 10 s outage in 30 s of raw IMU drifts metres: accuracy is the experiments'
        # business; here every estimator must finish with finite errors.
        assert np.isfinite(m["ape_m"]) and np.isfinite(m["aoe_deg"]), (label, m)
    assert s["outage"] == [QUICK.outage_start_s, QUICK.outage_s]
    # The planted gyro scale (applied in memory, declared nowhere) is found and sized.
    accepted = s["diagnosis"]["accepted"]
    assert PLANTED_EFFECT[0] in accepted
    # The fix is made of the accepted effects (not of a re-selection on the fitting half)
    # whose fitted values lower the held-out residuals: the planted scale among them.
    fix = s["diagnosis"]["fix"]
    folded = [t["name"] for t in fix["terms"]]
    assert folded == [n for n in accepted if n not in fix["not_folded"]]
    assert PLANTED_EFFECT[0] in folded
    assert {g["name"] for g in fix["held_out_gate"]} == set(accepted)
    top = s["diagnosis"]["accepted_joint"][0]
    assert top["name"] == PLANTED_EFFECT[0]
    est = np.array([a["estimate"] for a in top["axes"]])
    assert np.all(np.abs(est - PLANTED_EFFECT[1]) < 0.2 * PLANTED_EFFECT[1])
    report = (tmp_path / "report.md").read_text()
    assert "msckf learned+learned" in report and "smoother raw+fixed" in report
    for f in s["figures"]:
        assert (tmp_path / f).stat().st_size > 0
    assert json.loads((tmp_path / "diagnose" / "diagnosis.json").read_text())["accepted"]
    _check_reports(report, (tmp_path / "diagnose" / "report.md").read_text(), accepted, folded)
    _check_figures(figures, len(s["runs"]))


def _check_reports(report: str, diag: str, accepted: list[str], folded: list[str]) -> None:
    """Metrics and modes defined, one line each; the accepted effects and the fix agree
    (the fix is made of exactly the ``folded`` ones, each left out said); units read as
    units."""
    lines = report.splitlines()
    for term in ("APE / AOE:", "RPE / ROE:", "raw+fixed:", "learned+learned:"):
        assert sum(ln.startswith(f"- {term}") for ln in lines) == 1, term
    assert "Open-loop AOE / APE:" in report and "Open-loop AOE / APE:" in diag
    for text in (report, diag):
        (acc_line,) = [ln for ln in text.splitlines() if ln.startswith("Accepted effects")]
        assert set(re.findall(r"(\w+) \(", acc_line.split(":", 1)[1])) == set(accepted)
        assert _fix_terms(text) == set(folded)
        for name in set(accepted) - set(folded):
            assert f"(Not folded: {name};" in text
        assert "1 (fraction)" not in text and "scaled rows" not in text
    assert f"{PLANTED_EFFECT[0]} = [" in report and "] %" in report  # a fraction shows as %


def _check_figures(figures: list[dict], n_runs: int) -> None:
    """Every plot has a title and labelled axes; the trajectory figure draws one estimate
    per panel (ground truth, estimate, its outage segment)."""
    assert figures
    for f in figures:
        assert all(f["titles"]) or f["suptitle"], f
        assert any(f["xlabels"]) and any(f["ylabels"]), f
    (traj,) = [f for f in figures if f["file"].endswith("trajectory_xy.png")]
    assert len(traj["titles"]) == n_runs and traj["lines"] == [3] * n_runs
    assert any("residual_vs_" in f["file"] for f in figures)
