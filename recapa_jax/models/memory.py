"""The policy's episode memory (``ModelConfig.memory="lstm"``): an LSTM over every step.

BabyAI's imitation baselines (Chevalier-Boisvert et al. 2019; Hui et al. 2020) read the
whole episode through an LSTM; a window of the last few steps cannot tell a room already
searched from a new one. The input of step t is the step's observation features only
(the action level's, or the shared ones), as in those baselines: the state after step t
has seen o_0..o_t, it is the policy feature of step t, and every candidate a_t shares it.
The past actions stay out on purpose: the expert's actions are so autocorrelated (a
forward follows a forward) that a policy fed a_{t-1} learns to copy it and, free
running, drives into a wall forever (measured: GoToSeq, 0 of 32 calibration tasks, with
83% teacher-forced step accuracy).

- :meth:`EpisodeMemory.sequence`: obs_emb [B, T, d], start [B, T] bool (True where an
  episode starts: the state resets, so several episodes can share a row) -> h [B, T, d].
  Training and the offline evaluations use it.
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
        self.in_proj = nn.Dense(cfg.d_model)
        self.cell = nn.OptimizedLSTMCell(cfg.d_model)

    def _inputs(self, obs_emb):
        return nn.gelu(self.in_proj(obs_emb))

    def step(self, state, obs_emb):
        """state (c, h) [..., d], obs_emb [..., d] -> (new state, h [..., d])."""
        return self.cell(state, self._inputs(obs_emb))

    def sequence(self, obs_emb, start):
        """obs_emb [B, T, d], start [B, T] bool -> h [B, T, d]."""
        x = self._inputs(obs_emb)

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


__all__ = ["EpisodeMemory"]
