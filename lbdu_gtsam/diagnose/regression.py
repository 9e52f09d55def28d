"""Linear tracing of residuals onto candidate regressors, with honest p-values.

Rows are grouped by window (each window contributes several residual components)
and windows are time-ordered within a recording. The covariance of the estimate
is the Newey-West sandwich over per-window scores, so within-window correlation
and correlation between neighbouring windows do not inflate significance.

Each candidate is tested as a nested model: nuisance (+ already accepted effects)
versus the same plus the candidate's columns, by a HAC Wald test in F form,
``F = theta' V^-1 theta / q`` on ``(q, G - 1)`` degrees of freedom (G windows).
Holm-Bonferroni corrects for testing the whole catalogue at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats as sps

from lbdu_gtsam.diagnose.stats import long_run_covariance, newey_west_lags


@dataclass(frozen=True)
class Design:
    """Stacked regression problem.

    ``y`` (n,) weighted residual rows; ``group`` (n,) window index (time-ordered);
    ``series`` (G,) recording label per window; ``nuisance`` (n,m) columns
    always kept (per-segment bias); ``columns`` name -> (n,q) candidate columns.
    """

    y: np.ndarray
    group: np.ndarray
    series: np.ndarray
    nuisance: np.ndarray
    columns: dict[str, np.ndarray]


@dataclass(frozen=True)
class Fit:
    """OLS fit of ``y`` on ``X`` with a HAC covariance of ``beta``."""

    beta: np.ndarray
    cov: np.ndarray
    rss: float
    n_groups: int


def hac_fit(y: np.ndarray, X: np.ndarray, group: np.ndarray, series: np.ndarray) -> Fit:
    """OLS with a Newey-West sandwich over per-window score sums."""
    XtX = X.T @ X
    XtX_inv = np.linalg.pinv(XtX, rcond=1e-12)
    beta = XtX_inv @ (X.T @ y)
    e = y - X @ beta
    G = int(group.max()) + 1
    scores = np.zeros((G, X.shape[1]))
    np.add.at(scores, group, X * e[:, None])
    S = long_run_covariance(scores, newey_west_lags(G), series)
    cov = XtX_inv @ S @ XtX_inv * G / max(G - 1, 1)
    return Fit(beta, cov, float(e @ e), G)


def wald_f(theta: np.ndarray, cov: np.ndarray, n_groups: int) -> tuple[float, float]:
    """HAC Wald statistic in F form and its p-value; rank-deficient blocks use the
    pseudo-inverse and lose the unidentified directions from the dof."""
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = w > w.max() * 1e-10 if w.size and w.max() > 0 else np.zeros_like(w, bool)
    q = int(keep.sum())
    if q == 0:
        return 0.0, 1.0
    proj = U[:, keep].T @ theta
    f = float(np.sum(proj ** 2 / w[keep])) / q
    return f, float(sps.f.sf(f, q, max(n_groups - 1, 1)))


def holm(p: np.ndarray) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values (monotone, capped at 1)."""
    p = np.asarray(p, float)
    order = np.argsort(p)
    m = len(p)
    adj = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, (m - rank) * p[i])
        adj[i] = min(1.0, running)
    return adj


@dataclass
class CandidateTest:
    """One candidate's nested-model test against the current base model."""

    name: str
    theta: np.ndarray
    stderr: np.ndarray
    f: float
    p: float
    p_holm: float = float("nan")
    explained: float = 0.0  # fraction of the base model's RSS it removes
    step: int = 0


@dataclass
class Selection:
    """Forward selection result: accepted effects in order, and every test made."""

    accepted: list[CandidateTest] = field(default_factory=list)
    tests: list[list[CandidateTest]] = field(default_factory=list)
    rss_nuisance: float = float("nan")


def nested_tests(d: Design, base: np.ndarray, names: list[str], step: int = 0
                    ) -> list[CandidateTest]:
    """Nested test of each candidate in ``names`` added to the ``base`` columns."""
    base_rss = hac_fit(d.y, base, d.group, d.series).rss if base.shape[1] else float(d.y @ d.y)
    out = []
    for name in names:
        C = d.columns[name]
        fit = hac_fit(d.y, np.c_[base, C], d.group, d.series)
        q = C.shape[1]
        theta = fit.beta[-q:]
        V = fit.cov[-q:, -q:]
        f, p = wald_f(theta, V, fit.n_groups)
        explained = max(0.0, (base_rss - fit.rss) / base_rss) if base_rss > 0 else 0.0
        out.append(CandidateTest(name, theta, np.sqrt(np.maximum(np.diag(V), 0.0)), f, p,
                                 explained=explained, step=step))
    for t, pa in zip(out, holm(np.array([t.p for t in out]))):
        t.p_holm = float(pa)
    out.sort(key=lambda t: (-t.explained, t.p))
    return out


def forward_select(d: Design, alpha: float = 0.01, max_effects: int = 3) -> Selection:
    """Add the best significant candidate (Holm-adjusted ``p < alpha``, ranked by
    explained variance) until none is left; each step re-tests the rest."""
    sel = Selection()
    base = d.nuisance
    sel.rss_nuisance = hac_fit(d.y, base, d.group, d.series).rss
    remaining = list(d.columns)
    while remaining and len(sel.accepted) < max_effects:
        tests = nested_tests(d, base, remaining, step=len(sel.accepted))
        sel.tests.append(tests)
        sig = [t for t in tests if t.p_holm < alpha]
        if not sig:
            break
        best = sig[0]
        sel.accepted.append(best)
        base = np.c_[base, d.columns[best.name]]
        remaining.remove(best.name)
    # Final joint estimates of the accepted effects, each adjusted for the others.
    for t, (theta, stderr) in zip(sel.accepted, joint_estimates(d, [t.name for t in sel.accepted])):
        t.theta, t.stderr = theta, stderr
    return sel


def joint_estimates(d: Design, names: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(theta, stderr)`` of each named effect, fitted jointly with the nuisance and the
    others (no selection: every name is kept)."""
    if not names:
        return []
    cols = [d.columns[n] for n in names]
    fit = hac_fit(d.y, np.c_[d.nuisance, *cols], d.group, d.series)
    out, i = [], d.nuisance.shape[1]
    for C in cols:
        q = C.shape[1]
        out.append((fit.beta[i:i + q], np.sqrt(np.maximum(np.diag(fit.cov[i:i + q, i:i + q]), 0.0))))
        i += q
    return out


def held_out_rss(d: Design, values: dict[str, np.ndarray]) -> float:
    """RSS of held-out ``d`` with the effects of ``values`` (name -> theta, fitted
    elsewhere) removed at those values and the nuisance refitted on ``d``."""
    r = d.y.copy()
    for name, theta in values.items():
        r -= d.columns[name] @ np.asarray(theta)
    beta, *_ = np.linalg.lstsq(d.nuisance, r, rcond=None)
    e = r - d.nuisance @ beta
    return float(e @ e)


@dataclass(frozen=True)
class GateRow:
    """One effect through :func:`held_out_gate`: the held-out RSS of the final set with
    and without it (for a dropped one: of the set it was dropped from)."""

    name: str
    rss_with: float
    rss_without: float
    folded: bool


def held_out_gate(d: Design, values: dict[str, np.ndarray]) -> list[GateRow]:
    """Which fitted effects generalize: backward elimination on held-out ``d``, each
    step dropping the effect whose removal lowers the RSS most, until every remaining
    one lowers it (an effect significant where it was fitted but whose value does not
    carry, e.g. a bias ramp that does not continue, is not folded)."""
    keep = dict(values)
    rows = []
    while keep:
        full = held_out_rss(d, keep)
        without = {n: held_out_rss(d, {k: v for k, v in keep.items() if k != n}) for n in keep}
        worst = min(without, key=without.get)
        if without[worst] > full:
            break
        rows.append(GateRow(worst, full, without[worst], False))
        del keep[worst]
    if keep:
        full = held_out_rss(d, keep)
        rows += [GateRow(n, full, held_out_rss(d, {k: v for k, v in keep.items() if k != n}), True)
                 for n in keep]
    return sorted(rows, key=lambda r: list(values).index(r.name))
