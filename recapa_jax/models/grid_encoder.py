"""Observation encoder for BabyAI's symbolic grid (``obs_encoder="babyai_grid"``).

Reads the flat BabyAI observation of ``recapa_jax.envs.babyai.obs`` (integer ids
stored as float32; O = V*V*3 + 3 = 150 for the 7x7 view): per cell the object,
colour and state ids, then direction, carried object id and carried colour id.

Architecture (small: ~0.1M parameters at d_model 64, cheap on the CPU):
per cell, the sum of an object, a colour and a state embedding (``cell_dim``);
one 3x3 convolution (``conv_features``, GELU) over the V x V view; flatten; a Dense
to ``d_model``, plus embeddings of the direction and of the carried object's id and
colour; GELU and a final Dense. Embedding ids is a one-hot followed by a linear map,
so the integer layout loses nothing; ids outside their tables are clipped.

``ModelConfig.grid_encoder="film"`` (BabyAI 1.1's design, Hui et al. 2020): the same
bag-of-words cell embedding (``grid_channels`` wide), a 3x3 convolution, then two
residual FiLM blocks (conv, GELU, conv, then a per-channel scale and shift computed
from the mission embedding ``cond`` [..., d], GELU, plus the block's input), and a max
pool over the view only at the end. The grid then "sees" the mission: which cells
matter depends on the words.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig

# Table sizes of minigrid's OBJECT_TO_IDX, COLOR_TO_IDX, STATE_TO_IDX and directions
# (``recapa_jax.envs.babyai.obs``; tested equal there, not imported so that the model
# code does not pull in minigrid).
NUM_OBJECT_IDS = 11
NUM_COLOR_IDS = 6
NUM_STATE_IDS = 3
NUM_DIRECTIONS = 4
VIEW_SIZE = 7


def grid_obs_dim(view_size: int = VIEW_SIZE) -> int:
    """O of a BabyAI observation for a ``view_size`` x ``view_size`` view (150 for 7)."""
    return view_size * view_size * 3 + 3


class GridObsEncoder(nn.Module):
    """BabyAI obs [..., O] float (``config.obs_dim == O``), cond [..., d] | None (the pooled
    mission embedding, required by "film") -> [..., d_model], as ``ObsEncoder``."""

    config: ModelConfig
    view_size: int = VIEW_SIZE
    cell_dim: int = 16
    conv_features: int = 32

    @nn.compact
    def __call__(self, obs, cond=None):
        cfg = self.config
        v = self.view_size
        n = v * v * 3
        if obs.shape[-1] != cfg.obs_dim:
            raise ValueError(
                f"observation size {obs.shape[-1]} != ModelConfig.obs_dim={cfg.obs_dim}"
            )
        if cfg.obs_dim != n + 3:
            raise ValueError(
                f"GridObsEncoder(view_size={v}) expects BabyAI observations of size "
                f"{n + 3}, but ModelConfig.obs_dim={cfg.obs_dim}"
            )
        dtype = jnp.dtype(cfg.dtype)
        lead = obs.shape[:-1]
        ids = jnp.round(obs).astype(jnp.int32).reshape(-1, n + 3)
        img = ids[:, :n].reshape(-1, v, v, 3)

        ids_of = lambda x, size: jnp.clip(x, 0, size - 1)
        film = cfg.grid_encoder == "film"
        e = cfg.grid_channels if film else self.cell_dim
        cells = (
            nn.Embed(NUM_OBJECT_IDS, e, name="object_embed")(ids_of(img[..., 0], NUM_OBJECT_IDS))
            + nn.Embed(NUM_COLOR_IDS, e, name="colour_embed")(ids_of(img[..., 1], NUM_COLOR_IDS))
            + nn.Embed(NUM_STATE_IDS, e, name="state_embed")(ids_of(img[..., 2], NUM_STATE_IDS))
        ).astype(dtype)
        if film:
            if cond is None:
                raise ValueError('grid_encoder="film" needs the mission embedding (cond)')
            cond = jnp.broadcast_to(cond, (*lead, cond.shape[-1])).reshape(-1, cond.shape[-1])
            x = self._film_blocks(cells, cond.astype(dtype), dtype)
        else:
            x = nn.gelu(
                nn.Conv(self.conv_features, (3, 3), padding="SAME", dtype=dtype, name="conv")(cells)
            )
            x = nn.Dense(cfg.d_model, dtype=dtype, name="grid_proj")(x.reshape(x.shape[0], -1))
        d = cfg.d_model
        agent_tables = (
            ("direction_embed", NUM_DIRECTIONS),
            ("carried_embed", NUM_OBJECT_IDS),
            ("carried_colour_embed", NUM_COLOR_IDS),
        )
        for i, (name, size) in enumerate(agent_tables):  # direction, carried id and colour
            x = x + nn.Embed(size, d, name=name)(ids_of(ids[:, n + i], size)).astype(dtype)
        x = nn.Dense(d, dtype=dtype, name="out")(nn.gelu(x))
        return x.reshape(*lead, d)

    def _film_blocks(self, cells, cond, dtype, num_blocks: int = 2):
        """cells [N, V, V, C], cond [N, d] -> [N, d_model] (see the module docstring)."""
        c = cells.shape[-1]
        # a learned embedding per cell of the egocentric view: the pool at the end keeps
        # "what" and this keeps "where" (ahead, left, ...)
        cells = cells + self.param("cell_pos", nn.initializers.normal(0.02), cells.shape[1:])
        x = nn.gelu(nn.Conv(c, (3, 3), padding="SAME", dtype=dtype, name="stem")(cells))
        for i in range(num_blocks):
            h = nn.gelu(nn.Conv(c, (3, 3), padding="SAME", dtype=dtype, name=f"film{i}_a")(x))
            h = nn.Conv(c, (3, 3), padding="SAME", dtype=dtype, name=f"film{i}_b")(h)
            gamma, beta = jnp.split(nn.Dense(2 * c, dtype=dtype, name=f"film{i}_cond")(cond), 2, -1)
            # (1 + gamma): an untrained block starts as a plain residual conv block
            h = h * (1.0 + gamma[:, None, None, :]) + beta[:, None, None, :]
            x = x + nn.gelu(h)
        pooled = jnp.max(x, axis=(1, 2))  # pooling only at the end, as in BabyAI 1.1
        return nn.Dense(self.config.d_model, dtype=dtype, name="grid_proj")(pooled)


__all__ = ["GridObsEncoder", "grid_obs_dim"]
