"""The current subgoal's look-up in the scene: attention of the pooled subgoal text over
the observation's entity rows (the household env's ``object_view``: one row per object
type; BabyAI's grid: one row per cell of the egocentric view, its object, colour and state
ids one-hot). The first step of a task must bind the prompt's object word to where that object
is; an MLP over the whole observation learns that binding per (object, place)
combination and does not generalise to held-out tasks, while a look-up keyed by the
row's identity is one mechanism shared by every step that needs the subgoal's object."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from recapa_jax.models import grid_encoder as grid
from recapa_jax.models.config import ModelConfig


class GoalReadout(nn.Module):
    """obs [..., O] (its last ``rows x width`` entries are the entity rows,
    ``ModelConfig.entity_view``; under ``obs_encoder="babyai_grid"`` the view's cells),
    goal [..., d] (the current subgoal's pooled text)
    -> [..., d]: the rows read by the goal (values: each row's features plus a learned
    embedding of its index, the entity's identity; keys: the same, or the identity alone
    under ``goal_readout_keys="identity"``)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, obs, goal):
        cfg = self.config
        ent = self.entity_rows(obs)
        x = nn.Dense(cfg.d_model, name="row")(ent.astype(jnp.float32))
        identity = self.param("identity", nn.initializers.normal(0.02), x.shape[-2:])
        x = x + identity
        keys = jnp.broadcast_to(identity, x.shape) if cfg.goal_readout_keys == "identity" else x
        attend = nn.MultiHeadDotProductAttention(cfg.num_heads, name="attend")
        read = attend(goal[..., None, :].astype(jnp.float32), keys, x)[..., 0, :]
        return nn.Dense(cfg.d_model, name="out")(read)

    def entity_rows(self, obs):
        """obs [..., O] -> the entity rows [..., rows, width]."""
        cfg = self.config
        lead = obs.shape[:-1]
        if cfg.obs_encoder == "babyai_grid":  # one row per cell: (object, colour, state) ids
            ids = jnp.round(obs[..., : cfg.obs_dim - 3]).astype(jnp.int32)
            ids = ids.reshape(*lead, -1, 3)
            sizes = (grid.NUM_OBJECT_IDS, grid.NUM_COLOR_IDS, grid.NUM_STATE_IDS)
            return jnp.concatenate(
                [jax.nn.one_hot(ids[..., i], k) for i, k in enumerate(sizes)], -1
            )
        if not cfg.entity_view:
            raise ValueError(
                "ModelConfig.goal_readout needs entity rows at the end of the observation "
                "(entity_view, which the suite derives; household: env.object_view=true)"
            )
        rows, width = cfg.entity_view
        return obs[..., -rows * width :].reshape(*lead, rows, width)
