"""The vectorised bootstrap: a weighted sum equals recomputing on a resampled dataset."""

import numpy as np
import pytest

from recapa_jax.metrics import (
    MetricsOptions,
    bootstrap_weights,
    error_propagation,
    percentile_ci,
)
from recapa_jax.metrics.estimators.bootstrap import block_size, paired_difference_ci
from recapa_jax.metrics.estimators.epr import estimate_rates, prepare_level
from recapa_jax.metrics.estimators.indicators import _first_error_times, encode_context


def test_weights_are_resample_counts_and_seeded():
    blocks = list(bootstrap_weights(50, 300, seed=3))
    W = np.concatenate(blocks)
    assert W.shape == (300, 50)
    np.testing.assert_array_equal(W.sum(axis=1), 50)
    assert np.all(W == np.round(W)) and W.min() >= 0
    W2 = np.concatenate(list(bootstrap_weights(50, 300, seed=3)))
    np.testing.assert_array_equal(W, W2)
    W3 = np.concatenate(list(bootstrap_weights(50, 300, seed=4)))
    assert not np.array_equal(W, W3)
    # each episode is drawn once per resample on average
    assert W.mean() == pytest.approx(1.0)
    assert block_size(10**6) >= 1


def test_percentile_ci():
    rep = np.arange(1001, dtype=float)[:, None]
    lo, hi, frac = percentile_ci(rep, 0.95)
    assert lo[0] == pytest.approx(25.0) and hi[0] == pytest.approx(975.0)
    assert frac[0] == 1.0
    rep2 = rep.copy()
    rep2[:600] = np.nan  # mostly undefined -> no interval
    lo, hi, frac = percentile_ci(rep2, 0.95)
    assert np.isnan(lo[0]) and frac[0] == pytest.approx(401 / 1001)
    with pytest.raises(ValueError):
        percentile_ci(rep, 1.5)


def _random_data(seed=0, E=40, T=12):
    rng = np.random.default_rng(seed)
    L = rng.integers(3, T + 1, E)
    e = (rng.random((E, T)) < 0.25) & (np.arange(T)[None, :] < L[:, None])
    sub = rng.integers(0, 3, (E, T))
    cat = rng.integers(0, 2, E)
    return e, L, sub, cat


@pytest.mark.parametrize(
    "estimator, ipcw", [("simple", False), ("simple", True), ("matched", False), ("matched", True)]
)
def test_weighted_sums_equal_explicit_resample(estimator, ipcw):
    e, L, sub, cat = _random_data()
    E, T = e.shape
    K = 4

    def prep(e_, L_, sub_, cat_):
        ctx = {
            "subgoal": encode_context(sub_, L_, T, name="subgoal"),
            "category": encode_context(cat_, L_, T, name="category"),
        }
        t0 = _first_error_times(e_)
        return prepare_level(
            e_,
            L_,
            t0,
            K,
            estimator=estimator,
            contexts=ctx,
            latent=None,
            match_on=("subgoal", "category"),
            ipcw_strata=("category",) if ipcw else None,
            options=MetricsOptions(ipcw_t0_bins=1, max_latent_pairs=10**6),
        )

    p = prep(e, L, sub, cat)
    W = next(bootstrap_weights(E, 5, seed=9, dtype=np.float64))
    got = estimate_rates(p, W)
    for b in range(W.shape[0]):
        idx = np.repeat(np.arange(E), W[b].astype(int))
        ref = estimate_rates(prep(e[idx], L[idx], sub[idx], cat[idx]), np.ones((1, idx.size)))
        for key in ("q", "p_ctrl", "epr", "n_case"):
            np.testing.assert_allclose(
                got[key][b], ref[key][0], rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=key
            )


def test_same_seed_same_cis_other_seed_differs():
    e, L, sub, cat = _random_data(1, E=200, T=20)
    a = error_propagation(e, L, k=3, estimator="simple", n_resamples=100, seed=5, warn=False)
    b = error_propagation(e, L, k=3, estimator="simple", n_resamples=100, seed=5, warn=False)
    c = error_propagation(e, L, k=3, estimator="simple", n_resamples=100, seed=6, warn=False)
    assert a.to_dict() == b.to_dict()
    assert a.epr[1].ci != c.epr[1].ci
    assert a.epr[1].value == c.epr[1].value
    assert a.replicates["epr"].shape == (100, 3)
    assert a.replicates["auc_epr"].shape == (100, 2)


def test_zero_resamples_gives_no_ci():
    e, L, _, _ = _random_data(2)
    r = error_propagation(e, L, k=2, estimator="simple", n_resamples=0, warn=False)
    assert np.isfinite(r.epr[1].value)
    assert np.isnan(r.epr[1].ci[0])
    assert r.to_dict()["epr"]["1"]["ci"] == [None, None]


def test_paired_difference_ci_resamples_tasks_with_both_outcomes():
    rng = np.random.default_rng(3)
    a, b = rng.random(50) < 0.4, rng.random(50) < 0.6
    got = paired_difference_ci(a, b, 200, seed=7)
    d = b.astype(float) - a
    idx = [
        np.repeat(np.arange(50), w.astype(int))
        for blk in bootstrap_weights(50, 200, 7)
        for w in blk
    ]
    boots = np.array([d[i].mean() for i in idx])
    assert got["value"] == d.mean() and got["n"] == 50
    np.testing.assert_allclose(got["ci"], np.percentile(boots, [2.5, 97.5]), rtol=1e-12)
    assert got["p_above_zero"] == (boots > 0).mean()
    assert paired_difference_ci(a[:1], b[:1], 200)["ci"] == [None, None]
