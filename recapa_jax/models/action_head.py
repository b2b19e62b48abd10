"""The action generator: an MLP head on the latest-step action-level representation."""

from __future__ import annotations

import flax.linen as nn
import jax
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


class ForwardHead(nn.Module):
    """Beyond the paper: what a candidate action leads to. h [..., d] (the action head's
    policy feature), task [..., 2d] | None, candidates [..., K] int32 and their policy
    logits [..., K] -> logits [..., K, H] of "a subgoal is complete within h + 1 steps of
    taking the candidate (the expert acting after it)", h < H = ``forward_horizon``. It
    reads the policy's features and its logits without training them (fitted on
    executed counterfactuals after stage 2): it learns what the outcomes add to them."""

    config: ModelConfig

    @nn.compact
    def __call__(self, h, task, candidates, cand_logits):
        cfg = self.config
        h = nn.LayerNorm(name="norm")(jax.lax.stop_gradient(h.astype(jnp.float32)))
        if task is not None:
            h = jnp.concatenate([h, jax.lax.stop_gradient(task.astype(jnp.float32))], -1)
        a = nn.Embed(cfg.num_actions + 1, cfg.d_model, name="action")(candidates)  # [..., K, d]
        z = jax.lax.stop_gradient(cand_logits.astype(jnp.float32))
        a = jnp.concatenate([a, (z - z[..., :1])[..., None], jax.nn.log_softmax(z)[..., None]], -1)
        x = jnp.concatenate(
            [jnp.broadcast_to(h[..., None, :], (*a.shape[:-1], h.shape[-1])), a], -1
        )
        return MLP(cfg.head_hidden, cfg.forward_horizon, 2, name="mlp")(x)
