"""Ranking losses: train a correction tier's score on the candidates it ranks.

At inference each tier scores the policy's top-K candidate actions; the paper trains the
scores only on expert windows (prediction InfoNCE, the pull-only prompt alignment), so
nothing makes them prefer the expert's action among the policy's own alternatives. Here,
for every anchor, the candidates are the expert's a_t (column 0), the policy's other
top-K actions (from its stop-gradient logits) and the hard-negative windows of the
paper's four error types, and the score is trained with a softmax cross-entropy to put
the expert first:

    L_rank = -log softmax(score / tau)[0]     over the valid candidates of the anchor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_NEG = -1e9


def candidate_ranking_loss(scores, valid, temperature: float) -> tuple[jnp.ndarray, dict]:
    """Softmax cross-entropy with the positive in column 0.

    Args:
      scores: [B, C] higher = better; column 0 is the expert's candidate.
      valid: [B, C] bool; column 0 must be valid (invalid candidates are ignored).
      temperature: > 0.
    Returns:
      (mean loss [], {"acc": fraction of anchors whose positive scores highest,
       "margin": mean positive minus best valid negative score})
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    logits = jnp.where(valid, scores / temperature, _NEG)
    loss = jnp.mean(jax.nn.logsumexp(logits, axis=1) - logits[:, 0])
    neg = jnp.where(valid.at[:, 0].set(False), scores, -jnp.inf)
    best_neg = neg.max(axis=1)
    has_neg = jnp.isfinite(best_neg)
    acc = jnp.mean(jnp.where(has_neg, scores[:, 0] > best_neg, True).astype(jnp.float32))
    margin = jnp.sum(jnp.where(has_neg, scores[:, 0] - best_neg, 0.0)) / jnp.maximum(
        has_neg.sum(), 1
    )
    return loss, {"acc": acc, "margin": margin}
