"""ReCAPA as a rollout policy, with the three-tier correction inside.

``make_policy(model, correction)`` returns a :class:`recapa_jax.rollout.Policy` whose
functions take a :class:`PolicyParams` (the model's parameters and the correction's
traced :class:`~recapa_jax.inference.correction.CorrectionKnobs`), so one compiled runner
serves every parameter set and every calibrated threshold of one model shape. Per
environment the carry holds the action-, subgoal- and trajectory-level buffers
(right-aligned windows of each level's observation embedding, computed once per step, and
the executed action), the prompt tokens (nu) and the pooled prompt and subgoal texts
(once per episode), and the believed subgoal. ``act`` appends the step with its action
unknown, ``observe`` writes the executed action; the policy reads only the step's
:class:`recapa_jax.rollout.AgentView` (observation, step, prompt, subgoal texts, the
planner's completion markers).

The subgoal tier scores the subgoal-level window in the mode it was trained in
(``ModelConfig.subgoal_window_mode``): ``"current"`` = ending at step t, a_t unknown (what
the alignment loss trains), ``"previous"`` = ending at t-1 (a mismatch, kept as a variant).

Logged per step (``extras``): ``tier`` (correction.TIER_*), ``rank`` (logit rank of the
executed candidate), ``retries``, ``switched``, ``switch_by_planner``,
``switch_by_similarity``, ``switch_reverted``, ``believed_subgoal``, ``p_top1``, the
alignment scores ``align_action`` (the chosen candidate's predicted subgoal against the
believed one), ``align_subgoal`` (window-subgoal) and ``align_trajectory`` (Sinkhorn
consistency of the chosen candidate), and ``decision_actions`` [3]: the policy's top-1,
the action tier's choice and the final choice (the override ledger labels each), and
``candidates``, ``candidate_scores`` (the action tier's score), ``candidate_logits`` [K]
(the runner labels each candidate: ``candidates_ok``). With ``cycle_period > 0`` the cycle
tier acts last, on a hash of each step's observation and the executed actions.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from recapa_jax.inference import correction as corr
from recapa_jax.inference.correction import CorrectionKnobs
from recapa_jax.models import recapa as rm
from recapa_jax.models.transformer import l2_normalize
from recapa_jax.models.types import Window, append_step, empty_window
from recapa_jax.ot import sinkhorn_divergence
from recapa_jax.rollout import Policy


@struct.dataclass
class PolicyParams:
    """What the ReCAPA policy's functions take as parameters."""

    model: dict
    knobs: CorrectionKnobs


def policy_params(model_params, cc: corr.CorrectionConfig) -> PolicyParams:
    return PolicyParams(model=model_params, knobs=cc.knobs())


@struct.dataclass
class PolicyCarry:
    """Windows hold embeddings: ``obs`` [L, d] is the level's observation embeddings."""

    action_win: Window
    subgoal_win: Window | None  # the last subgoal_window steps (strided view at use)
    traj_win: Window | None
    nu: jax.Array  # [Lp, d] prompt token embeddings
    nu_w: jax.Array  # [Lp]
    sub_text: jax.Array  # [S, d] unit-norm subgoal text embeddings
    prompt_pooled: jax.Array  # [d] the action head's task feature, with sub_pooled
    sub_pooled: jax.Array  # [S, d]
    believed: jax.Array  # [] int32
    switch_count: jax.Array  # [] int32 (subgoal tier confirmation, see subgoal_switch)
    memory: tuple | None = None  # the episode memory's state (models/memory.initial_state)
    # the cycle tier's buffers: observation hashes [2P] and executed actions [2P] by age,
    # and the steps seen [] (correction.cycle_next)
    recent: tuple | None = None


def candidate_trajectory_scores(tokens, weights, nu, nu_w, *, epsilon: float, num_iters: int):
    """The trajectory tier's score of each candidate action at step t.

    tokens [K, Tc, d], weights [K, Tc] (:func:`recapa_jax.models.recapa.
    candidate_trajectory_tokens`: the window once per candidate a_t); nu [Lp, d], nu_w
    [Lp] the prompt tokens. Returns [K]: ``-SinkhornDivergence(mu(candidate), nu)``.
    """
    div = partial(sinkhorn_divergence, epsilon=epsilon, num_iters=num_iters)
    return -jax.vmap(div, in_axes=(0, None, 0, None))(tokens, nu, weights, nu_w)


def window_trajectory_scores(
    params, model, windows: Window, candidates, nu, nu_w, cc, prompt_tokens=None
):
    """:func:`candidate_trajectory_scores` of raw trajectory windows [B, Tc] (calibration,
    probes): candidates [B, K], nu [B, Lp, d], nu_w [B, Lp], prompt_tokens [B, Lp] (read
    by the FiLM grid encoder) -> [B, K]."""
    emb = rm.embed_window(params, model, "trajectory", windows, prompt_tokens)
    tok, tok_w = rm.candidate_trajectory_tokens(params, model, emb, candidates)
    one = partial(
        candidate_trajectory_scores, epsilon=cc.sinkhorn_epsilon, num_iters=cc.sinkhorn_iters
    )
    return jax.vmap(one)(tok, tok_w, nu, nu_w)


class _Static(NamedTuple):
    """What the policy's functions know statically (they change the compiled program)."""

    m: rm.Recapa
    cc: corr.CorrectionConfig
    k: int  # candidates
    has_sub: bool
    has_traj: bool
    can_predict: bool
    forward: bool  # the action tier scores by the forward head (action_score="forward")
    use_action: bool  # the tier is compiled in (traced switches: selected per call)
    use_sub: bool
    use_traj: bool
    cycle: int  # the cycle tier's longest period (0: not compiled in)

    def on(self, flag, static_flag):
        """A tier's switch: traced (a knob) or static."""
        return flag if self.cc.traced_tiers else jnp.bool_(static_flag)


def _static(model, cc: corr.CorrectionConfig) -> _Static:
    m = rm.as_model(model)
    cfg = m.config
    has_sub, has_traj = "subgoal" in cfg.hpcc_levels, "trajectory" in cfg.hpcc_levels
    can_predict = ("action", "subgoal") in cfg.prediction_pairs
    forward = cc.action_score == "forward"
    if forward and not cfg.forward_head:
        raise ValueError(
            'correction.action_score="forward" needs a model with a forward head '
            "(model.forward_head=true, fitted by train.forward_tasks > 0)"
        )
    traced = cc.traced_tiers
    if cc.fixed_subgoal_interval < 0:
        raise ValueError(
            "correction.fixed_subgoal_interval=-1 (from the demonstrations) must be resolved "
            "to a step count before building the policy"
        )
    return _Static(
        m=m,
        cc=cc,
        k=min(cc.top_k, cfg.num_actions),
        has_sub=has_sub,
        has_traj=has_traj,
        can_predict=can_predict,
        forward=forward,
        use_action=(traced or cc.use_action_tier) and (can_predict or forward),
        use_sub=(traced or cc.use_subgoal_tier) and has_sub,
        use_traj=(traced or cc.use_trajectory_tier) and has_traj,
        cycle=cc.cycle_period if traced or cc.use_cycle_tier else 0,
    )


class _Plan(NamedTuple):
    believed: jax.Array  # [] the subgoal the agent now believes it is on
    count: jax.Array  # [] the switch's confirmation count
    by_planner: jax.Array
    by_sim: jax.Array
    reverted: jax.Array
    align_sub: jax.Array  # [] window-subgoal similarity of the believed subgoal


def _plan_position(st: _Static, params, kn, c: PolicyCarry, view, sub_win) -> _Plan:
    """Where are we in the plan? The planner's completion markers (the paper's LLM
    markers) always advance the believed subgoal; the subgoal tier adds the learned
    alignment switch on the subgoal window (``sub_win``: ending at t, a_t unknown)."""
    cc, cfg = st.cc, st.m.config
    if cc.fixed_subgoal_interval > 0:  # open loop: a new subgoal every N steps
        planner_cur = view.t // cc.fixed_subgoal_interval
    else:
        planner_cur = view.marker_subgoal
    planner_cur = jnp.minimum(planner_cur, view.num_subgoals - 1)
    by_planner = planner_cur > c.believed
    believed = jnp.maximum(c.believed, planner_cur).astype(jnp.int32)
    count = c.switch_count
    by_sim = reverted = jnp.bool_(False)
    if not st.has_sub:
        return _Plan(believed, count, by_planner, by_sim, reverted, jnp.float32(0.0))
    # the strided view of the last subgoal_window steps: entries t - j * stride
    stride = cfg.subgoal_stride
    sw = c.subgoal_win if cfg.subgoal_window_mode == "previous" else sub_win
    sw = jax.tree.map(lambda x: x[stride - 1 :: stride], sw)
    sims = c.sub_text @ rm.subgoal_representation_emb(params, st.m, sw)
    sims = jnp.where(sw.valid.any(), sims, 0.0)
    if st.use_sub:
        rule = (kn.switch_threshold, kn.switch_margin, kn.switch_confirm, cc.reversible)
        switch = corr.subgoal_switch(believed, planner_cur, view.num_subgoals, sims, count, *rule)
        b_sw, c_sw, f_sw, r_sw = switch
        sub_on = st.on(kn.use_subgoal_tier, cc.use_subgoal_tier)
        believed = jnp.where(sub_on, b_sw, believed)
        count = jnp.where(sub_on, c_sw, count)
        by_sim, reverted = f_sw & sub_on, r_sw & sub_on
    return _Plan(believed, count, by_planner, by_sim, reverted, sims[believed])


class _Head(NamedTuple):
    """The action head at one step: what it read and its top-K."""

    feature: jax.Array  # [d] the policy feature (the action encoder's or the memory's)
    goal: jax.Array  # [d] the believed subgoal's pooled text
    cands: jax.Array  # [K] the top-K actions by logit
    top_logits: jax.Array  # [K] their logits
    p_top1: jax.Array  # [] the top-1's probability


def _action_head(st: _Static, params, c: PolicyCarry, feature, goal) -> _Head:
    logits = rm.head_logits(params, st.m, feature, c.prompt_pooled, goal)
    top_logits, cands = jax.lax.top_k(logits, st.k)
    return _Head(feature, goal, cands, top_logits, jax.nn.softmax(logits)[cands[0]])


def _choose(st: _Static, params, kn, c, win, traj_win, head: _Head, believed):
    """The action and trajectory tiers (:func:`~recapa_jax.inference.correction.correct`,
    the rule the calibration fits) on the candidates' scores: the similarity of each
    one's predicted subgoal to the believed one (or its forward progress from the
    ``head``'s feature and goal), and -S_eps(mu(candidate), nu).
    -> (index, ref, tier, retries, sim_k [K], scores [K] (0 when the tier is off))."""
    cc, k, cands = st.cc, st.k, head.cands
    sim_k, scores = jnp.zeros(k), jnp.zeros(k)
    if st.forward:
        state = (head.feature, c.prompt_pooled, head.goal)
        sim_k = rm.forward_progress(params, st.m, *state, cands, head.top_logits)
    elif st.can_predict:
        z_hat = rm.candidate_subgoal_predictions(params, st.m, win, cands)  # [K, d]
        sim_k = z_hat @ c.sub_text[believed]
    act_on = st.on(kn.use_action_tier, cc.use_action_tier) & st.use_action
    traj_on = st.on(kn.use_trajectory_tier, cc.use_trajectory_tier) & st.use_traj
    if st.use_traj:
        tok, tok_w = rm.candidate_trajectory_tokens(params, st.m, traj_win, cands)
        eps, iters = cc.sinkhorn_epsilon, cc.sinkhorn_iters
        scores = candidate_trajectory_scores(tok, tok_w, c.nu, c.nu_w, epsilon=eps, num_iters=iters)
        scores = jnp.where(traj_on, scores, 0.0)
    choice = corr.correct(sim_k, scores, head.top_logits, head.p_top1, kn, cc, act_on, traj_on)
    return *choice, sim_k, scores


def _init(st: _Static, pp: PolicyParams, key, view) -> PolicyCarry:
    del key
    params, m, cfg = pp.model, st.m, st.m.config
    d, unknown = cfg.d_model, cfg.unknown_action
    nu, nu_w = rm.prompt_tokens(params, m, view.prompt_tokens)
    sub_pooled = rm.text_pooled(params, m, view.subgoal_tokens)
    p = st.cycle  # the cycle tier's buffers (PolicyCarry.recent): 2 x its longest period
    return PolicyCarry(
        action_win=empty_window(cfg.action_window_len, d, unknown),
        subgoal_win=empty_window(cfg.subgoal_window, d, unknown) if st.has_sub else None,
        traj_win=empty_window(cfg.trajectory_window, d, unknown) if st.has_traj else None,
        nu=nu,
        nu_w=nu_w,
        sub_text=l2_normalize(sub_pooled),
        prompt_pooled=rm.text_pooled(params, m, view.prompt_tokens),
        sub_pooled=sub_pooled,
        believed=jnp.int32(0),
        switch_count=jnp.int32(0),
        memory=rm.memory_initial(m) if cfg.memory != "none" else None,
        recent=(jnp.zeros(2 * p), jnp.full(2 * p, -1, jnp.int32), jnp.int32(0)) if p else None,
    )


def _escape_cycle(st: _Static, kn, c: PolicyCarry, obs, cands, index, tier):
    """The cycle tier: a different action than an exact cycle repeats (-1 from
    :func:`~recapa_jax.inference.correction.cycle_next`: none). -> (index, tier, buffers)."""
    weights = 1.0 + jnp.mod(jnp.arange(obs.size) * 0.6180339887, 1.0)  # each in [1, 2)
    hashes, actions, seen = c.recent
    hashes = jnp.concatenate([(obs.ravel() @ weights)[None], hashes[:-1]])
    nxt = corr.cycle_next(hashes, actions, seen + 1, st.cycle)
    escape = st.on(kn.use_cycle_tier, st.cc.use_cycle_tier) & (cands[index] == nxt)
    index = jnp.where(escape, jnp.where(cands[0] == nxt, 1, 0), index)
    return index, jnp.where(escape, corr.TIER_CYCLE, tier), (hashes, actions, seen + 1)


# the carry's windows and the encoder level each buffers
_WINDOWS = (("action_win", "action"), ("subgoal_win", "subgoal"), ("traj_win", "trajectory"))


def _act(st: _Static, pp: PolicyParams, c: PolicyCarry, view, key):
    del key
    params, kn, m = pp.model, pp.knobs, st.m
    emb = rm.step_embeddings(params, m, view.obs, c.prompt_pooled)  # once per step

    def append(w, level):  # the step with its action unknown (observe writes it)
        return None if w is None else append_step(w, emb[level], m.config.unknown_action)

    wins = {f: append(getattr(c, f), lv) for f, lv in _WINDOWS}
    win = wins["action_win"]
    plan = _plan_position(st, params, kn, c, view, wins["subgoal_win"])
    goal = c.sub_pooled[plan.believed]
    memory = c.memory
    if memory is not None:  # the candidates a_t all share the memory after step t
        memory, feature = rm.memory_step(params, m, memory, emb["action"])
    else:
        feature = rm.policy_feature(params, m, win)
    feature = rm.goal_readout(params, m, feature, view.obs, goal)
    head = _action_head(st, params, c, feature, goal)
    choice = _choose(st, params, kn, c, win, wins["traj_win"], head, plan.believed)
    index, ref, tier, retries, sim_k, scores = choice
    cands, recent = head.cands, c.recent
    if st.cycle:
        index, tier, recent = _escape_cycle(st, kn, c, view.obs, cands, index, tier)
    action = cands[index]
    extras = {
        "tier": tier,
        "rank": index,
        "retries": retries,
        "switched": (plan.believed != c.believed) | plan.by_planner,
        "switch_by_planner": plan.by_planner,
        "switch_by_similarity": plan.by_sim,
        "switch_reverted": plan.reverted,
        "believed_subgoal": plan.believed,
        "p_top1": head.p_top1,
        "align_action": sim_k[index],
        "align_subgoal": plan.align_sub,
        "align_trajectory": scores[index],
        "decision_actions": jnp.stack([cands[0], cands[ref], action]).astype(jnp.int32),
        # the action tier's view of every candidate (its thresholds' fit on rollouts)
        "candidates": cands.astype(jnp.int32),
        "candidate_scores": sim_k,
        "candidate_logits": head.top_logits,
    }
    carry = c.replace(
        **wins, believed=plan.believed, switch_count=plan.count, memory=memory, recent=recent
    )
    return action, carry, extras


def _observe(pp: PolicyParams, c: PolicyCarry, view, executed) -> PolicyCarry:
    """Record the executed action (after any injection) as the step's action in every
    buffer (``act`` appended the step with its action unknown)."""
    del pp, view

    def done(w):
        return None if w is None else w.replace(actions=w.actions.at[-1].set(executed))

    recent = c.recent
    if recent is not None:  # the cycle tier's actions by age
        last = jnp.asarray(executed, jnp.int32)[None]
        recent = (recent[0], jnp.concatenate([last, recent[1][:-1]]), recent[2])
    return c.replace(**{f: done(getattr(c, f)) for f, _ in _WINDOWS}, recent=recent)


def make_policy(model, cc: corr.CorrectionConfig) -> Policy:
    """-> :class:`~recapa_jax.rollout.Policy` of functions of :class:`PolicyParams` (only
    the static part of ``cc`` is used here; its numbers come with the parameters)."""
    st = _static(model, cc)
    return Policy(partial(_init, st), partial(_act, st), _observe)
