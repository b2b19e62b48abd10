"""Analytic ground truth: a two-state Markov error chain has EPR_k = (a - b)^k.

Also: CI coverage over repeated simulations, and the censoring correction on a
simulated case with known, heavily informative censoring.
"""

import numpy as np
import pytest

from recapa_jax.metrics import (
    error_propagation,
    markov_case_rate,
    markov_control_rate,
    markov_epr,
    simulate_markov_errors,
)

A, B = 0.6, 0.1  # lambda = a - b = 0.5


def test_analytic_formulas():
    lags = np.arange(1, 6)
    np.testing.assert_allclose(
        markov_case_rate(A, B, lags) - markov_control_rate(A, B, lags), markov_epr(A, B, lags)
    )
    # against the matrix power
    P = np.array([[1 - B, B], [1 - A, A]])
    for k in lags:
        Pk = np.linalg.matrix_power(P, int(k))
        assert Pk[1, 1] == pytest.approx(markov_case_rate(A, B, [k])[0])
        assert Pk[0, 1] == pytest.approx(markov_control_rate(A, B, [k])[0])
    with pytest.raises(ValueError, match="a = 1.5 is not a probability"):
        markov_epr(1.5, 0.1, lags)


@pytest.mark.parametrize("estimator", ["simple", "matched"])
def test_estimates_inside_ci_around_analytic(estimator):
    e, L = simulate_markov_errors(20_000, 40, A, B, seed=11)
    kw = {}
    if estimator == "matched":
        rng = np.random.default_rng(5)
        kw = dict(subgoal=rng.integers(0, 3, size=e.shape), category=rng.integers(0, 2, 20_000))
    r = error_propagation(e, L, k=5, estimator=estimator, n_resamples=300, seed=1, warn=False, **kw)
    lags = np.arange(1, 6)
    truth = markov_epr(A, B, lags)
    qt = markov_case_rate(A, B, lags)
    for k, t, q in zip(lags, truth, qt, strict=True):
        lo, hi = r.epr[k].ci
        assert lo <= t <= hi, (k, r.epr[k], t)
        lo, hi = r.case_rate[k].ci
        assert lo <= q <= hi, (k, r.case_rate[k], q)
        lo, hi = r.pac_ratio[k].ci
        assert lo <= q / qt[0] <= hi
    auc3 = truth[:3].sum()
    assert r.auc_epr[3].ci[0] <= auc3 <= r.auc_epr[3].ci[1]


@pytest.mark.parametrize("estimator", ["simple", "matched"])
def test_ci_coverage_at_nominal_rate(estimator):
    # 100 independent simulations of 800 episodes; X = how many 95% CIs cover the truth.
    # Under nominal coverage X ~ Binomial(100, 0.95): mean 95, sd 2.18. We accept
    # X >= 88 (about mean - 3 sd: a correct interval fails with probability < 0.5%).
    # Intervals that are too wide would pass that, so the mean CI width is also
    # checked against the normal approximation. Seeded: the outcome is deterministic.
    n_rep = 100
    lags = np.arange(1, 4)
    truth = markov_epr(A, B, lags)
    q_true = markov_case_rate(A, B, lags)
    slope_true = -np.polyfit(lags, np.log(q_true), 1)[0]
    cover = np.zeros(len(lags) + 2, dtype=int)
    widths = []
    for rep in range(n_rep):
        e, L = simulate_markov_errors(800, 30, A, B, seed=1000 + rep)
        kw = {}
        if estimator == "matched":
            kw = dict(subgoal=np.random.default_rng(rep).integers(0, 3, size=e.shape))
        r = error_propagation(
            e,
            L,
            k=3,
            windows=(3,),
            estimator=estimator,
            n_resamples=200,
            seed=rep,
            warn=False,
            **kw,
        )
        for j, k in enumerate(lags):
            lo, hi = r.epr[k].ci
            cover[j] += lo <= truth[j] <= hi
        cover[3] += r.case_rate[2].ci[0] <= q_true[1] <= r.case_rate[2].ci[1]
        cover[4] += r.pac_slope.ci[0] <= slope_true <= r.pac_slope.ci[1]
        widths.append(r.epr[1].ci[1] - r.epr[1].ci[0])
    assert np.all(cover >= 88), cover
    # normal-approximation width of EPR_1 = q(1) - p(1): the case term dominates,
    # sd ~ sqrt(q(1) (1 - q(1)) / n_cases) with about 740 cases of 800 episodes
    q1 = q_true[0]
    approx = 2 * 1.96 * np.sqrt(q1 * (1 - q1) / 740)
    assert 0.8 * approx < np.mean(widths) < 1.4 * approx


def _censored_mixture(seed=3):
    # Category 0: persistent errors (a=0.95, b=0.15), short episodes (6..12 steps).
    # Category 1: quick recovery (a=0.2, b=0.15), long episodes (40 steps).
    # Censoring at lag k hits category 0 much more, so complete-case estimates are
    # pulled toward category 1; censoring is independent of the outcome given the
    # category, so IPCW with category strata is unbiased.
    E, T = 6000, 40
    rng = np.random.default_rng(seed)
    cat = np.arange(E) % 2
    a = np.where(cat == 0, 0.95, 0.2)
    b = np.full(E, 0.15)
    L = np.where(cat == 0, rng.integers(6, 13, E), T)
    e, L = simulate_markov_errors(E, T, a, b, lengths=L, seed=seed)
    return e, L, cat, a, b


def test_ipcw_removes_censoring_bias():
    e, L, cat, a, b = _censored_mixture()
    has = e.any(axis=1)
    lags = np.arange(1, 9)
    # truth over the cases (episodes with an observed first error), had they continued
    q_true = np.mean([markov_case_rate(a[i], b[i], lags) for i in np.flatnonzero(has)], axis=0)
    epr_true = np.mean([markov_epr(a[i], b[i], lags) for i in np.flatnonzero(has)], axis=0)
    kw = dict(
        k=8, windows=(), category=cat, estimator="matched", n_resamples=200, seed=0, warn=False
    )
    cc = error_propagation(e, L, ipcw=False, **kw)
    iw = error_propagation(e, L, ipcw=True, **kw)
    assert iw.settings["ipcw_strata"] == ["t0", "category"]
    assert iw.settings["match_on"] == ["category"]
    for k in range(3, 9):
        j = k - 1
        # the case probability q(k) (the PAC numerator): bias of 0.04-0.18 without IPCW
        c, w = cc.case_rate[k], iw.case_rate[k]
        assert not c.ci[0] <= q_true[j] <= c.ci[1], (k, c, q_true[j])
        assert w.ci[0] <= q_true[j] <= w.ci[1], (k, w, q_true[j])
        if k >= 5:
            assert abs(c.value - q_true[j]) > 3 * (w.ci[1] - w.ci[0]) / 2
        # the matched EPR (controls matched on category): bias of 0.03-0.05 without IPCW
        c, w = cc.epr[k], iw.epr[k]
        assert not c.ci[0] <= epr_true[j] <= c.ci[1], (k, c, epr_true[j])
        assert w.ci[0] <= epr_true[j] <= w.ci[1], (k, w, epr_true[j])
