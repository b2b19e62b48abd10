"""Probes of a trained model on held-out expert steps: does a correction tier's score
rank the candidates it is asked to rank?"""

from __future__ import annotations

import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from recapa_jax import calibration as cal
from recapa_jax.data.windows import all_anchors, batch_from_anchors
from recapa_jax.envs import tasks
from recapa_jax.models import recapa as rm
from recapa_jax.ot import sinkhorn_divergence
from recapa_jax.train.offline import offline_accuracies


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
    mem = None if m.config.memory == "none" else rm.episode_memory(params, m, episodes)
    run = jax.jit(partial(cal.anchor_scores, m, correction, False))  # as step_scores scores them
    res = run(params, episodes, ep, t, mem)
    sc, top, label = (np.asarray(res[key]) for key in ("traj", "cands", "expert"))
    is_expert = top == label[:, None]
    inside = is_expert.any(-1)
    expert = np.argmax(is_expert, -1)
    best = sc.argmax(-1)
    rank = np.argsort(np.argsort(-sc, -1), -1)[np.arange(len(sc)), expert]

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
        "mean_candidate_spread": float((sc.max(-1) - sc.min(-1)).mean()),
    }


def tier_probe(params, model, episodes, correction, seed: int = 0, max_prompts: int = 256):
    """Every correction tier's score on held-out expert steps, with the paper's rules.

    Measures each way a tier's score can fail to rank (each line is a failure the
    fixes must move):

    - prompt tokens nu: mean cosine of token embeddings within a prompt and across
      prompts (pooled per prompt), and of trajectory tokens mu with nu (collapse: all
      near 1);
    - trajectory tier: how often an episode's own prompt scores better than another
      episode's prompt on the same expert trajectory (>= 90% wanted), and the argmax's
      agreement with the expert among the top-K candidates;
    - action tier: how often its similarity ranks the expert first when the expert is a
      candidate; how many correct top-1 actions the paper's thresholds reject; overrides,
      helpful and harmful, of the paper's rule;
    - subgoal tier: nearest-subgoal accuracy of the window in the scored mode, and the
      paper's switch rule simulated along each episode with exact markers: steps the
      belief runs ahead of the true subgoal (premature).
    """
    m = rm.as_model(model)
    s = cal.step_scores(params, m, episodes, correction)
    cands, expert, sim, traj = s["cands"], s["expert"], s["sim"], s["traj"]
    is_exp = cands == expert[:, None]
    top_ok = cands[:, 0] == expert
    inside = is_exp.any(-1)
    e_idx = np.argmax(is_exp, -1)
    rejects = (sim[:, 0] <= correction.action_threshold)[top_ok]
    out = {
        "steps": int(len(expert)),
        "top1_is_expert": float(top_ok.mean()),
        "expert_in_top_k": float(inside.mean()),
        "action_sim_argmax_is_expert": float((sim.argmax(-1) == e_idx)[inside].mean()),
        "paper_threshold_rejects_correct_top1": float(rejects.mean()),
        "paper_action_rule": _paper_action_rule(s, correction),
        "trajectory_argmax_is_expert": float((traj.argmax(-1) == e_idx)[inside].mean()),
        "trajectory_chance": 1.0 / cands.shape[1],
        "trajectory_candidate_spread": float((traj.max(-1) - traj.min(-1)).mean()),
        "trajectory_spread_across_steps": float(traj.mean(-1).std()),
    }
    if "trajectory" in m.config.hpcc_levels:
        eps_j = jax.tree.map(jnp.asarray, episodes)
        out.update(_prompt_probe(params, m, eps_j, correction, seed, max_prompts))
    if "subgoal" in m.config.hpcc_levels:
        out.update(_paper_switch(s, correction))
    out["by_position"] = position_breakdown(s)
    out["by_expert_action"] = action_breakdown(s)
    out["by_step"] = step_breakdown(s)
    return out


def _paper_action_rule(s: dict, cc) -> dict:
    """The rates per step of the paper's action rule (no gate, no margin) on ``s``
    (:func:`~recapa_jax.calibration.step_scores`): overrides, breaks, fixes."""
    thr, relax, gate, margin = [[cc.action_threshold]], [[cc.relax_step]], [[np.inf]], [[-np.inf]]
    choice = cal.action_choice(s["sim"], s["p_top1"], thr, relax, cc.retries, gate, margin)
    led, n = cal.ledger(choice, s["cands"], s["expert"]), len(s["expert"])
    return {f"{k}_rate": float(led[k][0] / n) for k in ("overrides", "breaks", "fixes")}


def _paper_switch(s: dict, cc) -> dict:
    """The subgoal window's nearest-subgoal accuracy and the paper's switch rule along each
    episode with exact markers: the steps and episodes whose belief runs ahead."""
    sub, true, episode = s["sub_sims"], s["subgoal"], s["episode"]
    valid_s = np.arange(sub.shape[1])[None] < s["num_subgoals"][:, None]
    pred = np.where(valid_s, sub, -np.inf).argmax(-1)
    thr, margin = [cc.switch_threshold], [cc.switch_margin]
    belief = cal.simulate_beliefs(sub, episode, s["num_subgoals"], thr, margin, [1], False)
    # exact markers are a floor (the belief is at least the true subgoal): ahead is premature
    ahead = belief[0] > true
    ep_ahead = np.zeros(int(episode.max()) + 1, bool)
    np.logical_or.at(ep_ahead, episode, ahead)
    return {
        "subgoal_window_acc": float((pred == true).mean()),
        "paper_switch_premature_steps": float(ahead.mean()),
        "paper_switch_premature_episodes": float(ep_ahead.mean()),
    }


def _prompt_probe(params, m, episodes, correction, seed, max_prompts):
    """nu spread and own-vs-mismatched prompt on expert trajectories."""
    cfg = m.config
    n = min(int(episodes.prompt_tokens.shape[0]), max_prompts)
    prompts = episodes.prompt_tokens[:n]
    nu, nu_w = rm.prompt_tokens(params, m, prompts)  # [n, Lp, d]
    within = jnp.einsum("nld,nmd->nlm", nu, nu)
    pair_w = nu_w[:, :, None] * nu_w[:, None, :] * (1 - jnp.eye(nu.shape[1]))[None]
    cos_within = float((within * pair_w).sum() / pair_w.sum())
    pooled = _pooled(nu, nu_w)
    across = pooled @ pooled.T
    off = 1 - jnp.eye(n)
    cos_across = float((across * off).sum() / off.sum())
    # full-episode trajectory windows (the last step of each episode)
    last = np.asarray(episodes.lengths[:n]) - 1
    b = batch_from_anchors(
        jax.random.PRNGKey(0), episodes, jnp.arange(n), jnp.asarray(last), cfg, 0, None
    )
    mu, mu_w = rm.trajectory_tokens(params, m, b.trajectory, b.prompt_tokens)
    cos_mu_nu = float(jnp.mean(jnp.sum(_pooled(mu, mu_w) * pooled, -1)))
    perm, tokens = np.random.default_rng(seed).permutation(n), np.asarray(prompts)
    # another episode whose prompt differs
    other = np.where((tokens[perm] != tokens).any(-1), perm, np.roll(perm, 1))
    eps, iters = correction.sinkhorn_epsilon, correction.sinkhorn_iters
    div = jax.jit(partial(sinkhorn_divergence, epsilon=eps, num_iters=iters))
    own = -div(mu, nu, mu_w, nu_w)
    mis = -div(mu, nu[other], mu_w, nu_w[other])
    differs = (tokens[other] != tokens).any(-1)
    return {
        "nu_cosine_within_prompt": cos_within,
        "nu_cosine_across_prompts": cos_across,
        "mu_nu_cosine": cos_mu_nu,
        "own_prompt_beats_mismatched": float((np.asarray(own) > np.asarray(mis))[differs].mean()),
        "own_minus_mismatched_score": float(np.asarray(own - mis)[differs].mean()),
    }


def _pooled(tokens, weights):
    """Tokens [n, L, d] pooled by their weights [n, L], unit norm -> [n, d]."""
    pooled = jnp.einsum("nl,nld->nd", weights / weights.sum(-1, keepdims=True), tokens)
    return pooled / (jnp.linalg.norm(pooled, axis=-1, keepdims=True) + 1e-9)


def position_breakdown(scores: dict) -> dict:
    """Where in an episode the policy and the tiers' scores rank the expert first.

    ``scores``: :func:`recapa_jax.calibration.step_scores` of held-out expert steps. For
    the episode's first step, every later step, the first step of each subgoal and the
    steps that continue a subgoal: ``steps``, ``top1_is_expert`` (the policy),
    ``expert_in_top_k`` and, among the steps where the expert is a candidate, how often
    the policy's top-1, the action similarity's argmax and the trajectory score's argmax
    are the expert. A step where all three agree on the same rate is one no tier can fix:
    its score knows no more than the policy."""
    cands, expert = np.asarray(scores["cands"]), np.asarray(scores["expert"])
    step, episode, subgoal = (np.asarray(scores[k]) for k in ("step", "episode", "subgoal"))
    is_exp = cands == expert[:, None]
    inside = is_exp.any(-1)
    e_idx = np.argmax(is_exp, -1)
    top1 = cands[:, 0] == expert
    same_ep = np.r_[False, episode[1:] == episode[:-1]]
    starts = ~(same_ep & np.r_[False, subgoal[1:] == subgoal[:-1]])
    sim_right = np.asarray(scores["sim"]).argmax(-1) == e_idx
    traj_right = np.asarray(scores["traj"]).argmax(-1) == e_idx

    def rates(sel) -> dict:
        i = sel & inside
        d = {"steps": int(sel.sum())}
        if not sel.any():
            return d
        d["top1_is_expert"] = float(top1[sel].mean())
        d["expert_in_top_k"] = float(inside[sel].mean())
        if i.any():
            d["when_expert_in_top_k"] = {
                "top1_is_expert": float(top1[i].mean()),
                "action_sim_argmax_is_expert": float(sim_right[i].mean()),
                "trajectory_argmax_is_expert": float(traj_right[i].mean()),
            }
        return d

    return {
        "first_step": rates(step == 0),
        "later_steps": rates(step > 0),
        "subgoal_first_step": rates(starts),
        "subgoal_continuing_steps": rates(~starts),
    }


def action_breakdown(scores: dict) -> dict:
    """Per expert action id (of :func:`recapa_jax.calibration.step_scores`): its steps,
    the policy's recall (top-1 is it) and the action the policy picks most often instead."""
    expert, top1 = np.asarray(scores["expert"]), np.asarray(scores["cands"])[:, 0]
    out = {}
    for a in np.unique(expert):
        sel = expert == a
        wrong = top1[sel & (top1 != a)]
        out[str(int(a))] = {
            "steps": int(sel.sum()),
            "recall": float((top1[sel] == a).mean()),
            "most_chosen_instead": int(np.bincount(wrong).argmax()) if wrong.size else None,
        }
    return out


def step_breakdown(scores: dict, edges=(0, 1, 2, 3, 5, 10, 20, 40, 80)) -> dict:
    """The policy's recall of the expert action by the step's index in its episode, in
    buckets ``[edges[i], edges[i+1])`` (the last one open): {"lo-hi": {steps, recall}}."""
    t, hit = np.asarray(scores["step"]), np.asarray(scores["cands"])[:, 0] == scores["expert"]
    out = {}
    for lo, hi in itertools.pairwise([*edges, np.inf]):
        sel = (t >= lo) & (t < hi)
        if sel.any():
            out[f"{lo}-{hi - 1:g}"] = {"steps": int(sel.sum()), "recall": float(hit[sel].mean())}
    return out


def first_error_steps(logs, gates: dict | None = None, after_slip: bool = False) -> dict:
    """Rollout logs -> where the failed episodes' first wrong action is: counts of the
    first action the oracle does not accept (``extras["decision_ok"][..., 0]``, the
    policy's own top-1; an injected step is not the policy's) at step 0, 1, 2 and later,
    and in none. With ``gates`` ({name: gate}, e.g. the correction's ``action_gate`` and
    ``trajectory_gate``) and ``extras["p_top1"]`` logged: how many of those first errors
    were made with the top-1's probability at or above each gate (where a gated tier may
    not override: confident errors). With ``extras["candidates_ok"]`` [E, T, K] logged: the
    rank of the best candidate the oracle accepts at each first error, or "none" (no
    re-ranking of the K candidates can fix that step).

    ``after_slip``: only the episodes with an injected step (the ``slip`` regime's one
    forced action), their first wrong action counted from the step after the first
    injected one (step 0 = the step right after the slip)."""
    ok = np.asarray(logs.extras["decision_ok"])[..., 0].astype(bool)
    injected = np.asarray(logs.injected).astype(bool)
    own = np.asarray(logs.valid).astype(bool) & ~injected
    failed = ~np.asarray(logs.success).astype(bool)
    start = np.zeros(len(failed), np.int64)
    if after_slip:
        slip = injected & np.asarray(logs.valid).astype(bool)
        slipped = slip.any(1)
        failed &= slipped
        start = np.where(slipped, slip.argmax(1) + 1, 0)
    wrong = own & ~ok & (np.arange(ok.shape[1]) >= start[:, None])
    first = np.where(wrong.any(1), wrong.argmax(1), -1)[failed]
    lag = np.where(first >= 0, first - start[failed], -1)
    out = {
        "failed_episodes": int(failed.sum()),
        # the policy's own steps whose top-1 the oracle accepts (all episodes)
        "own_steps_acceptable": float(ok[own].mean()) if own.any() else None,
        "first_wrong_at_step": {
            **{str(i): int((lag == i).sum()) for i in range(3)},
            "3+": int((lag >= 3).sum()),
            "none": int((lag < 0).sum()),
        },
    }
    if after_slip:
        out["slipped_episodes"] = int(slipped.sum())
    has = first >= 0
    where = (np.flatnonzero(failed)[has], first[has])
    if gates and "p_top1" in logs.extras:
        p_first = np.asarray(logs.extras["p_top1"])[where]
        out["first_wrong_top1"] = {
            "episodes": int(has.sum()),
            "median_p_top1": float(np.median(p_first)) if has.any() else None,
            "gates": {name: float(g) for name, g in gates.items()},
            "at_or_above_gate": {name: int((p_first >= g).sum()) for name, g in gates.items()},
        }
    if "candidates_ok" in logs.extras:
        cands = np.asarray(logs.extras["candidates_ok"])[where].astype(bool)  # [n, K]
        rank = np.where(cands.any(1), cands.argmax(1), -1)
        out["first_wrong_oracle_rank"] = {
            **{str(k): int((rank == k).sum()) for k in range(cands.shape[1])},
            "none": int((rank < 0).sum()),
        }
    return out


def family_breakdown(params, model, episodes, logs=None, episode_family=None, names=None) -> dict:
    """Per task family (the episode's first clause): offline accuracies on the held-out
    expert ``episodes`` and, given rollout ``logs``, the success rate, the step of the
    first action error and the subgoal it happens in (where a family's blind spot is).

    ``episode_family(family [E, S]) -> [E]`` ids and ``names`` (id -> name) are the
    suite's (:func:`recapa_jax.suites.household.episode_family`, the default)."""
    episode_family = episode_family or tasks.episode_family
    names = tasks.FAMILIES if names is None else names
    fam = episode_family(np.asarray(episodes.family))
    out = {}
    for f in np.unique(fam[fam >= 0]):  # -1: no family
        sel = np.flatnonzero(fam == f)
        sub = jax.tree.map(lambda x, s=sel: jnp.asarray(np.asarray(x)[s]), episodes)
        acc = {k: float(v) for k, v in offline_accuracies(params, model, sub).items()}
        out[names[int(f)]] = {"held_out_episodes": int(len(sel)), **acc}
    if logs is not None:
        lf = episode_family(np.asarray(logs.family))
        ea = np.asarray(logs.error_action) & np.asarray(logs.valid)
        first = np.where(ea.any(1), ea.argmax(1), -1)
        sg = np.asarray(logs.subgoal)
        for f in np.unique(lf[lf >= 0]):
            sel = lf == f
            d = out.setdefault(names[int(f)], {})
            d["eval_tasks"] = int(sel.sum())
            d["success_rate"] = float(np.asarray(logs.success)[sel].mean())
            err = sel & (first >= 0)
            d["first_error_step_mean"] = float(first[err].mean()) if err.any() else None
            d["first_error_subgoal_counts"] = np.bincount(
                sg[np.flatnonzero(err), first[err]], minlength=int(sg.max()) + 1
            ).tolist()
    return out
