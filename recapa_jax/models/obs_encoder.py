"""Per-step embeddings: an observation encoder (``ModelConfig.obs_encoder``: an MLP over
the MJX state observation, standing in for the paper's visual embeddings, or the BabyAI
grid encoder of :mod:`recapa_jax.models.grid_encoder`) and an action embedding.

The action vocabulary has ``num_actions + 1`` entries: id ``num_actions``
(``ModelConfig.unknown_action``) means "no action" (before the episode start, or the
action not chosen yet).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.grid_encoder import GridObsEncoder
from recapa_jax.models.transformer import MLP


class ObsEncoder(nn.Module):
    """obs [..., O] float -> [..., d]."""

    config: ModelConfig

    @nn.compact
    def __call__(self, obs):
        cfg = self.config
        if obs.shape[-1] != cfg.obs_dim:
            raise ValueError(
                f"observation size {obs.shape[-1]} != ModelConfig.obs_dim={cfg.obs_dim}"
            )
        # No input normalisation: observations are expected at unit scale (the environment
        # side normalises them); a per-sample LayerNorm would erase common offsets.
        return MLP(cfg.d_model * cfg.mlp_ratio, cfg.d_model, 2, jnp.dtype(cfg.dtype), name="mlp")(
            obs.astype(jnp.dtype(cfg.dtype))
        )


class StepEmbedding(nn.Module):
    """Observation and action embeddings of each step.

    obs [..., L, O], actions [..., L] int32 -> (obs_emb [..., L, d], act_emb [..., L, d]).
    """

    config: ModelConfig

    def setup(self):
        cfg = self.config
        if cfg.obs_encoder == "babyai_grid":
            self.obs_encoder = GridObsEncoder(cfg)
        else:
            self.obs_encoder = ObsEncoder(cfg)
        self.action_embed = nn.Embed(cfg.num_actions + 1, cfg.d_model)

    def __call__(self, obs, actions):
        return self.embed_obs(obs), self.embed_actions(actions)

    def embed_obs(self, obs):
        """obs [..., O] -> [..., d]: the part of a step's encoding worth computing once."""
        return self.obs_encoder(obs)

    def embed_actions(self, actions):
        """actions [...] int32 -> [..., d]."""
        return self.action_embed(actions).astype(jnp.dtype(self.config.dtype))
