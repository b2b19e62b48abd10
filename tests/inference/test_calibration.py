"""Calibration of the correction's numbers: the simulated rule is the jitted one per step
and setting, and the fitted settings respect the target on constructed scores (a useful
tier is used within its budget; a useless one is switched off; the trajectory tier is
fitted after the action tier, as it acts). That the simulated rule is the rollout's:
``test_tier_composition.py``."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import calibration as cal
from recapa_jax.inference import correction as corr

RNG = np.random.default_rng(0)


def test_action_choice_is_the_jitted_action_tier():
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


@pytest.mark.parametrize("fallback", ["action_tier", "combined"])
def test_the_simulation_is_the_jitted_rule_at_every_step(fallback):
    m, k = 200, 5
    # few distinct values: ties within a step and at the thresholds, margins and gates
    s = {
        "sim": RNG.choice([-0.5, 0.0, 0.25, 0.5, 1.0], (m, k)),
        "traj": RNG.choice([-1.0, -0.5, -0.25, 0.0], (m, k)),
        "logits": -np.sort(RNG.choice([0.0, 1.0, 2.0], (m, k)), -1),
        "p_top1": RNG.choice([0.25, 0.5, 1.0], m),
    }
    cc = corr.CorrectionConfig(top_k=k, retries=2, trajectory_fallback=fallback)
    grid = {  # G = 6 settings: tiers off, gates 0 / 1 / inf / at p_top1, margins
        "use_action_tier": np.array([True, False, True, True, True, False]),
        "use_trajectory_tier": np.array([True, True, False, True, True, True]),
        "action_threshold": np.array([0.6, 0.6, 0.25, 0.25, math.inf, 0.5]),
        "action_gate": np.array([math.inf, math.inf, 0.0, 1.0, 0.5, 0.5]),
        "action_margin": np.array([-math.inf, 0.0, 0.25, 0.0, -math.inf, 0.0]),
        "trajectory_gate": np.array([math.inf, 0.0, 1.0, 1.0, 0.5, math.inf]),
        "trajectory_margin": np.array([-math.inf, 0.0, 0.25, 0.0, 0.5, -math.inf]),
    }
    got = cal.simulate(s, cc, **grid)
    step = jax.jit(corr.correct, static_argnums=5)  # one environment's step, as in a rollout
    for g in range(6):
        kn = cc.knobs().replace(**{f: jnp.asarray(v[g]) for f, v in grid.items()})
        for i in range(m):
            x = [np.float32(s[f][i]) for f in ("sim", "traj", "logits", "p_top1")]
            idx = step(*x, kn, cc, kn.use_action_tier, kn.use_trajectory_tier)[0]
            assert got[g, i] == int(idx), (g, i)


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
    alone = corr.CorrectionConfig(use_action_tier=False)
    fitted, rep = cal.fit_trajectory_tier(s, alone, target=0.01)
    assert fitted["trajectory_gate"] == cal.NEVER and rep["overrides"] == 0
    assert fitted["trajectory_fallback"] == "action_tier"  # no override by the fallback
    fitted, rep = cal.fit_trajectory_tier(_scores(useful=True), alone, target=0.01)
    assert rep["fixes"] > 100 and rep["breaks"] <= 0.01 * rep["correct_top1"]


def test_the_trajectory_tier_is_fitted_after_the_action_tier():
    """Both scores point at the expert's action: alone the trajectory tier fixes the
    top-1's errors, after a fitted action tier it has none left to fix (its fixes and
    breaks are counted against the action tier's choice, on every candidate)."""
    s = _scores(useful=True)
    cc = corr.CorrectionConfig()
    fitted, rep = cal.fit_action_tier(s, cc, target=0.01)
    assert rep["fixes"] > 100
    after = dataclasses.replace(cc, **fitted)
    _, alone = cal.fit_trajectory_tier(s, dataclasses.replace(after, use_action_tier=False), 0.01)
    f, joint = cal.fit_trajectory_tier(s, after, target=0.01)
    assert alone["fixes"] > 100 and joint["fixes"] < 0.2 * rep["fixes"]
    # the report is the ledger of the composed rule against the action tier's choice
    both = dataclasses.replace(after, **f)
    ref = cal.simulate(s, dataclasses.replace(both, use_trajectory_tier=False))[0]
    led = cal.ledger(cal.simulate(s, both), s["cands"], s["expert"], ref)
    assert all(int(led[x][0]) == joint[x] for x in ("overrides", "fixes", "breaks"))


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


def test_the_rollout_check_keeps_override_tiers_only_when_they_fix_more_than_they_break():
    # three breaks for every fix, as the household default preset's action tier made on
    # its own clean evaluation rollouts (seed 0: 57 fixes, 176 breaks)
    keep, rep = cal.fit_overrides_on_rollouts(
        {"overrides": 70, "fixes": 7, "breaks": 22}, steps=2400, target=0.01
    )
    assert not keep and (rep["fixes"], rep["breaks"], rep["budget"]) == (7, 22, 24.0)
    keep, rep = cal.fit_overrides_on_rollouts(
        {"overrides": 60, "fixes": 40, "breaks": 10}, steps=2400, target=0.01
    )
    assert keep and rep["kept"] and rep["overrides"] == 60
    # significant but over the budget (10 > 0.01 x 500)
    assert not cal.fit_overrides_on_rollouts({"fixes": 40, "breaks": 10}, 500, 0.01)[0]
    assert not cal.fit_overrides_on_rollouts({}, 100, 0.01)[0]  # never overrode


def test_step_scores_has_one_row_per_valid_step():
    from recapa_jax.data.synthetic import SyntheticConfig, make_synthetic_episodes
    from recapa_jax.data.synthetic import model_config_for as for_data
    from recapa_jax.models import ModelConfig, init_params

    sc = SyntheticConfig()
    cfg = for_data(sc, ModelConfig(d_model=16, num_heads=2, head_hidden=32, score_hidden=32))
    eps = make_synthetic_episodes(3, sc, seed=1)
    params = jax.jit(lambda: init_params(jax.random.PRNGKey(0), cfg))()
    s = cal.step_scores(params, cfg, eps, corr.CorrectionConfig(), chunk=16)
    m = int(np.asarray(eps.lengths).sum())
    assert m % 16  # the last chunk is padded
    assert {key: len(v) for key, v in s.items()} == dict.fromkeys(s, m)


def test_the_ledger_judges_by_the_oracles_verdict_when_given():
    """By the expert's action a candidate is right only if it is that action; by the
    oracle's verdict (``acceptable``) any accepted candidate is right."""
    cands = np.array([[1, 2], [3, 4], [5, 6]])
    expert = np.array([1, 4, 9])
    choice = np.array([[1, 1, 1]])  # override every step with candidate 1
    by_expert = cal.ledger(choice, cands, expert)
    assert (by_expert["fixes"][0], by_expert["breaks"][0]) == (1, 1)
    ok = np.array([[True, True], [False, True], [False, False]])
    by_oracle = cal.ledger(choice, cands, expert, acceptable=ok)
    assert (by_oracle["fixes"][0], by_oracle["breaks"][0]) == (1, 0)
    assert by_oracle["correct_top1"] == 1 and by_oracle["overrides"][0] == 3


def test_the_action_tier_refitted_on_rollouts_overrides_where_the_oracle_says_so():
    """On the policy's own steps (logged candidates, scores, the oracle's verdicts) the fit
    finds the rule that overrides exactly the steps whose top-1 the oracle rejects and
    whose other candidate it accepts (scored high there)."""
    import types

    m = 200
    bad = np.arange(m) < 100  # top-1 wrong, candidate 1 right and scored high
    scores = np.where(bad[:, None], [0.1, 0.9], [0.9, 0.1])
    ok = np.where(bad[:, None], [False, True], [True, False])
    ex = {
        "candidates": np.tile([3, 5], (m, 1))[None],
        "candidate_scores": scores[None],
        "candidate_logits": np.tile([1.0, 0.5], (m, 1))[None],
        "candidates_ok": ok[None],
        "p_top1": np.full((1, m), 0.5),
    }
    logs = types.SimpleNamespace(extras=ex, valid=np.ones((1, m), bool))
    cc = corr.CorrectionConfig(retries=0)
    fitted, rep = cal.fit_action_on_rollouts(logs, cc, 0.01)
    assert (rep["fixes"], rep["breaks"], rep["overrides"]) == (100, 0, 100)
    choice = cal.simulate(
        {"sim": scores, "traj": np.zeros_like(scores), "p_top1": ex["p_top1"][0]},
        cc.tiers("action"),
        **{k: [v] for k, v in fitted.items()},
    )[0]
    np.testing.assert_array_equal(choice, bad.astype(int))
