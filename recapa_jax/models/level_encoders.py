"""Per-level Transformer encoders over right-aligned step windows.

A window is ``(obs [..., L, O], actions [..., L], valid [..., L])``; entry ``L-1`` is
the anchor step t, entry ``L-1-j`` the step j steps (times the stride) earlier;
``valid`` is False before the episode start. ``actions[..., k]`` is the action taken
at that step's observation.

- :class:`ActionLevelEncoder` interleaves ``[o_1, a_1, ..., o_t, a_t]`` (2L tokens) under
  a causal mask. The hidden state at ``o_t`` has seen every earlier step and the
  current observation, but not ``a_t``: it feeds the action head. The hidden state at
  ``a_t`` has seen the whole segment including ``a_t``: it gives z^a. So one pass
  gives both the policy input and the representation of the state-action segment,
  and a candidate action for step t only changes the last token.
- :class:`WindowEncoder` (subgoal and trajectory levels) encodes one token per step
  (observation and action embeddings concatenated) with bidirectional attention over
  the valid steps, and pools them into z^l (masked mean, or the anchor step's hidden
  state under ``window_pool="last"``). The trajectory level also projects every
  step to a trajectory token (the distribution mu of the Sinkhorn alignment).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.obs_encoder import StepEmbedding
from recapa_jax.models.transformer import (
    PositionEmbedding,
    TransformerStack,
    causal_key_mask,
    key_mask,
    masked_mean,
)


class LevelOutput(NamedTuple):
    hidden: jnp.ndarray  # [..., N, d] per-token hidden states (predictor input)
    mask: jnp.ndarray  # [..., N] bool
    z: jnp.ndarray  # [..., d] window representation z^l
    policy: jnp.ndarray | None = None  # [..., d] action level: hidden state at o_t
    tokens: jnp.ndarray | None = None  # [..., L, d] trajectory level: per-step tokens


def _check_window(obs, actions, valid, length, what):
    if obs.shape[-2] != length or actions.shape[-1] != length or valid.shape[-1] != length:
        raise ValueError(
            f"{what} window must have {length} steps; got obs {obs.shape}, "
            f"actions {actions.shape}, valid {valid.shape}"
        )


class ActionLevelEncoder(nn.Module):
    """Causal decoder over interleaved observation / action tokens.

    obs [..., W, O], actions [..., W] int32, valid [..., W] bool ->
    LevelOutput(hidden [..., 2W, d], mask [..., 2W], z [..., d], policy [..., d]).
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, obs, actions, valid, deterministic: bool = True) -> LevelOutput:
        cfg = self.config
        length = cfg.action_window_len
        _check_window(obs, actions, valid, length, "action-level")
        dtype = jnp.dtype(cfg.dtype)
        o, a = StepEmbedding(cfg, name="step")(obs, actions)
        type_emb = self.param("type", nn.initializers.normal(0.02), (2, cfg.d_model), jnp.float32)
        o = o + type_emb[0].astype(dtype)
        a = a + type_emb[1].astype(dtype)
        x = jnp.stack([o, a], axis=-2).reshape(*o.shape[:-2], 2 * length, cfg.d_model)
        mask = jnp.repeat(valid, 2, axis=-1)
        x = PositionEmbedding(2 * length, name="pos")(x)
        h = TransformerStack(
            cfg.action_layers,
            cfg.num_heads,
            cfg.mlp_ratio * cfg.d_model,
            cfg.dropout_rate,
            dtype,
            name="stack",
        )(x, causal_key_mask(mask), deterministic)
        z = nn.Dense(cfg.d_model, dtype=dtype, name="z_proj")(h[..., -1, :])
        return LevelOutput(h, mask, z.astype(jnp.float32), policy=h[..., -2, :])


class WindowEncoder(nn.Module):
    """Bidirectional encoder over per-step tokens, masked-mean (or last-step) pooled.

    obs [..., L, O], actions [..., L] int32, valid [..., L] bool ->
    LevelOutput(hidden [..., L, d], mask [..., L], z [..., d], tokens [..., L, d] | None).
    """

    config: ModelConfig
    length: int
    num_layers: int
    with_tokens: bool = False

    @nn.compact
    def __call__(self, obs, actions, valid, deterministic: bool = True) -> LevelOutput:
        cfg = self.config
        _check_window(obs, actions, valid, self.length, self.name or "window")
        dtype = jnp.dtype(cfg.dtype)
        x = StepEmbedding(cfg, name="step").concat(obs, actions)
        x = nn.Dense(cfg.d_model, dtype=dtype, name="in_proj")(x)
        x = PositionEmbedding(self.length, name="pos")(x)
        h = TransformerStack(
            self.num_layers,
            cfg.num_heads,
            cfg.mlp_ratio * cfg.d_model,
            cfg.dropout_rate,
            dtype,
            name="stack",
        )(x, key_mask(valid), deterministic)
        # "last": the anchor step (entry L-1, always valid) has attended to the window;
        # a mean would weigh a subgoal's first step like the previous subgoal's steps
        pooled = h[..., -1, :] if cfg.window_pool == "last" else masked_mean(h, valid)
        z = nn.Dense(cfg.d_model, dtype=dtype, name="z_proj")(pooled)
        tokens = None
        if self.with_tokens:
            tokens = nn.Dense(cfg.d_model, dtype=dtype, name="token_proj")(h).astype(jnp.float32)
        return LevelOutput(h, valid, z.astype(jnp.float32), tokens=tokens)
