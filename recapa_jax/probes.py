"""Probes of a trained model on held-out expert steps: does a correction tier's score
rank the candidates it is asked to rank?"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax.data.windows import all_anchors, batch_from_anchors
from recapa_jax.inference.policy import candidate_trajectory_scores
from recapa_jax.models import recapa as rm


def trajectory_tier_probe(params, model, episodes, correction, anchors: int, seed: int = 0):
    """Candidate ranking of the trajectory score on ``anchors`` steps of ``episodes``.

    At each step the action head's top-K candidates are each put in place of a_t in the
    step's trajectory window and scored as the trajectory tier scores them at inference
    (:func:`recapa_jax.inference.candidate_trajectory_scores`). Reported: how often the
    score's argmax is the expert action when it is among the K (chance 1/K), the expert's
    mean rank, how often the argmax is the policy's top-1, and the spread of the scores
    over the K candidates against their spread across steps.
    """
    m = rm.as_model(model)
    k = correction.top_k
    episodes = jax.tree.map(jnp.asarray, episodes)
    ep, t = all_anchors(episodes)
    pick = np.random.default_rng(seed).choice(len(ep), min(anchors, len(ep)), replace=False)
    ep, t = jnp.asarray(ep[pick]), jnp.asarray(t[pick])

    @jax.jit
    def run(params, episodes, ep, t):
        b = batch_from_anchors(jax.random.PRNGKey(0), episodes, ep, t, m.config, 0, None)
        rows = jnp.arange(ep.shape[0])
        goal = b.subgoal_tokens[rows, b.subgoal_index]
        logits = rm.action_logits(params, m, b.action, b.prompt_tokens, goal)
        top = jnp.argsort(-logits, -1)[:, :k]  # [B, K] the policy's candidates
        nu, nu_w = rm.prompt_tokens(params, m, b.prompt_tokens)

        def scores(window, cands, nu, nu_w):
            return candidate_trajectory_scores(
                params,
                m,
                window,
                cands,
                nu,
                nu_w,
                epsilon=correction.sinkhorn_epsilon,
                num_iters=correction.sinkhorn_iters,
            )

        return jax.vmap(scores)(b.trajectory, top, nu, nu_w), top, b.label

    sc, top, label = (np.asarray(x) for x in run(params, episodes, ep, t))
    inside = (top == label[:, None]).any(-1)
    expert = np.argmax(top == label[:, None], -1)
    best = sc.argmax(-1)
    rank = np.argsort(np.argsort(-sc, -1), -1)[np.arange(len(sc)), expert]
    spread = sc.max(-1) - sc.min(-1)

    def mean_or_none(x):  # None when the expert is never among the K
        return float(x.mean()) if x.size else None

    return {
        "anchors": int(len(sc)),
        "top_k": k,
        "expert_in_top_k": float(inside.mean()),
        "top1_is_expert": float((top[:, 0] == label).mean()),
        "argmax_is_expert_when_in_top_k": mean_or_none(best[inside] == expert[inside]),
        "chance": 1.0 / k,
        "expert_mean_rank_0_based": mean_or_none(rank[inside]),
        "chance_mean_rank": (k - 1) / 2.0,
        "argmax_is_top1": float((best == 0).mean()),
        "mean_score": float(sc.mean()),
        "std_of_step_mean_score": float(sc.mean(-1).std()),
        "mean_candidate_spread": float(spread.mean()),
    }
