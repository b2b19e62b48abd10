"""The action generator: an MLP head on the latest-step action-level representation."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.transformer import MLP


class ActionHead(nn.Module):
    """h [..., d] (hidden state at the current observation token), optional task
    feature [..., 2d] (unit-norm prompt and current-subgoal embeddings) -> logits [..., A]."""

    config: ModelConfig

    @nn.compact
    def __call__(self, h, task=None):
        cfg = self.config
        h = nn.LayerNorm(name="norm")(h.astype(jnp.float32))
        if task is not None:
            h = jnp.concatenate([h, task.astype(jnp.float32)], axis=-1)
        return MLP(cfg.head_hidden, cfg.num_actions, 2, name="mlp")(h)
