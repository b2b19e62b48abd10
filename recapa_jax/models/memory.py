"""The policy's episode memory (``ModelConfig.memory="lstm"``): an LSTM over every step.

BabyAI's imitation baselines (Chevalier-Boisvert et al. 2019; Hui et al. 2020) read the
whole episode through an LSTM; a window of the last few steps cannot tell a room already
searched from a new one. The input of step t is the step's observation features (the
action level's, or the shared ones) and the action executed at t-1 (``unknown_action``
at an episode's first step), so the state after step t has seen o_0..o_t and a_0..a_{t-1}
but not a_t: it is the policy feature of step t, and every candidate a_t shares it.

- :meth:`EpisodeMemory.sequence`: obs_emb [B, T, d], prev_actions [B, T], start [B, T]
  bool (True where an episode starts: the state resets, so several episodes can share a
  row) -> h [B, T, d]. Training and the offline evaluations use it.
- :meth:`EpisodeMemory.step`: one step of the same recurrence for the rollout, which
  carries the state ``(c, h)`` ([..., d] each).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig


class EpisodeMemory(nn.Module):
    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.action_embed = nn.Embed(cfg.num_actions + 1, cfg.d_model)
        self.in_proj = nn.Dense(cfg.d_model)
        self.cell = nn.OptimizedLSTMCell(cfg.d_model)

    def _inputs(self, obs_emb, prev_actions):
        x = jnp.concatenate([obs_emb, self.action_embed(prev_actions)], axis=-1)
        return nn.gelu(self.in_proj(x))

    def initial_state(self, batch_shape: tuple = ()) -> tuple[jnp.ndarray, jnp.ndarray]:
        """The state before an episode's first step: zeros ``(c, h)`` [*batch_shape, d]."""
        z = jnp.zeros((*batch_shape, self.config.d_model), jnp.float32)
        return z, z

    def step(self, state, obs_emb, prev_action):
        """state (c, h) [..., d], obs_emb [..., d], prev_action [...] int32 ->
        (new state, h [..., d])."""
        return self.cell(state, self._inputs(obs_emb, prev_action))

    def sequence(self, obs_emb, prev_actions, start):
        """obs_emb [B, T, d], prev_actions [B, T], start [B, T] bool -> h [B, T, d]."""
        x = self._inputs(obs_emb, prev_actions)

        def body(cell, state, inp):
            x_t, s_t = inp
            state = tuple(jnp.where(s_t[:, None], 0.0, c) for c in state)
            return cell(state, x_t)

        scan = nn.scan(
            body, variable_broadcast="params", split_rngs={"params": False}, in_axes=1, out_axes=1
        )
        _, h = scan(self.cell, self.initial_state(x.shape[:1]), (x, start))
        return h


__all__ = ["EpisodeMemory"]
