"""Shared Transformer building blocks (pre-LayerNorm), masks and pooling.

Shapes: ``[..., L, d]`` token sequences with any number of leading batch dims;
masks are boolean, True = attend / valid.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp


def key_mask(valid: jnp.ndarray) -> jnp.ndarray:
    """Attention mask from key validity: valid [..., L] bool -> [..., 1, 1, L]."""
    return valid[..., None, None, :]


def causal_key_mask(valid: jnp.ndarray) -> jnp.ndarray:
    """Query i attends the valid keys j <= i: valid [..., L] bool -> [..., 1, L, L]."""
    length = valid.shape[-1]
    causal = jnp.tril(jnp.ones((length, length), dtype=bool))
    return jnp.logical_and(causal, valid[..., None, None, :])


def masked_mean(x: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
    """Mean of the valid positions (zeros if none): x [..., L, d], valid [..., L] -> [..., d]."""
    w = valid.astype(x.dtype)[..., None]
    return jnp.sum(x * w, axis=-2) / jnp.maximum(jnp.sum(w, axis=-2), 1.0)


def l2_normalize(x: jnp.ndarray, eps: float = 1e-6) -> jnp.ndarray:
    """x [..., d] -> x / ||x|| along the last axis."""
    return x / jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True) + eps)


class MLP(nn.Module):
    """``layers`` Dense layers with GELU between them. [..., in] -> [..., out]."""

    hidden: int
    out: int
    layers: int = 2
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        for _ in range(self.layers - 1):
            x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype)(x))
        return nn.Dense(self.out, dtype=self.dtype)(x)


class TransformerBlock(nn.Module):
    """Pre-LN self-attention block. x [..., L, d], mask [..., 1|H, L|1, L] -> [..., L, d]."""

    num_heads: int
    mlp_dim: int
    dropout_rate: float = 0.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask, deterministic: bool = True):
        h = nn.LayerNorm(dtype=self.dtype)(x)
        h = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads,
            dtype=self.dtype,
            dropout_rate=self.dropout_rate,
            deterministic=deterministic,
        )(h, h, mask=mask)
        x = x + nn.Dropout(self.dropout_rate)(h, deterministic=deterministic)
        h = nn.LayerNorm(dtype=self.dtype)(x)
        h = nn.Dense(self.mlp_dim, dtype=self.dtype)(h)
        h = nn.Dense(x.shape[-1], dtype=self.dtype)(nn.gelu(h))
        return x + nn.Dropout(self.dropout_rate)(h, deterministic=deterministic)


class TransformerStack(nn.Module):
    """``num_layers`` blocks and a final LayerNorm. x [..., L, d] -> [..., L, d]."""

    num_layers: int
    num_heads: int
    mlp_dim: int
    dropout_rate: float = 0.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask, deterministic: bool = True):
        for i in range(self.num_layers):
            x = TransformerBlock(
                self.num_heads, self.mlp_dim, self.dropout_rate, self.dtype, name=f"block_{i}"
            )(x, mask, deterministic)
        return nn.LayerNorm(dtype=self.dtype, name="final_norm")(x)


def config_stack(cfg, num_layers: int, name: str | None = None) -> TransformerStack:
    """A stack of ``num_layers`` blocks at a ModelConfig's widths, dropout and dtype."""
    mlp_dim = cfg.mlp_ratio * cfg.d_model
    dtype = jnp.dtype(cfg.dtype)
    return TransformerStack(num_layers, cfg.num_heads, mlp_dim, cfg.dropout_rate, dtype, name=name)


class PositionEmbedding(nn.Module):
    """Learned absolute positions. x [..., L, d] -> x + pos[:L] (L <= max_len), or
    x + pos[positions] with explicit ``positions`` [L] int (a packed sequence)."""

    max_len: int

    @nn.compact
    def __call__(self, x, positions=None):
        length = x.shape[-2]
        if positions is None and length > self.max_len:
            raise ValueError(
                f"sequence length {length} exceeds the position table size {self.max_len}"
            )
        table = self.param(
            "pos", nn.initializers.normal(0.02), (self.max_len, x.shape[-1]), jnp.float32
        )
        rows = table[:length] if positions is None else table[positions]
        return x + rows.astype(x.dtype)


def packed_variant_mask(valid, num_variants: int, suffix: int):
    """Attention mask of a base window packed with ``num_variants`` suffixes.

    The packed sequence is ``[base (L tokens); variant 1's last `suffix` tokens; ...]``:
    variant v is the base window with its last ``suffix`` tokens replaced. A variant's
    token attends to the base tokens before the suffix and to its own suffix, so under a
    causal mask each variant's hidden states equal those of encoding its whole window
    (the prefix states do not depend on the suffix), at ``suffix`` tokens' work each.
    Only exact for causal attention (a bidirectional prefix would see the suffix).

    valid [..., L] bool (per token) -> (mask [..., 1, N, N], positions [N] int32) with
    N = L + num_variants * suffix.
    """
    length = valid.shape[-1]
    pos = jnp.concatenate(
        [jnp.arange(length), jnp.tile(jnp.arange(length - suffix, length), num_variants)]
    )
    group = jnp.concatenate(
        [jnp.zeros(length, jnp.int32), jnp.repeat(jnp.arange(num_variants) + 1, suffix)]
    )
    order = pos[None, :] <= pos[:, None]
    same = group[:, None] == group[None, :]
    shared_prefix = (group[None, :] == 0) & (pos[None, :] < length - suffix)
    allowed = order & (same | shared_prefix)
    key_valid = valid[..., pos]
    return jnp.logical_and(allowed, key_valid[..., None, None, :]), pos
