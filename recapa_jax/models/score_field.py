"""Score-field network s_psi(z^l, p) (paper Section 3.3.2): an MLP.

It is conditioned on the noise level through log(sigma), so one network serves a set
of noise levels (with a single sigma the input is a constant).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from recapa_jax.models.config import ModelConfig
from recapa_jax.models.transformer import MLP


class ScoreField(nn.Module):
    """z [..., d], p [..., d], sigma [...] -> score [..., d] (estimate of grad log p_sigma)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, z, p, sigma):
        cfg = self.config
        feats = jnp.concatenate([z, p, jnp.log(sigma)[..., None]], axis=-1)
        return MLP(cfg.score_hidden, cfg.d_model, cfg.score_layers + 1, name="mlp")(feats)


def perturb(key: jax.Array, z: jnp.ndarray, sigmas) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """z [..., d] -> (z + xi, xi [..., d], sigma [...]); sigma uniform over ``sigmas``,
    xi ~ N(0, sigma^2 I)."""
    sig = jnp.asarray(sigmas, jnp.float32)
    k_idx, k_xi = jax.random.split(key)
    sigma = sig[jax.random.randint(k_idx, z.shape[:-1], 0, sig.shape[0])]
    xi = sigma[..., None] * jax.random.normal(k_xi, z.shape, z.dtype)
    return z + xi, xi, sigma
