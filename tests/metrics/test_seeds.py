"""Aggregation over seeds: interval coverage, range, pairing, pooled EPR / PAC."""

import math

import numpy as np
import pytest

from recapa_jax.metrics import (
    MetricsOptions,
    bootstrap_weights,
    metrics_from_arrays,
    metrics_over_seeds,
    paired_difference,
    rate_over_seeds,
    simulate_markov_errors,
)
from recapa_jax.metrics.reporting.over_seeds import _binary_replicates

SEEDS, TASKS = 3, 64


def simulate_cis(rate, n_exp, n_resamples=400, seed=0, resample_seeds=True):
    """``n_exp`` experiments of 3 seeds x 64 Bernoulli(rate) tasks, in one vectorised call."""
    rng = np.random.default_rng(seed)
    S = rng.binomial(TASKS, rate, size=(n_exp, SEEDS))
    n = np.full(SEEDS, TASKS)
    rep, _ = _binary_replicates(S, n, n_resamples, rng, resample_seeds)
    lo, hi = np.quantile(rep, [0.025, 0.975], axis=1)
    return lo, hi, S.sum(1) / (SEEDS * TASKS)


def test_two_level_coverage_is_nominal():
    # 2,000 experiments: a correct 95% interval covers 1,900 +- 10 (binomial sd); we
    # accept 93-97%. The naive two-level bootstrap (no seed-level adjustment) covers
    # about 97.7% here (the task noise counted twice) and fails the upper bound.
    lo, hi, _ = simulate_cis(0.3, 2000)
    cover = np.mean((lo <= 0.3) & (0.3 <= hi))
    assert 0.93 <= cover <= 0.97, cover


def test_intervals_stay_in_the_unit_range_at_an_edge_rate():
    lo, hi, mean = simulate_cis(0.02, 500, seed=1)
    assert np.all(lo >= 0) and np.all(hi <= 1) and np.all(lo <= mean) and np.all(mean <= hi)
    rng = np.random.default_rng(2)
    for _ in range(20):
        per_seed = [rng.random(TASKS) < 0.02 for _ in range(SEEDS)]
        for method in ("two_level_bootstrap", "task_bootstrap", "wilson_pooled"):
            r = rate_over_seeds(per_seed, method=method, n_resamples=300)
            assert 0.0 <= r.ci[0] <= r.value <= r.ci[1] <= 1.0, (method, r)
    r = rate_over_seeds([np.ones(10), np.ones(12)], method="wilson_pooled")
    assert r.value == 1.0 and r.ci[1] == 1.0 and r.ci[0] < 1.0


def test_rate_over_seeds_matches_the_batched_path_and_reports_itself():
    rng = np.random.default_rng(3)
    per_seed = [rng.random(TASKS) < p for p in (0.3, 0.35, 0.4)]
    r = rate_over_seeds(per_seed, n_resamples=500, seed=9)
    S = np.array([[x.sum() for x in per_seed]])
    rep, _ = _binary_replicates(S, np.full(3, TASKS), 500, np.random.default_rng(9), True)
    assert r.ci == pytest.approx(tuple(np.quantile(rep[0], [0.025, 0.975])))
    assert r.value == pytest.approx(np.concatenate(per_seed).mean())
    assert (r.n_seeds, r.n_tasks, r.method) == (3, 192, "two_level_bootstrap")
    d = r.to_dict()
    assert d["method"] == "two_level_bootstrap" and "two-level" in d["method_description"]
    assert "3 seeds, 192 tasks" in str(r)
    # Wilson by hand: k = 70 of n = 192
    k, n, z = 70, 192, 1.959963984540054
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    w = rate_over_seeds([np.r_[np.ones(70), np.zeros(122)]], method="wilson_pooled")
    assert w.ci == pytest.approx((c - h, c + h)) and w.n_resamples == 0


def test_a_seed_effect_widens_the_two_level_interval():
    rng = np.random.default_rng(4)
    per_seed = [rng.random(TASKS) < p for p in (0.15, 0.5, 0.85)]
    two = rate_over_seeds(per_seed, n_resamples=1000)
    task = rate_over_seeds(per_seed, n_resamples=1000, method="task_bootstrap")
    assert two.between_seed_sd > 0.2
    assert (two.ci[1] - two.ci[0]) > 2 * (task.ci[1] - task.ci[0])
    # without a seed effect the adjustment is (nearly) off: widths agree within 25%
    flat = [rng.random(TASKS) < 0.4 for _ in range(3)]
    two = rate_over_seeds(flat, n_resamples=2000)
    task = rate_over_seeds(flat, n_resamples=2000, method="task_bootstrap")
    assert (two.ci[1] - two.ci[0]) < 1.25 * (task.ci[1] - task.ci[0])


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match=r"per_seed\[1\]\[2\] = 2.0; task outcomes must be 0 or 1"):
        rate_over_seeds([np.ones(3), np.array([0, 1, 2])])
    with pytest.raises(ValueError, match="no seed given"):
        rate_over_seeds([])
    with pytest.raises(ValueError, match=r"per_seed\[0\] has shape \(0,\)"):
        rate_over_seeds([np.zeros(0)])
    with pytest.raises(ValueError, match="method must be one of"):
        rate_over_seeds([np.ones(3)], method="student_t")


def test_paired_difference_on_constructed_data():
    rng = np.random.default_rng(5)
    a = [(rng.random(TASKS) < 0.4).astype(int) for _ in range(SEEDS)]
    b = []
    for x in a:  # b = a with 12 failures of each seed turned into successes
        y = x.copy()
        y[np.flatnonzero(x == 0)[:12]] = 1
        b.append(y)
    r = paired_difference(a, b, n_resamples=1000)
    assert r.value == pytest.approx(36 / 192)
    assert r.ci[0] <= 36 / 192 <= r.ci[1] and r.ci[0] > 0
    assert r.p_above_zero == 1.0
    assert r.method == "two_level_bootstrap" and r.seed_values == pytest.approx((12 / 64,) * 3)
    # pairing: the same tasks, so the difference is tighter than one of independent rates
    wa, wb = (np.diff(rate_over_seeds(x, n_resamples=1000).ci)[0] for x in (a, b))
    assert (r.ci[1] - r.ci[0]) < 0.75 * math.hypot(wa, wb)
    # no difference at all: the interval is [0, 0] and no replicate is above 0
    z = paired_difference(a, a, n_resamples=200)
    assert z.value == 0 and z.ci == (0.0, 0.0) and z.p_above_zero == 0.0
    back = paired_difference(b, a, n_resamples=200)
    assert back.value == pytest.approx(-36 / 192) and back.p_above_zero == 0.0


def test_paired_difference_coverage_with_a_known_effect():
    # b succeeds with probability 0.5 where a failed... a task-level effect of known size:
    # P(a) = 0.4, P(b | a) = 1, P(b | not a) = 0.25 -> E[b - a] = 0.6 * 0.25 = 0.15
    rng = np.random.default_rng(6)
    hits = 0
    n_exp = 200
    for i in range(n_exp):
        a = [rng.random(TASKS) < 0.4 for _ in range(SEEDS)]
        b = [x | (rng.random(TASKS) < 0.25) for x in a]
        r = paired_difference(a, b, n_resamples=300, seed=i)
        hits += r.ci[0] <= 0.15 <= r.ci[1]
    assert hits / n_exp >= 0.9, hits


def test_paired_difference_needs_aligned_seeds():
    with pytest.raises(ValueError, match="seed 1: a has 5 tasks and b has 4"):
        paired_difference([np.ones(3), np.ones(5)], [np.ones(3), np.ones(4)])
    with pytest.raises(ValueError, match="2 seeds in a, 1 in b"):
        paired_difference([np.ones(3), np.ones(3)], [np.ones(3)])


def test_stratified_weights_keep_each_stratum_size():
    strata = np.repeat([0, 1, 2], [5, 7, 9])
    W = np.concatenate(list(bootstrap_weights(21, 50, seed=1, strata=strata)))
    for s, size in enumerate((5, 7, 9)):
        np.testing.assert_array_equal(W[:, strata == s].sum(1), size)
    # without strata the weights are those of before (published numbers do not move)
    W0 = np.concatenate(list(bootstrap_weights(21, 50, seed=1)))
    assert not np.array_equal(W, W0) and np.all(W0.sum(1) == 21)


def _run(seed, N=250, T=30):
    e, L = simulate_markov_errors(N, T, 0.6, 0.1, seed=seed)
    es, _ = simulate_markov_errors(N, T, 0.5, 0.05, seed=seed + 50)
    rng = np.random.default_rng(seed)
    L = rng.integers(10, T + 1, N)
    return {
        "errors": {"action": e, "subgoal": es},
        "lengths": L,
        "category": rng.integers(0, 3, N),
        "subgoal": np.minimum(np.arange(T)[None, :] // 10, 2).repeat(N, 0),
    }


def test_metrics_over_seeds_pools_episodes():
    runs = [_run(s, T=30 - 4 * s) for s in range(3)]  # different padded lengths
    opts = MetricsOptions(k=4, n_resamples=100, warn=False)
    pooled = metrics_over_seeds(runs, options=opts, label="full")
    T = 30
    cat = lambda key: np.concatenate([r[key] for r in runs])  # noqa: E731
    pad = lambda a: np.pad(a, ((0, 0), (0, T - a.shape[1])))  # noqa: E731
    ref = metrics_from_arrays(
        {
            lvl: np.concatenate([pad(r["errors"][lvl]) for r in runs])
            for lvl in ("action", "subgoal")
        },
        cat("lengths"),
        category=cat("category"),
        subgoal=np.concatenate([pad(r["subgoal"]) for r in runs]),
        strata=np.repeat(np.arange(3), 250),
        options=opts,
        label="full",
    )
    a = pooled["action"]
    assert a.to_dict()["epr"] == ref["action"].to_dict()["epr"]
    assert a.n_episodes == 750 and a.settings["seeds"] == 3
    assert a.settings["episodes_per_seed"] == [250, 250, 250]
    assert a.settings["bootstrap"] == "episodes within seeds"
    flat = metrics_over_seeds(runs, options=opts, stratify=False)
    assert flat["action"].epr[1].value == a.epr[1].value  # same point estimate
    assert flat["action"].epr[1].ci != a.epr[1].ci  # another resampling scheme
    with pytest.raises(ValueError, match="runs\\[1\\] gives context"):
        metrics_over_seeds([runs[0], {"errors": runs[1]["errors"], "lengths": runs[1]["lengths"]}])
