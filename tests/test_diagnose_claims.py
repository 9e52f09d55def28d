"""The diagnosis states the model's noise claims at 0.2, 1 and 5 s and its two walk
claims once (the calibrated-uncertainty issue's validation horizons)."""

from lbdu_gtsam.diagnose.pipeline import CLAIM_WINDOWS_S, Options, claims


def _test(ratio: float) -> dict:
    return {"chi2": 10 * ratio, "dof": 10, "chi2_per_dof": ratio, "p": 0.5, "verdict": "OK"}


def test_claims_at_every_validation_horizon_and_the_walks_once():
    stats = [{"window_s": w, "blocks": {"R": _test(w), "v": _test(10 * w)},
              "gyro_walk": _test(1.8), "accel_walk": _test(2.6)}
             for w in Options().stat_windows_s]
    assert set(CLAIM_WINDOWS_S) <= set(Options().stat_windows_s)
    lines = claims(stats)
    for w in CLAIM_WINDOWS_S:
        gyro = [c for c in lines if c.startswith(f"gyro noise claim ({w:g} s windows")]
        accel = [c for c in lines if c.startswith(f"accel noise claim ({w:g} s windows")]
        assert len(gyro) == 1 and f"chi2/dof = {w:.2f}" in gyro[0]
        assert len(accel) == 1 and f"chi2/dof = {10 * w:.2f}" in accel[0]
    assert not any("(0.5 s windows" in c or "(0.1 s windows" in c for c in lines)
    walks = [c for c in lines if "bias-walk" in c]
    assert len(walks) == 2 and "1.80" in walks[0] and "2.60" in walks[1]
