"""Each correction tier on constructed logits and similarities."""

import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.inference import correction as corr


def test_action_tier_accepts_first_passing_candidate_in_logit_order():
    logits = jnp.array([3.0, 2.0, 1.0, 0.0])
    sims = jnp.array([0.2, 0.7, 0.9, 0.1])
    idx, ok, retries, final = corr.action_tier(logits, sims, 0.6, 0.1, 3)
    assert int(idx) == 1 and bool(ok) and int(retries) == 0  # not the most similar (2)
    np.testing.assert_array_equal(np.asarray(final), [False, True, True, False])


def test_action_tier_relaxes_threshold_step_by_step():
    sims = jnp.array([0.1, 0.35, 0.42, 0.0])
    # levels 0.6, 0.5, 0.4: the first pass appears at retry 2 (0.42 > 0.4)
    idx, ok, retries, _ = corr.action_tier(jnp.zeros(4), sims, 0.6, 0.1, 3)
    assert bool(ok) and int(retries) == 2 and int(idx) == 2
    # one more relaxation would accept 0.35 too, but the first level that passes wins
    idx, ok, retries, final = corr.action_tier(jnp.zeros(4), sims, 0.6, 0.1, 5)
    assert int(retries) == 2 and int(idx) == 2 and int(final.sum()) == 1


def test_action_tier_falls_back_to_top_logit_after_last_retry():
    sims = jnp.array([0.1, 0.2, 0.05])
    idx, ok, retries, final = corr.action_tier(jnp.array([5.0, 1.0, 0.0]), sims, 0.9, 0.1, 2)
    assert not bool(ok) and int(idx) == 0 and int(retries) == 2 and not bool(final.any())


@pytest.mark.parametrize(
    "sims, planner, expect",
    [
        ([0.30, 0.50, 0.0], False, (1, True, False)),  # below threshold, next exceeds by > margin
        ([0.30, 0.35, 0.0], False, (0, False, False)),  # margin not met
        ([0.60, 0.90, 0.0], False, (0, False, False)),  # current still aligned
        ([0.60, 0.10, 0.0], True, (1, True, True)),  # planner's completion criterion
    ],
)
def test_subgoal_switch_threshold_and_margin(sims, planner, expect):
    cur, switched, by_planner = corr.subgoal_switch(
        jnp.int32(0), jnp.int32(3), jnp.array(sims), jnp.bool_(planner), 0.4, 0.1
    )
    assert (int(cur), bool(switched), bool(by_planner)) == expect


def test_subgoal_switch_never_passes_the_last_subgoal():
    cur, switched, _ = corr.subgoal_switch(
        jnp.int32(1), jnp.int32(2), jnp.array([0.0, 0.0, 0.9]), jnp.bool_(True), 0.4, 0.1
    )
    assert int(cur) == 1 and not bool(switched)


def test_trajectory_tier_is_an_argmax_over_eligible_candidates():
    scores = jnp.array([-0.5, -0.2, -0.1, -0.3])
    eligible = jnp.array([True, True, False, True])
    idx, fb = corr.trajectory_tier(scores, eligible, jnp.zeros(4), jnp.zeros(4), -1.0)
    assert int(idx) == 1 and not bool(fb)  # best eligible, not the first above threshold
    idx, _ = corr.trajectory_tier(scores, jnp.zeros(4, bool), jnp.zeros(4), jnp.zeros(4), -1.0)
    assert int(idx) == 2  # nothing eligible -> all candidates


def test_trajectory_tier_falls_back_to_combined_logit_and_similarity():
    scores = jnp.array([-3.0, -2.5, -2.8])
    logits = jnp.array([2.0, 0.0, 1.0])
    sims = jnp.array([0.0, 0.1, 0.9])
    idx, fb = corr.trajectory_tier(scores, jnp.ones(3, bool), logits, sims, -1.0)
    # z-scored logits: [1.22, -1.22, 0]; + sims -> [1.22, -1.12, 0.9] -> candidate 0
    assert bool(fb) and int(idx) == 0


def test_config_validation_and_off():
    with pytest.raises(ValueError, match="top_k"):
        corr.CorrectionConfig(top_k=0)
    off = corr.CorrectionConfig().off()
    assert not off.any_tier
