"""Residual statistics: mean and trend, whiteness, consistency, spectrum.

Everything here works on a time-ordered series of per-window residuals, one row
per non-overlapping window, so neighbouring rows are the only correlated ones
(GT noise, bias drift). Standard errors use a Newey-West (HAC) long-run variance
for that reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal, stats


def newey_west_lags(n: int) -> int:
    """The usual automatic bandwidth ``floor(4 (n/100)^(2/9))``, at least 1."""
    return max(1, int(np.floor(4.0 * (n / 100.0) ** (2.0 / 9.0))))


def long_run_covariance(scores: np.ndarray, lags: int, series: np.ndarray | None = None
                        ) -> np.ndarray:
    """Newey-West (Bartlett kernel) sum of ``scores`` (G,k) outer products.

    ``series`` (G,) labels rows from separate recordings; lagged products are only
    taken within one recording, so a sequence boundary is not treated as adjacent.
    """
    s = np.asarray(scores, dtype=float)
    if s.ndim == 1:
        s = s[:, None]
    series = np.zeros(len(s), dtype=int) if series is None else np.asarray(series)
    S = s.T @ s
    for lag in range(1, lags + 1):
        same = series[lag:] == series[:-lag]
        a, b = s[lag:][same], s[:-lag][same]
        w = 1.0 - lag / (lags + 1.0)
        S += w * (a.T @ b + b.T @ a)
    return S


@dataclass(frozen=True)
class MeanTrend:
    """Mean and linear trend of a series with HAC standard errors.

    ``slope`` is per second of ``t`` (the window start times, s).
    """

    mean: float
    mean_se: float
    mean_p: float
    slope: float
    slope_se: float
    slope_p: float


def mean_trend(t_s: np.ndarray, x: np.ndarray, series: np.ndarray | None = None) -> MeanTrend:
    """OLS of ``x`` on ``[1, t - mean(t)]`` with Newey-West standard errors."""
    t = np.asarray(t_s, float)
    x = np.asarray(x, float)
    n = len(x)
    X = np.c_[np.ones(n), t - t.mean()]
    beta, *_ = np.linalg.lstsq(X, x, rcond=None)
    e = x - X @ beta
    XtX_inv = np.linalg.pinv(X.T @ X)
    S = long_run_covariance(X * e[:, None], newey_west_lags(n), series)
    V = XtX_inv @ S @ XtX_inv * n / max(n - 2, 1)
    se = np.sqrt(np.maximum(np.diag(V), 0.0))
    p = 2.0 * stats.t.sf(np.abs(beta) / np.where(se > 0, se, np.inf), max(n - 2, 1))
    return MeanTrend(float(beta[0]), float(se[0]), float(p[0]),
                     float(beta[1]), float(se[1]), float(p[1]))


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocorrelation ``rho_1 .. rho_max_lag`` of a demeaned series."""
    x = np.asarray(x, float) - np.mean(x)
    d = float(x @ x)
    if d == 0.0:
        return np.zeros(max_lag)
    return np.array([float(x[k:] @ x[:-k]) / d for k in range(1, max_lag + 1)])


def ljung_box(x: np.ndarray, lags: int) -> tuple[float, float]:
    """Ljung-Box ``Q = n(n+2) sum rho_k^2/(n-k)`` and its chi^2_lags p-value (H0: white)."""
    n = len(x)
    rho = autocorrelation(x, lags)
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, lags + 1))))
    return q, float(stats.chi2.sf(q, lags))


@dataclass(frozen=True)
class Consistency:
    """Whitened residuals ``z`` against N(0, I): ``chi2 = sum z^2`` over ``dof`` terms.

    ``p`` is two-sided: small when the claimed covariance is too small
    (``ratio > 1``, overconfident) or too large (``ratio < 1``, conservative).
    """

    chi2: float
    dof: float
    p: float

    @property
    def ratio(self) -> float:
        return self.chi2 / self.dof if self.dof else float("nan")

    def verdict(self, alpha: float = 0.01) -> str:
        if self.p >= alpha:
            return "HOLDS"
        return "FAILS (overconfident)" if self.ratio > 1 else "FAILS (conservative)"


def consistency(z: np.ndarray) -> Consistency:
    """NEES-style test of whitened residuals ``z`` (any shape, all entries used)."""
    z = np.asarray(z, float).ravel()
    z = z[np.isfinite(z)]
    return chi2_test(float(z @ z), int(z.size))


def chi2_test(chi2: float, dof: float) -> Consistency:
    """Two-sided test of a sum of squares ``chi2`` against chi^2(``dof``); ``dof`` may
    be fractional (an effective dof, e.g. after an optimizer's leverage)."""
    if not dof > 0:
        return Consistency(float("nan"), 0, float("nan"))
    tail = min(stats.chi2.sf(chi2, dof), stats.chi2.cdf(chi2, dof))
    return Consistency(chi2, dof, float(min(1.0, 2.0 * tail)))


@dataclass(frozen=True)
class Spectrum:
    """Welch periodogram of a residual series sampled once per window."""

    f_hz: np.ndarray
    psd: np.ndarray

    @property
    def peak_hz(self) -> float:
        return float(self.f_hz[1:][np.argmax(self.psd[1:])]) if len(self.f_hz) > 1 else 0.0

    @property
    def flatness(self) -> float:
        """Spectral flatness (geometric / arithmetic mean), 1 for white noise."""
        p = self.psd[1:][self.psd[1:] > 0]
        return float(np.exp(np.mean(np.log(p))) / np.mean(p)) if p.size else float("nan")


def spectrum(x: np.ndarray, rate_hz: float) -> Spectrum:
    x = np.asarray(x, float)
    f, p = signal.welch(x - x.mean(), fs=rate_hz, nperseg=min(len(x), 64))
    return Spectrum(f, p)


@dataclass(frozen=True)
class Hat:
    """Three-cornered hat of two residual series against two references, per column.

    ``r_a = e + x_a`` and ``r_b = e + x_b`` share the sensor's error ``e``; with ``x_a``,
    ``x_b`` and ``e`` independent, ``E[r_a r_b] = var(e)`` and the rest of each series'
    second moment is its reference's (the pairwise form of Gray and Allan's hat).
    Second moments are uncentred, as a chi^2 is. ``se_sensor``: the standard error of
    ``var_sensor`` (Newey-West over rows). A negative variance is estimation noise, or
    references whose errors are correlated with the sensor's.
    """

    n: int
    var_sensor: np.ndarray   # (k,)
    var_ref_a: np.ndarray
    var_ref_b: np.ndarray
    se_sensor: np.ndarray


def three_cornered_hat(r_a: np.ndarray, r_b: np.ndarray, series: np.ndarray | None = None
                       ) -> Hat:
    """:class:`Hat` of paired residual rows ``r_a``, ``r_b`` (n,k)."""
    r_a, r_b = np.asarray(r_a, float), np.asarray(r_b, float)
    prod = r_a * r_b
    var_e = prod.mean(0)
    n = len(prod)
    lrv = np.diag(long_run_covariance(prod - var_e, newey_west_lags(n), series)) / n
    return Hat(n, var_e, (r_a ** 2).mean(0) - var_e, (r_b ** 2).mean(0) - var_e,
               np.sqrt(lrv / n))
