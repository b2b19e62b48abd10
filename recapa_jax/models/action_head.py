"""The action generator: an MLP head on the latest-step action-level representation."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.transformer import MLP


class ActionHead(nn.Module):
    """h [..., d] (hidden state at the current observation token) -> logits [..., A]."""

    config: ModelConfig

    @nn.compact
    def __call__(self, h):
        cfg = self.config
        h = nn.LayerNorm(name="norm")(h.astype(jnp.float32))
        return MLP(cfg.head_hidden, cfg.num_actions, 2, name="mlp")(h)
