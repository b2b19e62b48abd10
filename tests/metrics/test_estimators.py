"""Hand-computed toy cases for every estimator (values worked out in the comments)."""

import math
import warnings

import numpy as np
import pytest

from recapa_jax.metrics import (
    CensoringWarning,
    MetricsOptions,
    auc_epr,
    auc_pac,
    error_propagation,
    metrics_from_arrays,
    pac_ratio,
    pac_slope,
)

NO_BOOT = dict(n_resamples=0, warn=False)
# hand-computed toy cases have a handful of cases: switch the PAC support rule off
TOY_PAC = dict(pac_min_cases=0, pac_min_errors=0)


def toy_simple():
    # ep0: t0=2, k=1 -> e3=1, k=2 -> e4=0, k=3 -> e5=0, k=4 censored (2+4 = L)
    # ep1: t0=1, k=1 -> 0, k=2 -> 1, k=3 censored
    # ep2: t0=4 = L-1, censored at every lag
    # ep3: no error (controls only)
    rows = [[0, 0, 1, 1, 0, 0], [0, 1, 0, 1], [0, 0, 0, 0, 1], [0, 0, 0]]
    T = 6
    e = np.zeros((4, T), dtype=int)
    for i, r in enumerate(rows):
        e[i, : len(r)] = r
    return e, np.array([len(r) for r in rows])


def test_simple_estimator_by_hand():
    e, L = toy_simple()
    r = error_propagation(
        e, L, k=4, windows=(3,), estimator="simple", ipcw=False, **TOY_PAC, **NO_BOOT
    )
    # q(1) = (1 + 0)/2, q(2) = (0 + 1)/2, q(3) = 0/1, q(4): no observed case
    assert r.case_rate[1].value == 0.5 and r.case_rate[1].n == 2
    assert r.case_rate[2].value == 0.5
    assert r.case_rate[3].value == 0.0 and r.case_rate[3].n == 1
    assert math.isnan(r.case_rate[4].value)
    assert "no case observed at lag 4" in r.case_rate[4].reason
    # controls = error-free prefix steps t~ with t~+k < L:
    # k=1: ep0 t~=0,1 -> e1,e2 = 0,1; ep1 t~=0 -> 1; ep2 t~=0..3 -> 0,0,0,1; ep3 t~=0,1 -> 0,0
    #      9 controls, 3 errors
    # k=2: ep0 -> e2,e3 = 1,1; ep1 -> e2 = 0; ep2 t~=0..2 -> 0,0,1; ep3 t~=0 -> 0: 7 controls, 3
    assert r.control_rate[1].value == pytest.approx(3 / 9)
    assert r.control_rate[1].n == 9
    assert r.control_rate[2].value == pytest.approx(3 / 7)
    assert r.epr[1].value == pytest.approx(0.5 - 1 / 3)
    assert r.epr[2].value == pytest.approx(0.5 - 3 / 7)
    assert r.epr[1].n == 2
    assert math.isnan(r.epr[4].value) and "no case observed" in r.epr[4].reason
    # k=3 controls: ep0 t~=0,1 -> e3,e4 = 1,0; ep1 t~=0 -> e3 = 1; ep2 t~=0,1 -> e3,e4 = 0,1:
    # 3 of 5
    assert r.epr[3].value == pytest.approx(0.0 - 0.6)
    assert r.auc_epr[3].value == pytest.approx((0.5 - 1 / 3) + (0.5 - 3 / 7) - 0.6)
    # PAC_k = q(k)/q(1)
    assert r.pac_ratio[2].value == pytest.approx(1.0)
    assert r.pac_ratio[3].value == pytest.approx(0.0)
    assert r.n_cases == 3 and r.n_episodes == 4


def test_mask_equals_lengths():
    e, L = toy_simple()
    mask = np.arange(6)[None, :] < L[:, None]
    e_nan = np.where(mask, e, np.nan)  # padding may hold anything
    a = error_propagation(e, L, k=3, estimator="simple", **NO_BOOT)
    b = error_propagation(e_nan, mask=mask, k=3, estimator="simple", **NO_BOOT)
    assert a.to_dict()["epr"] == b.to_dict()["epr"]


def test_ipcw_by_hand():
    # category A: A1 = [1,1,1,0] (k=1: 1, k=2: 1), A2 = [1,1] (k=1: 1, k=2 censored)
    # category B: B1 = B2 = [1,0,0,0] (k=1: 0, k=2: 0)
    e = np.array([[1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]])
    L = np.array([4, 2, 4, 4])
    cat = np.array(["A", "A", "B", "B"])
    cc = error_propagation(e, L, k=2, estimator="simple", ipcw=False, category=cat, **NO_BOOT)
    iw = error_propagation(
        e,
        L,
        k=2,
        estimator="simple",
        ipcw=True,
        ipcw_strata=("category",),
        category=cat,
        **NO_BOOT,
    )
    # complete case q(2) = (1 + 0 + 0) / 3; IPCW: A rate 1/1 weighted by N_A = 2,
    # B rate 0/2 weighted by N_B = 2 -> (2*1 + 2*0) / 4
    assert cc.case_rate[2].value == pytest.approx(1 / 3)
    assert iw.case_rate[2].value == pytest.approx(0.5)
    assert iw.case_rate[1].value == pytest.approx(0.5) == cc.case_rate[1].value
    assert iw.settings["ipcw_strata"] == ["category"]


def test_ipcw_t0_bins_collapse_within_category():
    # Two t0 bins inside category A; at k=2 the late bin is fully censored: its cases go
    # to the early bin of the same category (not to category B).
    # A: early cases [1,1,1,0,0] (t0=0, k=2: 1) x2; late case t0=3, L=5 (k=2 censored)
    # B: [1,0,0,0,0] x2 (k=2: 0)
    e = np.array(
        [
            [1, 1, 1, 0, 0],
            [1, 1, 1, 0, 0],
            [0, 0, 0, 1, 1],
            [1, 0, 0, 0, 0],
            [1, 0, 0, 0, 0],
        ]
    )
    L = np.full(5, 5)
    cat = np.array([0, 0, 0, 1, 1])
    r = error_propagation(
        e,
        L,
        k=2,
        estimator="simple",
        category=cat,
        ipcw_strata=("t0", "category"),
        ipcw_t0_bins=2,
        **NO_BOOT,
    )
    # A carries 3 of 5 cases with rate 1, B 2 of 5 with rate 0
    assert r.case_rate[2].value == pytest.approx(3 / 5)
    assert r.diagnostics["ipcw_coverage"][2] == pytest.approx(1.0)


def toy_matched():
    # ep0: e=[0,1,0] sub=[0,0,1]  -> case t0=1 in cell sub=0, k=1 outcome 0
    # ep1: e=[0,0,0] sub=[0,1,1]  -> controls only
    # ep2: e=[0,0,1,1] sub=[1,0,0,0] -> case t0=2 in cell sub=0, k=1 outcome 1
    e = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1]])
    L = np.array([3, 3, 4])
    sub = np.array([[0, 0, 1, 0], [0, 1, 1, 0], [1, 0, 0, 0]])
    return e, L, sub


def test_matched_exact_by_hand():
    e, L, sub = toy_matched()
    # k=1 controls (t~+1 < L, error-free prefix): (ep,t~)->outcome, cell
    # (0,0)->1 sub0; (1,0)->0 sub0; (1,1)->0 sub1; (2,0)->0 sub1; (2,1)->1 sub0
    # cell sub0 rate = 2/3; both cases in sub0: EPR = ((0 - 2/3) + (1 - 2/3)) / 2 = -1/6
    r = error_propagation(
        e, L, k=2, windows=(), estimator="matched", subgoal=sub, ipcw=False, **NO_BOOT
    )
    assert r.settings["match_on"] == ["subgoal"]
    assert r.epr[1].value == pytest.approx(-1 / 6)
    assert r.control_rate[1].value == pytest.approx(2 / 3)
    assert r.epr[1].n == 2
    # k=2: both cases censored
    assert math.isnan(r.epr[2].value)
    # the simple estimator pools the 5 controls: 2/5 -> EPR = 1/2 - 2/5
    s = error_propagation(e, L, k=2, windows=(), estimator="simple", ipcw=False, **NO_BOOT)
    assert s.epr[1].value == pytest.approx(0.1)
    # no matching keys = one cell of every control = the simple estimator here
    n = error_propagation(
        e, L, k=2, windows=(), estimator="matched", match_on=(), ipcw=False, subgoal=sub, **NO_BOOT
    )
    assert n.epr[1].value == pytest.approx(0.1)


def test_matched_exclude_own_by_hand():
    e, L, sub = toy_matched()
    # case ep0: sub0 controls of other episodes (1,0)->0, (2,1)->1: 1/2
    # case ep2: (0,0)->1, (1,0)->0: 1/2 -> EPR = ((0 - .5) + (1 - .5)) / 2 = 0
    r = error_propagation(
        e,
        L,
        k=1,
        windows=(),
        estimator="matched",
        subgoal=sub,
        ipcw=False,
        exclude_own_episode=True,
        **NO_BOOT,
    )
    assert r.epr[1].value == pytest.approx(0.0)
    assert r.control_rate[1].value == pytest.approx(0.5)


def test_matched_unmatched_case_flagged():
    e, L, sub = toy_matched()
    sub2 = sub.copy()
    sub2[2, 2] = 7  # ep2's case now sits in a cell with no control
    r = error_propagation(
        e, L, k=1, windows=(), estimator="matched", subgoal=sub2, ipcw=False, **NO_BOOT
    )
    # only ep0 is matched: 0 - 2/3 with sub0 controls (0,0)->1, (1,0)->0, (2,1)->1
    assert r.epr[1].value == pytest.approx(-2 / 3)
    assert r.epr[1].n == 1
    assert any("no control" in n for n in r.notes)


def test_matched_latent_nearest_neighbour_by_hand():
    e, L, sub = toy_matched()
    z = np.zeros(e.shape + (1,))
    z[0, :3, 0] = [9.9, 0.0, 0.0]  # ep0 case at t0=1: z=0
    z[1, :3, 0] = [0.1, 5.0, 0.0]
    z[2, :4, 0] = [9.0, 0.05, 10.0, 0.0]  # ep2 case at t0=2: z=10
    # ep0 (z=0): other-episode controls (1,0) z=.1 ->0, (1,1) z=5 ->0, (2,0) z=9 ->0,
    #   (2,1) z=.05 ->1: nearest (2,1) -> r=1; 2 nearest -> (2,1),(1,0) -> r=.5
    # ep2 (z=10): (0,0) z=9.9 ->1, (1,0) ->0, (1,1) z=5 ->0: nearest (0,0) -> r=1;
    #   2 nearest (0,0),(1,1) -> .5
    kw = dict(k=1, windows=(), estimator="matched", match_on=("latent",), latent=z, ipcw=False)
    r1 = error_propagation(e, L, n_neighbors=1, **kw, **NO_BOOT)
    assert r1.epr[1].value == pytest.approx(((0 - 1) + (1 - 1)) / 2)
    r2 = error_propagation(e, L, n_neighbors=2, **kw, **NO_BOOT)
    assert r2.epr[1].value == pytest.approx(0.0)


def test_pac_functions_by_hand():
    q = np.array([0.5, 0.25, 0.125, 0.0625])
    np.testing.assert_allclose(pac_ratio(q), [1, 0.5, 0.25, 0.125])
    # ln q(D) = ln .5 - (D-1) ln 2 -> PAC = ln 2
    assert pac_slope(q, np.arange(1, 5)) == pytest.approx(math.log(2))
    assert auc_pac(pac_ratio(q), 3) == pytest.approx((1 + 0.5 + 0.25) / 3)
    assert auc_epr(np.array([0.3, 0.2, 0.1, 0.0]), 3) == pytest.approx(0.6)
    # eps regularisation: q(1) = 0 -> denominator eps; eps = 0 -> NaN
    qz = np.array([0.0, 0.01, 0.02])
    np.testing.assert_allclose(pac_ratio(qz, eps=0.01), [0, 1, 2])
    assert np.isnan(pac_ratio(qz, eps=0)).all()
    assert np.isfinite(pac_slope(qz, np.arange(1, 4), eps=1e-3))
    assert np.isnan(pac_slope(qz, np.arange(1, 4), eps=0))


def test_pac_through_the_estimator():
    # q(k) for three lags from 4 cases all observed: q = [1, .5, .25]
    e = np.array(
        [
            [1, 1, 1, 1],
            [1, 1, 1, 0],
            [1, 1, 0, 0],
            [1, 1, 0, 0],
        ]
    )
    r = error_propagation(e, k=3, windows=(3,), estimator="simple", **TOY_PAC, **NO_BOOT)
    assert [r.case_rate[k].value for k in (1, 2, 3)] == pytest.approx([1.0, 0.5, 0.25])
    assert r.pac_ratio[3].value == pytest.approx(0.25)
    assert r.auc_pac[3].value == pytest.approx((1 + 0.5 + 0.25) / 3)
    assert r.pac_slope.value == pytest.approx(math.log(2))
    assert r.settings["pac_range"] == [1, 3]


def _pac_without_rule(e, pac_eps):
    off = dict(pac_min_cases=0, pac_min_errors=0)
    return error_propagation(
        e, k=3, windows=(3,), estimator="simple", pac_eps=pac_eps, **off, **NO_BOOT
    )


def test_pac_eps_note():
    # no error right after any first error: q(1) = 0
    e = np.array([[1, 0, 1, 0], [1, 0, 0, 1], [0, 0, 0, 0]])
    # q(1) = 0 has no support under the PAC rule: undefined, with the reason
    r = error_propagation(
        e, k=3, windows=(3,), estimator="simple", pac_eps=0.01, pac_min_cases=1, **NO_BOOT
    )
    assert math.isnan(r.pac_ratio[2].value) and "pac_min_errors=5" in r.pac_ratio[2].reason
    assert any("not reported" in n for n in r.notes)
    # the eps regularisation itself, with the rule switched off (thresholds 0)
    r = _pac_without_rule(e, pac_eps=0.01)
    assert r.case_rate[1].value == 0.0
    assert r.pac_ratio[2].value == pytest.approx(0.5 / 0.01)
    assert any("regularised" in n for n in r.notes)
    r0 = _pac_without_rule(e, pac_eps=0.0)
    assert math.isnan(r0.pac_ratio[2].value)
    assert "pac_eps = 0" in r0.pac_ratio[2].reason
    assert math.isnan(r0.pac_slope.value) and r0.pac_slope.reason


def test_epr_slope_by_hand():
    e, L = toy_simple()
    r = error_propagation(e, L, k=3, windows=(3,), estimator="simple", ipcw=False, **NO_BOOT)
    epr = np.array([r.epr[k].value for k in (1, 2, 3)])
    x = np.array([1, 2, 3.0])
    assert r.epr_slope.value == pytest.approx(np.polyfit(x, epr, 1)[0])


def test_no_errors_is_flagged_undefined():
    e = np.zeros((5, 8), dtype=bool)
    r = error_propagation(e, k=3, estimator="simple", n_resamples=50, warn=False)
    assert r.n_cases == 0
    d = r.to_dict()
    assert d["epr"]["1"]["value"] is None
    assert "no episode has an error" in d["epr"]["1"]["reason"]
    assert d["auc_epr"]["3"]["value"] is None and "reason" in d["auc_epr"]["3"]
    assert d["pac_slope"]["value"] is None
    assert "undefined" in str(r)


def test_k_larger_than_every_episode():
    e = np.array([[0, 1, 1], [1, 0, 0]])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        r = error_propagation(e, k=5, windows=(3,), estimator="simple", n_resamples=20)
    assert any(issubclass(x.category, CensoringWarning) for x in w)
    assert math.isnan(r.epr[5].value)
    assert "every episode with an error ends before t0+5" in r.epr[5].reason
    assert r.censoring.flagged  # the guard names the lags
    assert math.isnan(r.auc_epr[3].value) and "k=[3]" in r.auc_epr[3].reason


def test_censoring_guard_quantile():
    # remaining horizons L-1-t0 = 9, 9, 3, 1 -> 25th percentile 2.5: k=1,2 safe, k=3 flagged
    e = np.zeros((4, 10), dtype=bool)
    e[0, 0] = e[1, 0] = e[2, 6] = e[3, 8] = True
    with pytest.warns(CensoringWarning, match=r"\[3\]"):
        r = error_propagation(e, k=3, windows=(), estimator="simple", n_resamples=0)
    assert r.censoring.remaining_horizon_q == pytest.approx(2.5)
    assert r.censoring.max_safe_lag == 2
    assert r.censoring.flagged == (3,)


def test_case_times_override():
    e = np.array([[0, 1, 1, 0], [0, 0, 1, 0], [0, 0, 0, 0]], dtype=bool)
    r = error_propagation(
        e,
        k=1,
        windows=(),
        estimator="simple",
        ipcw=False,
        case_times=np.array([1, -1, -1]),
        **NO_BOOT,
    )
    assert r.n_cases == 1 and r.case_rate[1].value == 1.0
    with pytest.raises(ValueError, match="not an error step"):
        error_propagation(e, case_times=np.array([0, -1, -1]), **NO_BOOT)
    with pytest.raises(ValueError, match="earlier error"):
        error_propagation(e, case_times=np.array([2, -1, -1]), **NO_BOOT)


def test_both_levels_share_resamples_and_json_keys():
    e, L = toy_simple()
    res = metrics_from_arrays(
        {"action": e, "subgoal": e},
        L,
        options=MetricsOptions(k=3, estimator="simple", n_resamples=40, warn=False),
    )
    a, s = res["action"], res["subgoal"]
    np.testing.assert_array_equal(a.replicates["epr"], s.replicates["epr"])
    d = res.to_dict()
    assert set(d) == {"action", "subgoal"}
    lvl = d["action"]
    for key in ("epr", "pac_ratio", "auc_epr", "auc_pac", "pac_slope", "epr_slope", "settings"):
        assert key in lvl
    assert set(lvl["epr"]) == {"1", "2", "3"}
    assert set(lvl["epr"]["1"]) >= {"value", "ci", "n"}
    assert set(lvl["auc_epr"]) == {"3", "5"}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(k=0), "lag"),
        (dict(k=[1, -2]), "positive"),
        (dict(estimator="fancy"), "estimator"),
        (dict(estimator="matched", match_on=("subgoal",)), "no 'subgoal' context"),
        (dict(estimator="simple", match_on=("subgoal",)), "estimator='matched' only"),
        (dict(match_on=("colour",)), "unknown matching key"),
        (dict(ipcw_strata=("subgoal",)), "no 'subgoal' context"),
        (dict(pac_range=(3, 2)), "pac_range"),
        (dict(pac_eps=-1.0), "pac_eps"),
        (dict(metric="manhattan"), "metric"),
    ],
)
def test_bad_options(kwargs, match):
    e, L = toy_simple()
    with pytest.raises(ValueError, match=match):
        error_propagation(e, L, **kwargs, **NO_BOOT)


def test_simple_with_match_on_rejected():
    e, L, sub = toy_matched()
    with pytest.raises(ValueError, match="estimator='matched' only"):
        error_propagation(e, L, estimator="simple", subgoal=sub, match_on=("subgoal",), **NO_BOOT)
