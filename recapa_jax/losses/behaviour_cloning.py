"""Behaviour cloning: cross-entropy of the action head against the expert action."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def behaviour_cloning(
    logits: jnp.ndarray, labels: jnp.ndarray, weights: jnp.ndarray | None = None
) -> tuple[jnp.ndarray, dict]:
    """logits [B, A], labels [B] int32, weights [B] or None -> (mean CE, {"acc"})."""
    if logits.ndim != 2 or labels.shape != logits.shape[:1]:
        raise ValueError(f"logits {logits.shape} must be [B, A] and labels {labels.shape} [B]")
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, labels[:, None], axis=-1)[:, 0]
    correct = (jnp.argmax(logits, axis=-1) == labels).astype(jnp.float32)
    if weights is None:
        return jnp.mean(nll), {"acc": jnp.mean(correct)}
    w = weights.astype(jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1e-6)
    return jnp.sum(w * nll) / denom, {"acc": jnp.sum(w * correct) / denom}
