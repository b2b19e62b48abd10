"""PAC is reported only with enough first-error cases and errors at t0 + 1."""

import math

import numpy as np
import pytest

from recapa_jax.metrics import (
    PAC_MIN_CASES,
    PAC_MIN_ERRORS,
    MetricsOptions,
    compare,
    error_propagation,
    metrics_from_steps,
    pac_support,
    simulate_markov_errors,
)

OPTS = dict(n_resamples=200, seed=0, warn=False)


def log_with_first_errors(n_cases, n_clean=60, T=12):
    """A step log where ``n_cases`` episodes have a first error at step 2 followed by
    an error at step 3 (q(1) = 1), and the rest are error-free."""
    rows = {k: [] for k in ("episode", "step", "error_action", "error_subgoal", "family")}
    for i in range(n_cases + n_clean):
        for t in range(T):
            err = i < n_cases and t in (2, 3)
            rows["episode"].append(f"ep{i}")
            rows["step"].append(t)
            rows["error_action"].append(int(err))
            rows["error_subgoal"].append(0)
            rows["family"].append("pick" if i % 2 else "heat")
    return rows


@pytest.mark.parametrize("n_cases", [1, 2])
def test_few_first_errors_give_undefined_pac(n_cases):
    res = metrics_from_steps(log_with_first_errors(n_cases), k=5, **OPTS)
    lvl = res["action"]
    assert lvl.n_cases == n_cases
    # q(k) itself is a rate and stays reported; PAC, AUC-PAC and the PAC slope do not
    assert lvl.case_rate[1].value == 1.0
    for k in (1, 2, 3):
        assert not lvl.pac_ratio[k].defined
        assert f"{n_cases} observed at lag 1 (< pac_min_cases=20)" in lvl.pac_ratio[k].reason
    for w in (3, 5):
        assert not lvl.auc_pac[w].defined and "pac_min_cases" in lvl.auc_pac[w].reason
    assert not lvl.pac_slope.defined and "pac_min_cases" in lvl.pac_slope.reason
    d = lvl.to_dict()
    assert d["auc_pac"]["5"]["value"] is None and d["auc_pac"]["5"]["ci"] == [None, None]
    assert d["pac_ratio"]["2"]["value"] is None
    assert any("PAC_k, AUC-PAC and the PAC slope are not reported" in n for n in lvl.notes)
    assert "undefined" in str(lvl)
    # the replicates of an undefined number are NaN, so nothing downstream can use them
    assert np.isnan(lvl.replicates["auc_pac"]).all()
    assert np.isnan(lvl.replicates["pac_ratio"]).all()


def test_rule_thresholds_and_reasons():
    assert (PAC_MIN_CASES, PAC_MIN_ERRORS) == (20, 5)
    assert pac_support(20, 5) is None
    assert "pac_min_cases=20" in pac_support(19, 19)
    assert "4 of 30 cases have an error at t0+1 (< pac_min_errors=5)" in pac_support(30, 4)
    assert pac_support(3, 0, min_cases=0, min_errors=0) is None
    # at the threshold: 20 cases with q(1) = 1 -> defined
    lvl = metrics_from_steps(log_with_first_errors(20), k=3, **OPTS)["action"]
    assert lvl.pac_ratio[1].value == 1.0 and lvl.auc_pac[3].defined
    # options move the thresholds
    lvl = metrics_from_steps(log_with_first_errors(20), k=3, pac_min_cases=21, **OPTS)["action"]
    assert not lvl.pac_ratio[1].defined
    with pytest.raises(ValueError, match="pac_min_cases must be >= 0; got -1"):
        MetricsOptions(pac_min_cases=-1)


def test_rare_errors_right_after_the_first_one():
    # many cases, but q(1) rests on 3 errors at t0+1: the ratio would explode
    E, T = 400, 20
    e = np.zeros((E, T), dtype=bool)
    e[:, 5] = True  # every episode has its first error at step 5
    e[:3, 6] = True  # three of them have an error right after
    e[:200, 9] = True  # half of them at t0+4: PAC_4 would be 0.5 / (3/400) = 67
    r = error_propagation(e, k=4, windows=(3,), estimator="simple", **OPTS)
    assert r.case_rate[1].value == pytest.approx(3 / 400)
    assert not r.pac_ratio[4].defined
    assert "3 of 400 cases have an error at t0+1 (< pac_min_errors=5)" in r.pac_ratio[4].reason
    # a comparison with such a model says why, instead of a number
    other = error_propagation(e, k=4, windows=(3,), estimator="simple", **{**OPTS, "seed": 1})
    from recapa_jax.metrics import MetricsResult

    c = compare(MetricsResult({"action": r}), MetricsResult({"action": other}))
    row = c.rows["action"]["AUC-PAC_3"]["difference"]
    assert not row.defined and "pac_min_errors" in row.reason


def test_defined_pac_ci_is_the_ratio_of_resampled_rates():
    e, L = simulate_markov_errors(3000, 30, 0.6, 0.1, seed=2)
    r = error_propagation(e, L, k=5, estimator="simple", **OPTS)
    rep = r.replicates
    ratio = rep["case_rate"] / rep["case_rate"][:, :1]  # q*(k) / q*(1), same resample
    np.testing.assert_allclose(rep["pac_ratio"], ratio, rtol=1e-12)
    lo, hi = np.nanquantile(ratio[:, 3], [0.025, 0.975])
    assert r.pac_ratio[4].ci == pytest.approx((lo, hi))
    assert r.auc_pac[5].ci[0] > 0  # a ratio of rates cannot go negative
    assert math.isfinite(r.pac_slope.value)
