"""The current subgoal's look-up in the scene: attention of the pooled subgoal text over
the observation's entity rows (the household env's ``object_view``: one row per object
type). The first step of a task must bind the prompt's object word to where that object
is; an MLP over the whole observation learns that binding per (object, place)
combination and does not generalise to held-out tasks, while a look-up keyed by the
row's identity is one mechanism shared by every step that needs the subgoal's object."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig


class GoalReadout(nn.Module):
    """obs [..., O] (its last ``rows x width`` entries are the entity rows,
    ``ModelConfig.entity_view``), goal [..., d] (the current subgoal's pooled text)
    -> [..., d]: the rows read by the goal (keys: each row's features plus a learned
    embedding of its index, the entity's identity)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, obs, goal):
        cfg = self.config
        if not cfg.entity_view:
            raise ValueError(
                "ModelConfig.goal_readout needs entity rows at the end of the observation "
                "(entity_view, which the suite derives; household: env.object_view=true)"
            )
        rows, width = cfg.entity_view
        ent = obs[..., -rows * width :].reshape(*obs.shape[:-1], rows, width)
        x = nn.Dense(cfg.d_model, name="row")(ent.astype(jnp.float32))
        x = x + self.param("identity", nn.initializers.normal(0.02), (rows, cfg.d_model))
        attend = nn.MultiHeadDotProductAttention(cfg.num_heads, name="attend")
        read = attend(goal[..., None, :].astype(jnp.float32), x)[..., 0, :]
        return nn.Dense(cfg.d_model, name="out")(read)
