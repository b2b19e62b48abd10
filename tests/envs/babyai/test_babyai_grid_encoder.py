"""The BabyAI grid observation encoder: shapes, sensitivity to each field, errors.
Parameters come from ``eval_shape(init)`` filled with NumPy draws and one jitted
apply: compiling ``init`` (a random initializer per parameter) costs ~10x more."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.envs.babyai import levels, obs
from recapa_jax.models.config import ModelConfig
from recapa_jax.models.grid_encoder import GridObsEncoder


def test_grid_encoder_shapes_and_sensitivity():
    cfg = dataclasses.replace(ModelConfig(), obs_dim=obs.OBS_SIZE, num_actions=obs.NUM_ACTIONS)
    enc = GridObsEncoder(cfg)
    env = levels.make_env("BabyAI-GoToLocal-v0")
    base = obs.encode_obs(levels.quiet_reset(env, 0), env)
    variants = np.stack([base] * 5)
    variants[1, 10 * 3] = (variants[1, 10 * 3] + 1) % obs.NUM_OBJECT_IDS  # one cell's object
    variants[2, 10 * 3 + 1] = (variants[2, 10 * 3 + 1] + 1) % obs.NUM_COLOR_IDS  # its colour
    variants[3, 147] = (variants[3, 147] + 1) % 4  # direction
    variants[4, 148] = 6  # carrying a ball
    x = jnp.asarray(variants).reshape(5, 1, obs.OBS_SIZE)  # [B, L, O] leading dims

    shapes = jax.eval_shape(enc.init, jax.random.PRNGKey(0), x)
    draw = np.random.default_rng(0)
    params = jax.tree.map(lambda s: jnp.asarray(draw.normal(0, 0.2, s.shape), s.dtype), shapes)
    y = jax.jit(enc.apply)(params, x)
    assert y.shape == (5, 1, cfg.d_model) and y.dtype == jnp.float32
    assert np.isfinite(np.asarray(y)).all()
    y = np.asarray(y)[:, 0]
    for i in range(1, 5):
        assert np.abs(y[i] - y[0]).max() > 1e-4, i
    n_params = sum(p.size for p in jax.tree.leaves(params))
    assert n_params < 200_000, n_params


def test_grid_encoder_rejects_wrong_sizes():
    enc = GridObsEncoder(dataclasses.replace(ModelConfig(), obs_dim=150))
    with pytest.raises(ValueError, match="observation size 16 != ModelConfig.obs_dim=150"):
        jax.eval_shape(enc.init, jax.random.PRNGKey(0), jnp.zeros((2, 16)))
    enc = GridObsEncoder(dataclasses.replace(ModelConfig(), obs_dim=16))
    with pytest.raises(ValueError, match="expects BabyAI observations of size 150"):
        jax.eval_shape(enc.init, jax.random.PRNGKey(0), jnp.zeros((2, 16)))
