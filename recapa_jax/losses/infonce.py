"""InfoNCE prediction loss (paper eq. 1).

For anchor i with query q_i (the predicted z_hat^{l+1}) and positive k_i (the target
z^{l+1}, detached), the negatives are the other anchors' positives k_j (in-batch) and
the hard negatives n_{i,m} (re-encoded hard-negative windows, detached)::

    L = mean_i [ -s(q_i, k_i) + logsumexp( s(q_i, k_i), {s(q_i, k_j)}_{j != i},
                                           {s(q_i, n_{i,m})}_m ) ]
    s(x, y) = cos(x, y) / temperature
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from recapa_jax.models.transformer import l2_normalize

_NEG = -1e9


def info_nce(
    query: jnp.ndarray,
    positive: jnp.ndarray,
    hard_negatives: jnp.ndarray | None = None,
    hard_mask: jnp.ndarray | None = None,
    *,
    temperature: float,
    in_batch: bool = True,
    in_batch_mask: jnp.ndarray | None = None,
    stop_gradient_targets: bool = True,
) -> tuple[jnp.ndarray, dict]:
    """InfoNCE with in-batch and hard negatives.

    Args:
      query [B, d]; positive [B, d]; hard_negatives [B, N, d] or None;
      hard_mask [B, N] bool (True = use) or None; in_batch_mask [B, B] bool (True = k_j
      is a valid negative for anchor i; the diagonal is always excluded) or None.
      stop_gradient_targets: detach ``positive`` and ``hard_negatives`` (paper: the
      level-(l+1) target gets no gradient).
    Returns:
      (loss scalar, {"acc": fraction of anchors whose positive beats every negative}).
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    if query.shape != positive.shape or query.ndim != 2:
        raise ValueError(f"query {query.shape} and positive {positive.shape} must be [B, d]")
    if stop_gradient_targets:
        positive = jax.lax.stop_gradient(positive)
        if hard_negatives is not None:
            hard_negatives = jax.lax.stop_gradient(hard_negatives)
    b = query.shape[0]
    q = l2_normalize(query)
    k = l2_normalize(positive)
    pos = jnp.sum(q * k, axis=-1) / temperature  # [B]
    parts = [pos[:, None]]
    if in_batch:
        sim = q @ k.T / temperature  # [B, B]
        ok = ~jnp.eye(b, dtype=bool)
        if in_batch_mask is not None:
            ok = ok & in_batch_mask
        parts.append(jnp.where(ok, sim, _NEG))
    if hard_negatives is not None and hard_negatives.shape[1] > 0:
        n = l2_normalize(hard_negatives)
        hs = jnp.einsum("bd,bnd->bn", q, n) / temperature
        if hard_mask is not None:
            hs = jnp.where(hard_mask, hs, _NEG)
        parts.append(hs)
    logits = jnp.concatenate(parts, axis=1)
    loss = jnp.mean(jax.nn.logsumexp(logits, axis=1) - pos)
    acc = jnp.mean((jnp.max(logits[:, 1:], axis=1, initial=_NEG) < pos).astype(jnp.float32))
    return loss, {"acc": acc}


def distinct_anchor_mask(episode: jnp.ndarray, step: jnp.ndarray) -> jnp.ndarray:
    """[B, B] True where anchors i and j are different (episode, step) pairs."""
    same = (episode[:, None] == episode[None, :]) & (step[:, None] == step[None, :])
    return ~same
