"""Subgoal alignment: subgoal-level representations and subgoal text embeddings in one
space, so that the inference-time similarity sim(z^s window, subgoal text) (paper
Section 3.4) identifies the current subgoal.

For anchor i (window representation z_i, its subgoal index g_i within its episode),
the candidates are the episode's S subgoal texts and the in-batch target texts of the
other anchors; the positive is text (i, g_i). Candidates whose token sequence equals the
positive's (repeated subgoals, the same subgoal in another episode) are not negatives.
Similarity = cosine / temperature.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from recapa_jax.models.transformer import l2_normalize

_NEG = -1e9


def subgoal_alignment_loss(
    z: jnp.ndarray,
    text: jnp.ndarray,
    subgoal_tokens: jnp.ndarray,
    num_subgoals: jnp.ndarray,
    target: jnp.ndarray,
    *,
    temperature: float,
    in_batch: bool = True,
) -> tuple[jnp.ndarray, dict]:
    """Contrastive subgoal-text alignment.

    Args:
      z [B, d] window representations; text [B, S, d] pooled subgoal-text embeddings of
      each anchor's episode; subgoal_tokens [B, S, Ls]; num_subgoals [B]; target [B] the
      anchor's subgoal index.
    Returns:
      (loss, {"acc": top-1 over the episode's subgoals (a tie in text counts as right)}).
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    b, s, _ = text.shape
    zn = l2_normalize(z)
    tn = l2_normalize(text)
    rows = jnp.arange(b)
    tgt_tok = subgoal_tokens[rows, target]  # [B, Ls]
    same_ep = jnp.all(subgoal_tokens == tgt_tok[:, None, :], axis=-1)  # [B, S]
    exists = jnp.arange(s)[None, :] < num_subgoals[:, None]
    is_pos = jnp.arange(s)[None, :] == target[:, None]
    ep_logits = jnp.einsum("bd,bsd->bs", zn, tn) / temperature
    ep_ok = exists & (is_pos | ~same_ep)
    parts = [jnp.where(ep_ok, ep_logits, _NEG)]
    if in_batch:
        tgt_emb = tn[rows, target]  # [B, d]
        same_b = jnp.all(tgt_tok[:, None, :] == tgt_tok[None, :, :], axis=-1)  # [B, B]
        parts.append(jnp.where(~same_b, zn @ tgt_emb.T / temperature, _NEG))
    logits = jnp.concatenate(parts, axis=1)
    pos = ep_logits[rows, target]
    loss = jnp.mean(jax.nn.logsumexp(logits, axis=1) - pos)
    pred = jnp.argmax(jnp.where(exists, ep_logits, _NEG), axis=1)
    acc = jnp.mean(jnp.all(subgoal_tokens[rows, pred] == tgt_tok, axis=-1).astype(jnp.float32))
    return loss, {"acc": acc}
