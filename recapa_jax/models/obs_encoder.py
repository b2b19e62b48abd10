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
    def __call__(self, obs, cond=None):
        cfg = self.config
        if obs.shape[-1] != cfg.obs_dim:
            raise ValueError(
                f"observation size {obs.shape[-1]} != ModelConfig.obs_dim={cfg.obs_dim}"
            )
        dtype = jnp.dtype(cfg.dtype)
        # No input normalisation: observations are expected at unit scale (the environment
        # side normalises them); a per-sample LayerNorm would erase common offsets.
        if not cfg.obs_film:
            return MLP(cfg.d_model * cfg.mlp_ratio, cfg.d_model, 2, dtype, name="mlp")(
                obs.astype(dtype)
            )
        if cond is None:
            raise ValueError("ModelConfig.obs_film needs the prompt embedding (cond)")
        # FiLM on the hidden layer: which of the scene's slots matters depends on the
        # words of the prompt (the first step must bind the named object to its slot)
        hidden = cfg.d_model * cfg.mlp_ratio
        h = nn.Dense(hidden, dtype=dtype, name="film_in")(obs.astype(dtype))
        gamma, beta = jnp.split(nn.Dense(2 * hidden, dtype=dtype, name="film_cond")(cond), 2, -1)
        h = nn.gelu(h * (1.0 + gamma) + beta)
        return nn.Dense(cfg.d_model, dtype=dtype, name="film_out")(h)


def make_obs_encoder(cfg: ModelConfig) -> nn.Module:
    """The observation encoder ``ModelConfig.obs_encoder`` names: obs [..., O] -> [..., d]."""
    return (GridObsEncoder if cfg.obs_encoder == "babyai_grid" else ObsEncoder)(cfg)


class StepEmbedding(nn.Module):
    """Observation and action embeddings of each step (:meth:`embed_obs`,
    :meth:`embed_actions`)."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.obs_encoder = make_obs_encoder(cfg)
        self.action_embed = nn.Embed(cfg.num_actions + 1, cfg.d_model)

    def embed_obs(self, obs, cond=None):
        """obs [..., O], cond [..., d] | None (the pooled prompt embedding, which the FiLM
        grid encoder reads) -> [..., d]: the part of a step's encoding worth computing once."""
        return self.obs_encoder(obs, cond)

    def embed_actions(self, actions):
        """actions [...] int32 -> [..., d]."""
        return self.action_embed(actions).astype(jnp.dtype(self.config.dtype))
