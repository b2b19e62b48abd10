"""Offline accuracies of a trained model on held-out expert windows.

- ``bc_acc``: the action head's argmax equals the expert action a_t (from the window
  without a_t).
- ``subgoal_acc``: the subgoal-level window ending at t (a_t unknown when the subgoal tier
  scores it so, ``ModelConfig.subgoal_window_mode``) is nearest (cosine) to the text
  embedding of its own subgoal among the episode's subgoals (what the inference-time
  subgoal switch compares).
- ``subgoal_global_acc``: the same among every distinct subgoal text of the data set.
- ``subgoal_pred_acc``: the same for z_hat^s predicted from the action window with the
  expert action as the candidate (what the tier-1 candidate check compares).
A prediction whose text equals the target's (repeated subgoals) counts as correct.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.data.windows import all_anchors, batch_from_anchors
from recapa_jax.episodes import Episodes
from recapa_jax.models.recapa import (
    Recapa,
    action_logits,
    as_model,
    episode_memory,
    mask_last_action,
    predict_subgoal,
    subgoal_representation,
    subgoal_text_embeddings,
)


def distinct_subgoal_texts(episodes: Episodes) -> np.ndarray:
    """Every distinct subgoal token row of the data set: -> [U, Ls]."""
    tok = np.asarray(episodes.subgoal_tokens)
    ns = np.asarray(episodes.num_subgoals)
    rows = [tok[e, :n] for e, n in enumerate(ns)]
    return np.unique(np.concatenate(rows, axis=0), axis=0)


@functools.lru_cache(maxsize=16)
def _accuracy_runner(m: Recapa):
    """One jitted accuracy pass per model: a run's validations reuse its compile."""
    cfg = m.config
    has_sub = "subgoal" in cfg.hpcc_levels
    has_pred = ("action", "subgoal") in cfg.prediction_pairs

    @jax.jit
    def run(params, episodes, texts, ep_c, t_c, mem):
        b = batch_from_anchors(jax.random.PRNGKey(0), episodes, ep_c, t_c, cfg, 0, None)
        rows = jnp.arange(ep_c.shape[0])
        tgt_tok = b.subgoal_tokens[rows, b.subgoal_index]
        h = None if mem is None else mem[ep_c, t_c]
        logits = action_logits(params, m, b.action, b.prompt_tokens, tgt_tok, h)
        out = {"bc": jnp.argmax(logits, -1) == b.label}
        exists = jnp.arange(b.subgoal_tokens.shape[1])[None] < b.num_subgoals[:, None]
        ep_text = subgoal_text_embeddings(params, m, b.subgoal_tokens)  # [B, S, d]
        all_text = subgoal_text_embeddings(params, m, texts)  # [U, d]
        reps = {}
        if has_sub:
            sub = b.subgoal
            if cfg.subgoal_window_mode == "current":  # as the subgoal tier sees it
                sub = mask_last_action(sub, cfg.unknown_action)
            reps["subgoal"] = subgoal_representation(params, m, sub, b.prompt_tokens)
        if has_pred:
            cand = b.label[:, None]
            reps["subgoal_pred"] = predict_subgoal(params, m, b.action, cand, b.prompt_tokens)[:, 0]
        for name, z in reps.items():
            sim = jnp.where(exists, jnp.einsum("bd,bsd->bs", z, ep_text), -jnp.inf)
            pred = b.subgoal_tokens[rows, jnp.argmax(sim, -1)]
            out[name] = jnp.all(pred == tgt_tok, -1)
            if name == "subgoal":
                g = texts[jnp.argmax(z @ all_text.T, -1)]
                out["subgoal_global"] = jnp.all(g == tgt_tok, -1)
        return out

    return run


def offline_accuracies(
    params,
    model,
    episodes: Episodes,
    *,
    chunk: int = 256,
    max_anchors: int | None = None,
    seed: int = 0,
) -> dict:
    """Accuracies over every valid step of ``episodes`` (or ``max_anchors`` of them)."""
    m: Recapa = as_model(model)
    cfg = m.config
    ep, t = all_anchors(episodes)
    if max_anchors is not None and len(ep) > max_anchors:
        pick = np.random.default_rng(seed).choice(len(ep), max_anchors, replace=False)
        ep, t = ep[pick], t[pick]
    texts = jnp.asarray(distinct_subgoal_texts(episodes))
    mem = None if cfg.memory == "none" else episode_memory(params, m, episodes)
    run = _accuracy_runner(m)
    sums, n = {}, len(ep)
    pad = lambda x: jnp.asarray(np.pad(x, (0, chunk - len(x))))  # one compiled shape
    for i in range(0, n, chunk):
        e_c, t_c = ep[i : i + chunk], t[i : i + chunk]
        for k, v in run(params, episodes, texts, pad(e_c), pad(t_c), mem).items():
            sums[k] = sums.get(k, 0) + int(np.asarray(v)[: len(e_c)].sum())
    return {f"{k}_acc": v / n for k, v in sums.items()} | {"num_windows": n}
