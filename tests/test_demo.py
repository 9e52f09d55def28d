"""``lbdu demo --quick``: every step of the README's first command, end to end, no download."""

from __future__ import annotations

import json

import numpy as np

from lbdu_gtsam.demo import ESTIMATORS, MODES, PLANTED_EFFECT, QUICK, run_demo


def test_quick_demo_runs_every_step_and_finds_the_undeclared_effect(tmp_path):
    s = run_demo(tmp_path, quick=True, progress=False)
    # Filter against smoother, raw against learned, all through the outage.
    assert len(s["runs"]) == len(ESTIMATORS) * len(MODES)
    for label, m in s["runs"].items():
        # A 10 s outage in 30 s of raw IMU drifts metres: accuracy is the experiments'
        # business; here every estimator must finish with finite errors.
        assert np.isfinite(m["ape_m"]) and np.isfinite(m["aoe_deg"]), (label, m)
    assert s["outage"] == [QUICK.outage_start_s, QUICK.outage_s]
    # The planted gyro scale (applied in memory, declared nowhere) is found and sized.
    assert PLANTED_EFFECT[0] in s["diagnosis"]["accepted"]
    top = s["diagnosis"]["top"][0]
    assert top["name"] == PLANTED_EFFECT[0]
    est = np.array([a["estimate"] for a in top["axes"]])
    assert np.all(np.abs(est - PLANTED_EFFECT[1]) < 0.2 * PLANTED_EFFECT[1])
    report = (tmp_path / "report.md").read_text()
    assert "msckf learned+learned" in report and "smoother raw+fixed" in report
    for f in s["figures"]:
        assert (tmp_path / f).stat().st_size > 0
    assert json.loads((tmp_path / "diagnose" / "diagnosis.json").read_text())["accepted"]
