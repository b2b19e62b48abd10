"""Cross-level Transformer predictors: z^a -> z_hat^s and z^s -> z_hat^t.

The predictor reads the level-l encoder's per-token hidden states (the segment
behind z^l), prepends a learned query token, runs a small bidirectional Transformer
and reads the predicted level-(l+1) representation off the query token.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.transformer import config_stack, key_mask


class CrossLevelPredictor(nn.Module):
    """hidden [..., N, d], mask [..., N] bool -> z_hat [..., d]."""

    config: ModelConfig

    @nn.compact
    def __call__(self, hidden, mask, deterministic: bool = True):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        x = nn.Dense(cfg.d_model, dtype=dtype, name="in_proj")(hidden.astype(dtype))
        query = self.param("query", nn.initializers.normal(0.02), (cfg.d_model,), jnp.float32)
        query = jnp.broadcast_to(query.astype(dtype), (*x.shape[:-2], 1, cfg.d_model))
        x = jnp.concatenate([query, x], axis=-2)
        full_mask = jnp.concatenate([jnp.ones((*mask.shape[:-1], 1), bool), mask], axis=-1)
        h = config_stack(cfg, cfg.predictor_layers, "stack")(x, key_mask(full_mask), deterministic)
        return nn.Dense(cfg.d_model, dtype=dtype, name="out_proj")(h[..., 0, :]).astype(jnp.float32)
