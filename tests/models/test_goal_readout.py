"""The goal readout (``ModelConfig.goal_readout``): the current subgoal's look-up in the
observation's entity rows, added to the policy feature on every path (training, offline,
rollout)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.config import build_config
from recapa_jax.data.synthetic import (
    SyntheticConfig,
    make_synthetic_episodes,
    model_config_for,
    simple_hard_negatives,
)
from recapa_jax.data.windows import make_batch
from recapa_jax.models import ModelConfig, Recapa, init_params
from recapa_jax.models import recapa as rm
from recapa_jax.models.goal_readout import GoalReadout

TOL = dict(atol=1e-6, rtol=1e-5)


def test_readout_reads_the_rows_and_knows_which_row_is_which():
    cfg = ModelConfig(d_model=16, num_heads=2, obs_dim=20, entity_view=(3, 4), goal_readout=True)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(5, 20)), jnp.float32)
    goal = jnp.asarray(rng.normal(size=(5, 16)), jnp.float32)
    mod = GoalReadout(cfg)
    params = mod.init(jax.random.PRNGKey(1), obs, goal)
    read = lambda o: np.asarray(mod.apply(params, o, goal))
    base = read(obs)
    np.testing.assert_allclose(read(obs.at[:, :8].set(3.0)), base, **TOL)  # not a row
    assert np.abs(read(obs.at[:, -1].add(1.0)) - base).max() > 1e-3  # a row
    rows = obs[:, 8:].reshape(5, 3, 4)
    swapped = jnp.concatenate([obs[:, :8], rows[:, ::-1].reshape(5, 12)], -1)
    assert np.abs(read(swapped) - base).max() > 1e-3  # rows keep their identity


@pytest.mark.parametrize("keys", ["content", "identity"])
def test_identity_keys_weigh_the_rows_by_identity_alone(keys):
    """Under ``goal_readout_keys="identity"`` the attention weights do not depend on what
    the rows hold, so the read is affine in the rows; with content keys it is not."""
    cfg = ModelConfig(
        d_model=16,
        num_heads=2,
        obs_dim=12,
        entity_view=(3, 4),
        goal_readout=True,
        goal_readout_keys=keys,
    )
    rng = np.random.default_rng(2)
    a, b = (jnp.asarray(rng.normal(size=(5, 12)) * 3, jnp.float32) for _ in range(2))
    goal = jnp.asarray(rng.normal(size=(5, 16)), jnp.float32)
    mod = GoalReadout(cfg)
    params = mod.init(jax.random.PRNGKey(1), a, goal)
    read = lambda o: np.asarray(mod.apply(params, o, goal))
    gap = np.abs(read(0.3 * a + 0.7 * b) - (0.3 * read(a) + 0.7 * read(b))).max()
    assert gap < 1e-5 if keys == "identity" else gap > 1e-3


def test_babyai_readout_reads_the_cells_by_position():
    """Under the BabyAI grid encoder the rows are the view's 49 cells (object, colour and
    state ids), keyed by position; the agent's direction and carried object are not rows."""
    cfg = ModelConfig(
        d_model=16, num_heads=2, obs_dim=150, obs_encoder="babyai_grid", goal_readout=True
    )
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 3, size=(4, 49, 3))
    obs = jnp.asarray(np.concatenate([cells.reshape(4, 147), np.ones((4, 3))], -1), jnp.float32)
    goal = jnp.asarray(rng.normal(size=(4, 16)), jnp.float32)
    mod = GoalReadout(cfg)
    params = mod.init(jax.random.PRNGKey(1), obs, goal)
    read = lambda o: np.asarray(mod.apply(params, o, goal))
    base = read(obs)
    np.testing.assert_allclose(read(obs.at[:, -3:].set(2.0)), base, **TOL)  # not a cell
    np.testing.assert_allclose(read(obs + 0.2), base, **TOL)  # ids, read as integers
    assert np.abs(read(obs.at[:, 1].add(4.0)) - base).max() > 1e-3  # a cell's colour
    moved = jnp.concatenate(
        [jnp.roll(obs[:, :147].reshape(4, 49, 3), 1, 1).reshape(4, 147), obs[:, 147:]], -1
    )
    assert np.abs(read(moved) - base).max() > 1e-3  # where the cell is


def test_training_offline_and_rollout_logits_agree():
    """The stage-2 forward pass's logits equal the offline function's on the same
    windows (the rollout's carried path against the offline one is
    tests/models/test_encode_once.py's policy test, run with the readout too)."""
    sc = SyntheticConfig()
    base = ModelConfig(d_model=16, num_heads=2, head_hidden=32, score_hidden=32)
    cfg = model_config_for(sc, base, entity_view=(2, 4), goal_readout=True)
    episodes = make_synthetic_episodes(8, sc, seed=5)
    neg = simple_hard_negatives(sc.num_actions)
    batch = make_batch(jax.random.PRNGKey(2), episodes, cfg, 6, 3, neg)
    params = init_params(jax.random.PRNGKey(0), cfg)
    forward = lambda p, b: Recapa(cfg).apply(p, b, with_score=False, method=Recapa.train_forward)
    out = jax.jit(forward)(params, batch)
    rows = jnp.arange(batch.label.shape[0])
    goal = batch.subgoal_tokens[rows, batch.subgoal_index]
    ref = rm.action_logits(params, cfg, batch.action, batch.prompt_tokens, goal)
    np.testing.assert_allclose(out["logits"], ref, **TOL)
    plain = rm.action_logits(
        params, cfg.replace(goal_readout=False), batch.action, batch.prompt_tokens, goal
    )
    assert np.abs(np.asarray(plain) - np.asarray(ref)).max() > 1e-4  # the readout is read


def test_household_needs_the_object_view():
    with pytest.raises(ValueError, match="object_view"):
        build_config("tiny", ["model.goal_readout=true"])
    cfg = build_config("tiny", ["model.goal_readout=true", "env.object_view=true"])
    assert cfg.model.entity_view == (8, 9)


def test_the_readout_is_part_of_the_policy():
    """Its parameters are a module of their own, frozen wherever the policy is (stage 1,
    the "action" group, the on-policy fine-tuning of the scores)."""
    from recapa_jax.pipeline import ON_POLICY_FROZEN
    from recapa_jax.train.optim import resolve_frozen, stage_frozen

    cfg = ModelConfig(d_model=16, num_heads=2, obs_dim=20, entity_view=(3, 4), goal_readout=True)
    shapes = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    assert set(shapes["params"]) == set(cfg.module_names()) and "goal_readout" in shapes["params"]
    assert "goal_readout" in stage_frozen(1, (), shapes)
    assert "goal_readout" not in stage_frozen(2, (), shapes)
    assert "goal_readout" in resolve_frozen(["action"], shapes)
    assert "goal_readout" in resolve_frozen(ON_POLICY_FROZEN, shapes)
