"""Calibration of the correction's numbers: the NumPy rules used for fitting agree with
the jitted tiers, and the fitted settings respect the target on constructed scores (a
useful tier is used within its budget; a useless one is switched off)."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax import calibration as cal
from recapa_jax.inference import correction as corr

RNG = np.random.default_rng(0)


def test_numpy_action_rule_matches_the_jitted_tier():
    m, k = 300, 5
    sim = RNG.normal(0.3, 0.3, (m, k)).astype(np.float32)
    p = RNG.uniform(0, 1, m).astype(np.float32)
    settings = np.array(
        [[0.5, 0.1, math.inf, -math.inf], [0.4, 0.05, 0.7, 0.1], [0.9, 0.0, 0.5, 0.0]]
    )
    got = cal.action_choice(
        sim, p, *(settings[:, i : i + 1] for i in range(2)), 3, settings[:, 2:3], settings[:, 3:4]
    )
    for g, (t, r, gate, mg) in enumerate(settings):
        want = jax.vmap(
            lambda s, q, t=t, r=r, gate=gate, mg=mg: corr.action_tier(s, t, r, 3, q, gate, mg)[0]
        )(jnp.asarray(sim), jnp.asarray(p))
        np.testing.assert_array_equal(got[g], np.asarray(want))


def test_numpy_trajectory_rule_matches_the_jitted_tier():
    m, k = 300, 5
    traj = RNG.normal(-0.5, 0.2, (m, k)).astype(np.float32)
    p = RNG.uniform(0, 1, m).astype(np.float32)
    ref = RNG.integers(0, k, m)
    for gate, mg in [(math.inf, -math.inf), (0.6, 0.05), (0.9, 0.2)]:
        got = cal.trajectory_choice(traj, p, ref, np.array([[gate]]), np.array([[mg]]))[0]

        def one(s, q, r, gate=gate, mg=mg):
            return corr.trajectory_tier(
                s,
                jnp.zeros(k),
                jnp.zeros(k),
                -jnp.inf,
                r,
                q,
                gate,
                mg,
                "action_tier",
            )[0]

        want = jax.vmap(one)(jnp.asarray(traj), jnp.asarray(p), jnp.asarray(ref))
        np.testing.assert_array_equal(got, np.asarray(want))


def test_belief_simulation_matches_the_jitted_switch():
    lengths = [7, 4, 9]
    s_max = 3
    episode = np.repeat(np.arange(3), lengths)
    num = np.repeat([3, 2, 3], lengths)
    sims = RNG.uniform(0, 1, (len(episode), s_max)).astype(np.float32)
    thr, mg, cf = np.array([0.6, 0.9]), np.array([0.1, 0.0]), np.array([1, 2])
    got = cal.simulate_beliefs(sims, episode, num, thr, mg, cf, reversible=True)
    for g in range(2):
        start = 0
        for e, n in enumerate(lengths):
            cur, count = jnp.int32(0), jnp.int32(0)
            for t in range(n):
                cur, count, _, _ = corr.subgoal_switch(
                    cur,
                    jnp.int32(0),
                    jnp.int32(num[start]),
                    jnp.asarray(sims[start + t]),
                    count,
                    thr[g],
                    mg[g],
                    int(cf[g]),
                    True,
                )
                assert got[g, start + t] == int(cur), (g, e, t)
            start += n


def _scores(m=2000, k=5, useful=True):
    """Constructed calibration scores: the top-1 is the expert's action in 90% of steps;
    if ``useful``, the policy is less confident when it is wrong and the similarity of the
    expert's candidate is highest; else both say nothing."""
    cands = np.tile(np.arange(k), (m, 1))
    wrong = RNG.uniform(size=m) < 0.1
    expert = np.where(wrong, RNG.integers(1, k, m), 0)
    p = RNG.uniform(0.5, 1.0, m)
    if useful:
        p = np.where(wrong, RNG.uniform(0.2, 0.6, m), p)
    sim = RNG.normal(0.5, 0.1, (m, k))
    if useful:
        sim[np.arange(m), expert] += 0.5
    return {"cands": cands, "expert": expert, "p_top1": p, "sim": sim, "traj": sim.copy() - 1.0}


def test_a_useful_action_tier_is_used_within_its_budget():
    s = _scores(useful=True)
    fitted, rep = cal.fit_action_tier(s, corr.CorrectionConfig(), target=0.01)
    assert rep["fixes"] > 100 and rep["breaks"] <= 0.01 * rep["correct_top1"]
    cc = corr.CorrectionConfig(**{k: v for k, v in fitted.items()})
    choice = cal.action_choice(
        s["sim"],
        s["p_top1"],
        [[cc.action_threshold]],
        [[cc.relax_step]],
        cc.retries,
        [[cc.action_gate]],
        [[cc.action_margin]],
    )
    led = cal.ledger(choice, s["cands"], s["expert"])
    assert int(led["fixes"][0]) == rep["fixes"] and int(led["breaks"][0]) == rep["breaks"]


def test_a_useless_tier_is_switched_off():
    s = _scores(useful=False)
    fitted, rep = cal.fit_action_tier(s, corr.CorrectionConfig(), target=0.01)
    assert fitted == {"action_gate": cal.NEVER} and rep["overrides"] == 0
    fitted, rep = cal.fit_trajectory_tier(s, target=0.01)
    assert fitted["trajectory_gate"] == cal.NEVER and rep["overrides"] == 0
    assert fitted["trajectory_fallback"] == "action_tier"  # no override by the fallback
    fitted, rep = cal.fit_trajectory_tier(_scores(useful=True), target=0.01)
    assert rep["fixes"] > 100 and rep["breaks"] <= 0.01 * rep["correct_top1"]


def test_subgoal_tier_fits_a_switch_that_is_rarely_early():
    # 40 episodes of 3 subgoals x 6 steps; the window aligns with the next subgoal from
    # its first step on (noisy), with the current one before
    eps, s_n, t_n = 40, 3, 6
    episode = np.repeat(np.arange(eps), s_n * t_n)
    true = np.tile(np.repeat(np.arange(s_n), t_n), eps)
    sims = RNG.normal(0.1, 0.05, (len(true), s_n))
    sims[np.arange(len(true)), true] += 0.7
    s = {
        "sub_sims": sims,
        "subgoal": true,
        "episode": episode,
        "num_subgoals": np.full(len(true), s_n),
    }
    fitted, rep = cal.fit_subgoal_tier(s, corr.CorrectionConfig(), target=0.01)
    assert rep["premature"] <= 0.01 and rep["lag"] < 0.25 * rep["lag_without_switching"]
    # a signal that says nothing: the tier never switches
    s["sub_sims"] = RNG.normal(0.3, 0.2, sims.shape)
    fitted, rep = cal.fit_subgoal_tier(s, corr.CorrectionConfig(), target=0.01)
    assert fitted["switch_threshold"] == -math.inf or rep["premature"] <= 0.01


def test_the_rollout_check_keeps_a_switch_only_when_it_catches_up():
    # exact markers: every similarity switch runs ahead of the true subgoal
    keep, rep = cal.fit_switch_on_rollouts(
        {"similarity_switches": 55, "caught_up": 0, "premature": 55}, steps=6000, target=0.01
    )
    assert not keep and rep["premature"] == 55 and rep["budget"] == 60.0
    # dropped markers: switches catch a lagging belief up far more often than not
    keep, rep = cal.fit_switch_on_rollouts(
        {"similarity_switches": 60, "caught_up": 50, "premature": 10}, steps=6000, target=0.01
    )
    assert keep and rep["kept"] and rep["caught_up"] == 50
    # the same counts but premature over the budget (10 > 0.01 x 500)
    keep, _ = cal.fit_switch_on_rollouts(
        {"similarity_switches": 60, "caught_up": 50, "premature": 10}, steps=500, target=0.01
    )
    assert not keep
    # a net gain within noise: 7 - 3 < 2 sqrt(10)
    keep, _ = cal.fit_switch_on_rollouts(
        {"similarity_switches": 10, "caught_up": 7, "premature": 3}, steps=6000, target=0.01
    )
    assert not keep
    # no switches at all (the tier never fired): nothing to keep
    keep, rep = cal.fit_switch_on_rollouts({}, steps=100, target=0.01)
    assert not keep and rep["switches"] == 0
