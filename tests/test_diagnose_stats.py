"""Statistics and regression engine of ``lbdu diagnose`` on synthetic series with known answers."""

import numpy as np
import pytest
from scipy import stats as sps

from lbdu_gtsam.diagnose import stats
from lbdu_gtsam.diagnose.regression import Design, forward_select, hac_fit, holm


def ar1(n, phi, rng):
    x = np.zeros(n)
    e = rng.standard_normal(n)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + e[k]
    return x


def test_ljung_box_separates_white_from_ar1():
    rng = np.random.default_rng(1)
    p_white = np.array([stats.ljung_box(rng.standard_normal(400), 10)[1] for _ in range(300)])
    _, p_ar = stats.ljung_box(ar1(400, 0.5, rng), 10)
    assert np.mean(p_white < 0.05) < 0.09  # calibrated: about 5 % under H0
    assert p_ar < 1e-6


def test_ljung_box_matches_definition():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(50)
    xc = x - x.mean()
    rho = [np.sum(xc[k:] * xc[:-k]) / np.sum(xc * xc) for k in (1, 2, 3)]
    q_ref = 50 * 52 * sum(r * r / (50 - k) for k, r in zip((1, 2, 3), rho))
    q, p = stats.ljung_box(x, 3)
    assert q == pytest.approx(q_ref)
    assert p == pytest.approx(sps.chi2.sf(q_ref, 3))


def test_consistency_verdicts():
    rng = np.random.default_rng(3)
    z = rng.standard_normal((300, 3))
    assert stats.consistency(z).verdict() == "HOLDS"
    assert stats.consistency(2 * z).verdict() == "FAILS (overconfident)"
    assert stats.consistency(0.5 * z).verdict() == "FAILS (conservative)"


def test_hac_standard_error_covers_correlated_mean():
    # AR(1) with phi=0.7: the long-run sd of the mean is (1/(1-phi)) / sqrt(1-phi^2)
    # times the naive one's scale; HAC must be far above the iid standard error.
    rng = np.random.default_rng(4)
    x = ar1(2000, 0.7, rng)
    mt = stats.mean_trend(np.arange(2000.0), x)
    naive = x.std() / np.sqrt(2000)
    assert mt.mean_se > 1.8 * naive


def test_holm_matches_hand_computation():
    p = np.array([0.01, 0.04, 0.03, 0.005])
    # sorted: 0.005*4=0.02, 0.01*3=0.03, 0.03*2=0.06, 0.04*1=0.04 -> monotone 0.06
    np.testing.assert_allclose(holm(p), [0.03, 0.06, 0.06, 0.02])


def test_forward_select_finds_planted_column_and_no_spurious_one():
    rng = np.random.default_rng(5)
    G, m = 300, 4
    n = G * m
    group = np.repeat(np.arange(G), m)
    nuis = np.ones((n, 1))
    cols = {f"c{i}": rng.standard_normal((n, 2)) for i in range(5)}
    # Window-correlated noise (shared within a window, AR across windows).
    y = 0.3 * np.repeat(ar1(G, 0.5, rng), m) + rng.standard_normal(n) + 2.0
    y = y + cols["c2"] @ np.array([0.2, -0.1])
    d = Design(y, group, np.zeros(G, int), nuis, cols)
    sel = forward_select(d, alpha=0.01)
    assert [t.name for t in sel.accepted] == ["c2"]
    assert np.all(np.abs(sel.accepted[0].theta - [0.2, -0.1]) < 4 * sel.accepted[0].stderr)
    fit = hac_fit(y, np.c_[nuis, cols["c2"]], group, np.zeros(G, int))
    np.testing.assert_allclose(fit.beta[1:], sel.accepted[0].theta)


def test_held_out_gate_folds_only_values_that_carry():
    """An effect whose fitted value predicts the held-out rows is folded; one fitted
    to a slope the held-out data does not have (a bias ramp that stopped) is not, and
    the RSS the gate reports is the nuisance-refitted one."""
    from lbdu_gtsam.diagnose.regression import Design, held_out_gate, held_out_rss

    rng = np.random.default_rng(0)
    n = 400
    t = np.linspace(0, 1, n)
    nuisance = np.ones((n, 1))
    scale, ramp = rng.standard_normal((n, 1)), t[:, None] - 0.5
    y = 3.0 + 0.5 * scale[:, 0] + 0.05 * rng.standard_normal(n)   # no ramp here
    d = Design(y, np.arange(n) // 4, np.zeros(n // 4, int), nuisance,
               {"gyro_scale": scale, "accel_bias_drift": ramp})
    values = {"gyro_scale": np.array([0.48]), "accel_bias_drift": np.array([0.8])}
    rows = {r.name: r for r in held_out_gate(d, values)}
    assert rows["gyro_scale"].folded and not rows["accel_bias_drift"].folded
    assert rows["gyro_scale"].rss_with < rows["gyro_scale"].rss_without
    r = y - 0.48 * scale[:, 0]
    assert np.isclose(held_out_rss(d, {"gyro_scale": values["gyro_scale"]}),
                      np.sum((r - r.mean()) ** 2))
    # with the ramp continuing, both are folded
    d2 = Design(y + 0.8 * ramp[:, 0], d.group, d.series, nuisance, d.columns)
    assert all(r.folded for r in held_out_gate(d2, values))
