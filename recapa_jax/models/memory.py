"""The policy's episode memory (``ModelConfig.memory``): an LSTM over every step, or one
causal attention block over the last ``memory_span`` steps.

BabyAI's imitation baselines (Chevalier-Boisvert et al. 2019; Hui et al. 2020) read the
whole episode through an LSTM; a window of the last few steps cannot tell a room already
searched from a new one. The input of step t is the step's observation features only
(the action level's, or the shared ones), as in those baselines: the state after step t
has seen o_0..o_t, it is the policy feature of step t, and every candidate a_t shares it.
The past actions stay out on purpose: the expert's actions are so autocorrelated (a
forward follows a forward) that a policy fed a_{t-1} learns to copy it and, free
running, drives into a wall forever (measured: GoToSeq, 0 of 32 calibration tasks, with
83% teacher-forced step accuracy).

``"attention"`` is the long causal context of the encode-once issue: step t attends over
steps t-span+1..t of its episode (a learned embedding per age on the keys), then an MLP,
each with a residual and a LayerNorm. Its cost is linear in the steps (span keys per
step); the rollout carries the last span keys and values in a ring buffer, so one step
costs one token's projections and span dot products. :meth:`EpisodeMemory.sequence`
serves training and the offline evaluations, :meth:`EpisodeMemory.step` the rollout.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig


def initial_state(cfg: ModelConfig, batch_shape: tuple = ()):
    """The memory state before an episode's first step (zeros; no step seen): LSTM ``(c,
    h)`` [..., d]; attention: keys and values [..., span, heads, d/heads] by age and
    their mask [..., span]."""
    if cfg.memory == "lstm":
        z = jnp.zeros((*batch_shape, cfg.d_model), jnp.float32)
        return z, z
    kv = jnp.zeros((*batch_shape, cfg.memory_span, cfg.num_heads, cfg.d_model // cfg.num_heads))
    return kv, kv, jnp.zeros((*batch_shape, cfg.memory_span), bool)


class EpisodeMemory(nn.Module):
    config: ModelConfig

    def setup(self):
        cfg = self.config
        d, h = cfg.d_model, cfg.num_heads
        self.in_proj = nn.Dense(d)
        if cfg.memory == "lstm":
            self.cell = nn.OptimizedLSTMCell(d)
            return
        self.qkv = nn.DenseGeneral((3, h, d // h))
        self.age = self.param("age", nn.initializers.normal(0.02), (cfg.memory_span, h, d // h))
        self.out = nn.DenseGeneral(d, axis=(-2, -1))
        self.mlp = nn.Sequential([nn.Dense(2 * d), nn.gelu, nn.Dense(d)])
        self.norm_attn, self.norm_mlp = nn.LayerNorm(), nn.LayerNorm()

    def _inputs(self, obs_emb):
        return nn.gelu(self.in_proj(obs_emb))

    def _block(self, x, q, k, v, mask):
        """x [..., d], q [..., H, dh]; k, v [..., span, H, dh] by age; mask [..., span]."""
        s = jnp.einsum("...hc,...whc->...hw", q, k + self.age) / jnp.sqrt(q.shape[-1])
        p = jax.nn.softmax(jnp.where(mask[..., None, :], s, -1e9), axis=-1)
        x = self.norm_attn(x + self.out(jnp.einsum("...hw,...whc->...hc", p, v)))
        return self.norm_mlp(x + self.mlp(x))

    def step(self, state, obs_emb):
        """One step of :meth:`sequence`: state (:func:`initial_state`), obs_emb [..., d]
        -> (new state, h [..., d])."""
        x = self._inputs(obs_emb)
        if self.config.memory == "lstm":
            return self.cell(state, x)
        q, k, v = jnp.moveaxis(self.qkv(x), -3, 0)
        k_buf, v_buf, seen = state  # age 0 is this step: shift the ring by one
        k_buf = jnp.concatenate([k[..., None, :, :], k_buf[..., :-1, :, :]], axis=-3)
        v_buf = jnp.concatenate([v[..., None, :, :], v_buf[..., :-1, :, :]], axis=-3)
        seen = jnp.concatenate([jnp.ones_like(seen[..., :1]), seen[..., :-1]], axis=-1)
        return (k_buf, v_buf, seen), self._block(x, q, k_buf, v_buf, seen)

    def sequence(self, obs_emb, start):
        """obs_emb [B, T, d], start [B, T] bool (True where an episode starts: the state
        resets, so several episodes can share a row) -> h [B, T, d]."""
        x = self._inputs(obs_emb)
        if self.config.memory == "attention":
            return self._attend_sequence(x, start)

        def body(cell, state, inp):
            x_t, s_t = inp
            state = tuple(jnp.where(s_t[:, None], 0.0, c) for c in state)
            return cell(state, x_t)

        scan = nn.scan(
            body, variable_broadcast="params", split_rngs={"params": False}, in_axes=1, out_axes=1
        )
        z = jnp.zeros((x.shape[0], self.config.d_model), jnp.float32)  # the state before a row
        _, h = scan(self.cell, (z, z), (x, start))
        return h

    def _attend_sequence(self, x, start):
        """Every step's keys by age gathered from the row: [B, T, span] pairs, not T^2."""
        t = x.shape[1]
        q, k, v = jnp.moveaxis(self.qkv(x), -3, 0)  # [B, T, H, dh] each
        src = jnp.arange(t)[:, None] - jnp.arange(self.config.memory_span)[None, :]  # [T, span]
        first = jax.lax.cummax(jnp.where(start, jnp.arange(t), 0), axis=1)  # episode's start
        seen = (src[None] >= first[:, :, None]) & (src >= 0)[None]  # [B, T, span]
        src = jnp.clip(src, 0, t - 1)
        return self._block(x, q, k[:, src], v[:, src], seen)


__all__ = ["EpisodeMemory", "initial_state"]
