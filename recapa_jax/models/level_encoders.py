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
  the valid steps (``ModelConfig.window_attention="causal"``: causal), and pools them
  into z^l (masked mean, or the anchor step's hidden state under ``window_pool="last"``).
  The trajectory level also projects every step to a trajectory token (the
  distribution mu of the Sinkhorn alignment).

Work once per step: every encoder splits a step's encoding into the observation
embedding (:meth:`embed_obs`, the costly part for a grid observation; the rollout
carries it, and all windows of one anchor share it) and the Transformer over the
window. :meth:`variants` encodes a window together with V copies whose last ``suffix``
steps carry other actions (hard negatives, candidate actions): under causal attention
the copies reuse the window's earlier hidden states exactly (one packed pass, see
:func:`~recapa_jax.models.transformer.packed_variant_mask`), so a candidate costs its
changed tokens, not a window; under bidirectional attention each copy is re-encoded
(sharing only the observation embeddings).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.obs_encoder import StepEmbedding
from recapa_jax.models.transformer import (
    PositionEmbedding,
    causal_key_mask,
    config_stack,
    key_mask,
    masked_mean,
    packed_variant_mask,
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


def _check_variants(actions, variant_actions, suffix: int, length: int):
    if variant_actions.shape[-1] != length or variant_actions.shape[:-2] != actions.shape[:-1]:
        raise ValueError(
            f"variant actions {variant_actions.shape} must be [..., V, {length}] with the "
            f"window's batch dims {actions.shape[:-1]}"
        )
    if not 1 <= suffix <= length:
        raise ValueError(f"variants' suffix must be in [1, {length}], got {suffix}")


def _expand(x, num: int, axis_from_end: int):
    """Insert a variant axis of size ``num`` before the last ``axis_from_end`` axes."""
    axis = x.ndim - axis_from_end
    return jnp.repeat(jnp.expand_dims(x, axis), num, axis=axis)


class _LevelEncoder(nn.Module):
    """What both encoders share: a window with V copies that differ in their last steps.

    Subclasses define ``_tokens(obs_emb, actions)``, ``_output(h, token_valid,
    tokens=None)``, the window ``_length`` and ``causal`` (set in ``setup``) and
    ``_per_step`` (tokens per step)."""

    _what = None  # the window's name in a shape error (default: the module's name)

    def embed_obs(self, obs, cond=None):
        """obs [..., O], cond [..., d] | None -> the observation embeddings [..., d] this
        encoder reads."""
        return self.step.embed_obs(obs, cond)

    def __call__(self, obs, actions, valid, deterministic: bool = True, obs_emb=None):
        """``obs_emb`` [..., L, d] (from :meth:`embed_obs`) replaces ``obs`` when given."""
        x = obs if obs_emb is None else obs_emb
        _check_window(x, actions, valid, self._length, self._what or self.name or "window")
        if obs_emb is None:
            obs_emb = self.embed_obs(obs)
        return self._encode(obs_emb, actions, self._token_valid(valid), deterministic)

    def _token_valid(self, valid):
        return jnp.repeat(valid, self._per_step, axis=-1)

    def _attend(self, x, token_valid, deterministic):
        mask = causal_key_mask(token_valid) if self.causal else key_mask(token_valid)
        return self.stack(self.pos(x), mask, deterministic)

    def _encode(self, obs_emb, actions, token_valid, deterministic) -> LevelOutput:
        x = self._attend(self._tokens(obs_emb, actions), token_valid, deterministic)
        return self._output(x, token_valid)

    def variants(self, obs_emb, actions, valid, variant_actions, suffix: int, deterministic=True):
        """The window and V copies of it with other actions in its last ``suffix`` steps.

        obs_emb [..., L, d] (from :meth:`embed_obs`), actions [..., L], valid [..., L],
        variant_actions [..., V, L] (entries before the suffix are the window's: ignored)
        -> (LevelOutput of the window, LevelOutput [..., V, ...] of the copies).
        """
        length, k = self._length, self._per_step
        _check_variants(actions, variant_actions, suffix, length)
        v = variant_actions.shape[-2]
        tv = self._token_valid(valid)
        tv_v = _expand(tv, v, 1)
        if not self.causal or suffix == length:  # re-encode every copy, sharing obs_emb
            full = jnp.concatenate(
                [_expand(actions[..., : length - suffix], v, 1), variant_actions[..., -suffix:]], -1
            )
            base = self._encode(obs_emb, actions, tv, deterministic)
            return base, self._encode(_expand(obs_emb, v, 2), full, tv_v, deterministic)
        x_base = self._tokens(obs_emb, actions)
        x_var = self._tokens(
            _expand(obs_emb[..., -suffix:, :], v, 2), variant_actions[..., -suffix:]
        )
        n, s = x_base.shape[-2], k * suffix
        x = jnp.concatenate([x_base, x_var.reshape(*x_var.shape[:-3], v * s, x_var.shape[-1])], -2)
        mask, pos = packed_variant_mask(tv, v, s)
        h = self.stack(self.pos(x, pos), mask, deterministic)
        h_base = h[..., :n, :]
        h_suffix = h[..., n:, :].reshape(*h.shape[:-2], v, s, h.shape[-1])
        h_var = jnp.concatenate([_expand(h_base[..., : n - s, :], v, 2), h_suffix], -2)
        base = self._output(h_base, tv)
        tokens = None
        if base.tokens is not None:  # the copies' earlier tokens are the window's
            prefix = _expand(base.tokens[..., : n - s, :], v, 2)
            tokens = jnp.concatenate([prefix, self._token_head(h_suffix)], axis=-2)
        return base, self._output(h_var, tv_v, tokens)


class ActionLevelEncoder(_LevelEncoder):
    """Causal decoder over interleaved observation / action tokens.

    obs [..., W, O], actions [..., W] int32, valid [..., W] bool ->
    LevelOutput(hidden [..., 2W, d], mask [..., 2W], z [..., d], policy [..., d]).
    """

    config: ModelConfig

    def setup(self):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        self.step = StepEmbedding(cfg)
        self.type = self.param("type", nn.initializers.normal(0.02), (2, cfg.d_model), jnp.float32)
        self._length = cfg.action_window_len
        self.pos = PositionEmbedding(2 * cfg.action_window_len)
        self.stack = config_stack(cfg, cfg.action_layers)
        self.z_proj = nn.Dense(cfg.d_model, dtype=dtype)

    def _tokens(self, obs_emb, actions):
        """obs_emb [..., n, d], actions [..., n] -> interleaved tokens [..., 2n, d]."""
        dtype = jnp.dtype(self.config.dtype)
        o = obs_emb + self.type[0].astype(dtype)
        a = self.step.embed_actions(actions) + self.type[1].astype(dtype)
        return jnp.stack([o, a], axis=-2).reshape(*o.shape[:-2], 2 * o.shape[-2], o.shape[-1])

    def _output(self, h, mask, tokens=None) -> LevelOutput:
        del tokens
        z = self.z_proj(h[..., -1, :])
        return LevelOutput(h, mask, z.astype(jnp.float32), policy=h[..., -2, :])

    _per_step = 2
    _what = "action-level"
    causal = True


class WindowEncoder(_LevelEncoder):
    """Per-step tokens under bidirectional (or causal) attention, masked-mean (or
    last-step) pooled.

    obs [..., L, O], actions [..., L] int32, valid [..., L] bool ->
    LevelOutput(hidden [..., L, d], mask [..., L], z [..., d], tokens [..., L, d] | None).
    """

    config: ModelConfig
    length: int
    num_layers: int
    with_tokens: bool = False

    def setup(self):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        self.step = StepEmbedding(cfg)
        self.in_proj = nn.Dense(cfg.d_model, dtype=dtype)
        self._length = self.length
        self.causal = cfg.window_attention == "causal"
        self.pos = PositionEmbedding(self.length)
        self.stack = config_stack(cfg, self.num_layers)
        self.z_proj = nn.Dense(cfg.d_model, dtype=dtype)
        if self.with_tokens:
            self.token_proj = nn.Dense(cfg.d_model, dtype=dtype)

    _per_step = 1

    def _token_head(self, h):
        return self.token_proj(h).astype(jnp.float32)

    def _tokens(self, obs_emb, actions):
        """obs_emb [..., n, d], actions [..., n] -> step tokens [..., n, d]."""
        emb = jnp.concatenate([obs_emb, self.step.embed_actions(actions)], axis=-1)
        return self.in_proj(emb)

    def _output(self, h, valid, tokens=None) -> LevelOutput:
        # "last": the anchor step (entry L-1, always valid) has attended to the window;
        # a mean would weigh a subgoal's first step like the previous subgoal's steps
        pooled = h[..., -1, :] if self.config.window_pool == "last" else masked_mean(h, valid)
        z = self.z_proj(pooled).astype(jnp.float32)
        if self.with_tokens and tokens is None:
            tokens = self._token_head(h)
        return LevelOutput(h, valid, z, tokens=tokens)
