"""``lbdu diagnose --vision``: the estimators before and after the fitted fix, on held-out data.

Data: 12 s of ``lbdu simulate`` (euroc-like, with its bias law) with a 3 % gyro scale
planted on every axis and declared nowhere. Without ``--train`` the fix is fitted on
the first 6 s and the MSCKF runs on the last 6 s twice, the IMU as is and corrected.
"""

import json

import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.diagnose.pipeline import Options, diagnose
from lbdu_gtsam.diagnose.report import markdown
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.sim.simulate import simulate

SCALE = 0.03
SEED = 5


def test_fix_of_a_planted_gyro_scale_lowers_the_msckf_error_on_the_same_tracks(tmp_path):
    from lbdu_gtsam.diagnose.innovations import tracks_digest
    from lbdu_gtsam.vision.synth import simulate_tracks

    data = tmp_path / "seq"
    simulate(data, "euroc-like", duration_s=12.0, seed=3,
             effects=[("gyro_scale", np.full(3, SCALE))])
    out = tmp_path / "out"
    assert main(["diagnose", "--data", str(data), "--out", str(out), "--window", "0.5",
                 "--vision", "simulate", "--estimators", "msckf", "--seed", str(SEED)]) == 0
    j = json.loads((out / "diagnosis.json").read_text())
    (scale,) = [t["value"] for t in j["fix"]["terms"] if t["name"] == "gyro_scale"]
    np.testing.assert_allclose(scale, SCALE, rtol=0.2)
    (run,) = j["before_after_vio"]["runs"]
    seq = load_sequence(data)
    # Held out: from the second half's first sample, the part the fix was not fitted on.
    assert run["start_s"] == pytest.approx(seq.duration_s / 2, abs=0.01)
    b, a = run["before"], run["after"]
    assert b["span_s"] == a["span_s"] == pytest.approx(seq.duration_s / 2, abs=0.1)
    # The same tracks both times: those the simulator gives this sequence at the seed.
    assert b["tracks_sha1"] == a["tracks_sha1"] == tracks_digest(simulate_tracks(seq, seed=SEED))
    # The fix removes a real error, the dominant one of this run.
    assert a["metrics"]["ape_m"] < 0.5 * b["metrics"]["ape_m"]
    assert a["metrics"]["rpe_m"] < b["metrics"]["rpe_m"]
    assert a["metrics"]["aoe_deg"] < b["metrics"]["aoe_deg"]
    assert "## VIO before/after the fix" in (out / "report.md").read_text()


class NoBeforeAfter:
    """Estimators whose consistency run is empty and whose before/after must not run."""

    def consistency(self, seq):
        return []

    def before_after(self, seq, calib, start_ns=None):
        raise AssertionError("before/after run without a fix")


def test_without_an_accepted_effect_there_is_nothing_to_compare():
    seq = simulate(None, "euroc-like", duration_s=6.0, seed=3,
                   effects=[("gyro_scale", np.full(3, SCALE))])
    # An empty catalogue: nothing can be accepted, so there is no fix.
    d = diagnose([seq], opts=Options(candidates=(), stat_windows_s=(1.0,), horizons_s=(1.0,)),
                 vio=NoBeforeAfter())
    assert d.calibration.terms == []
    assert d.json["before_after_vio"] == "no fix: nothing to compare"
    assert "VIO before/after the fix: no fix: nothing to compare." in markdown(d)
