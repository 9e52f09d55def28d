"""Causal cubic Hermite spline of the IMU input."""

import numpy as np

from lbdu_gtsam.spline import CausalHermiteSpline, knot_slopes

RNG = np.random.default_rng(1)


def _knots(n=30):
    t = np.cumsum(RNG.uniform(0.004, 0.006, n))
    return t, RNG.normal(size=(n, 6))


def test_interpolates_knots_with_backward_difference_slopes():
    t, u = _knots()
    S = CausalHermiteSpline(t, u)
    np.testing.assert_allclose(S(t), u, atol=1e-12)
    m = S.derivative(t)
    np.testing.assert_allclose(m[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(m[1:], (u[1:] - u[:-1]) / np.diff(t)[:, None], rtol=1e-9)
    np.testing.assert_allclose(knot_slopes(t, u), m, rtol=1e-9, atol=1e-9)


def test_derivative_continuous_at_knots():
    t, u = _knots()
    S = CausalHermiteSpline(t, u)
    eps = 1e-11
    inner = t[1:-1]
    np.testing.assert_allclose(S.derivative(inner - eps), S.derivative(inner + eps), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(S(inner - eps), S(inner + eps), atol=1e-6)
    # and the derivative is the numerical derivative of S inside a segment
    tm = 0.5 * (t[3] + t[4])
    num = (S(np.array([tm + 1e-7])) - S(np.array([tm - 1e-7]))) / 2e-7
    np.testing.assert_allclose(S.derivative(np.array([tm])), num, rtol=1e-5)


def test_causal():
    t, u = _knots()
    S = CausalHermiteSpline(t, u)
    u2 = u.copy()
    u2[12:] += RNG.normal(size=u2[12:].shape)  # change the future from sample 12 on
    S2 = CausalHermiteSpline(t, u2)
    q = np.linspace(t[0], t[11], 200)  # segments up to [t_10, t_11] only use samples <= 11
    np.testing.assert_array_equal(S(q), S2(q))
    np.testing.assert_array_equal(S.derivative(q), S2.derivative(q))


def test_linear_signal_reproduced_after_first_knot():
    t = np.cumsum(RNG.uniform(0.004, 0.006, 20))
    c, d = RNG.normal(size=6), RNG.normal(size=6)
    u = c + t[:, None] * d
    S = CausalHermiteSpline(t, u)
    q = np.linspace(t[1], t[-1], 333)
    np.testing.assert_allclose(S(q), c + q[:, None] * d, atol=1e-12)
    np.testing.assert_allclose(S.derivative(q), np.tile(d, (len(q), 1)), atol=1e-9)
    # the first segment is not linear: S'(t_0) = 0 by construction
    mid = np.array([0.5 * (t[0] + t[1])])
    assert np.abs(S(mid) - (c + mid[:, None] * d)).max() > 1e-6
