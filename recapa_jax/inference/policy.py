"""ReCAPA as a rollout policy, with the three-tier correction inside.

``make_policy(model, correction)`` returns a :class:`recapa_jax.rollout.Policy` whose
functions take the model parameters as their first argument, so one compiled runner
serves every parameter set of one model shape. Per environment the carry holds the
action-, subgoal- and trajectory-level buffers (right-aligned windows of past
state-action steps), the precomputed prompt tokens (nu) and subgoal text embeddings,
and the subgoal the agent believes it is on. The policy reads only the step's
:class:`recapa_jax.rollout.AgentView` (observation, step index, prompt, subgoal texts,
the planner's completion markers).

The parameters are a :class:`PolicyParams` (the model's parameters and the correction's
traced numbers, :class:`~recapa_jax.inference.correction.CorrectionKnobs`), so calibrated
thresholds of every seed reuse one compiled rollout too.

The subgoal tier scores the subgoal-level window in the mode it was trained in
(``ModelConfig.subgoal_window_mode``): ``"current"`` = the window ending at step t with
o_t and a_t unknown (what the subgoal alignment loss trains), ``"previous"`` = the window
ending at t-1 (trained ending at t: a mismatch, kept as a variant to measure its cost).

Logged per step (``extras``): ``tier`` (decision code, see correction.TIER_*), ``rank``
(logit rank of the executed candidate), ``retries``, ``switched``, ``switch_by_planner``,
``switch_by_similarity``, ``switch_reverted``, ``believed_subgoal``, ``p_top1``, the three
alignment scores: ``align_action`` (similarity of the chosen candidate's predicted
subgoal to the believed subgoal), ``align_subgoal`` (window-subgoal similarity) and
``align_trajectory`` (Sinkhorn consistency score of the chosen candidate), and
``decision_actions`` [3]: the policy's top-1, the action tier's choice and the final
choice (the rollout labels each with the oracle: the override ledger).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from recapa_jax.inference import correction as corr
from recapa_jax.inference.correction import CorrectionKnobs
from recapa_jax.models import recapa as rm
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
    action_win: Window
    subgoal_win: Window | None
    traj_win: Window | None
    nu: jax.Array  # [Lp, d] prompt token embeddings
    nu_w: jax.Array  # [Lp]
    sub_text: jax.Array  # [S, d]
    believed: jax.Array  # [] int32
    switch_count: jax.Array  # [] int32 (subgoal tier confirmation, see subgoal_switch)


def candidate_trajectory_scores(
    params, model, window: Window, candidates, nu, nu_w, *, epsilon: float, num_iters: int
):
    """The trajectory tier's score of each candidate action at step t.

    window: trajectory Window [Tc] whose last entry is step t (its action is replaced by
    each candidate); candidates [K] int32; nu [Lp, d], nu_w [Lp] the prompt tokens.
    Returns [K]: ``-SinkhornDivergence(mu(window with a_t = candidate), nu)``.
    """

    def one(a):
        w = window.replace(actions=window.actions.at[-1].set(a))
        mu, mu_w = rm.trajectory_tokens(params, model, w)
        return -sinkhorn_divergence(mu, nu, mu_w, nu_w, epsilon=epsilon, num_iters=num_iters)

    return jax.vmap(one)(candidates)


def make_policy(model, cc: corr.CorrectionConfig) -> Policy:
    """-> :class:`~recapa_jax.rollout.Policy` of functions of :class:`PolicyParams` (only
    the static part of ``cc`` is used here; its numbers come with the parameters)."""
    m = rm.as_model(model)
    cfg = m.config
    has_sub = "subgoal" in cfg.hpcc_levels
    has_traj = "trajectory" in cfg.hpcc_levels
    can_predict = ("action", "subgoal") in cfg.prediction_pairs
    # which tiers are compiled in; with traced switches each is selected per call
    traced = cc.traced_tiers
    use_action = (traced or cc.use_action_tier) and can_predict
    use_sub = (traced or cc.use_subgoal_tier) and has_sub
    use_traj = (traced or cc.use_trajectory_tier) and has_traj

    def on(flag, static_flag):
        """A tier's switch: traced (a knob) or static."""
        return flag if traced else jnp.bool_(static_flag)

    unknown = cfg.unknown_action
    k = min(cc.top_k, cfg.num_actions)
    if cc.fixed_subgoal_interval < 0:
        raise ValueError(
            "correction.fixed_subgoal_interval=-1 (from the demonstrations) must be resolved "
            "to a step count before building the policy"
        )

    prev_mode = cfg.subgoal_window_mode == "previous"

    def init(pp: PolicyParams, key, view):
        del key
        params = pp.model
        nu, nu_w = rm.prompt_tokens(params, m, view.prompt_tokens)
        sub_text = rm.subgoal_text_embeddings(params, m, view.subgoal_tokens)
        return PolicyCarry(
            action_win=empty_window(cfg.action_window_len, cfg.obs_dim, unknown),
            subgoal_win=empty_window(cfg.subgoal_window_len, cfg.obs_dim, unknown)
            if has_sub
            else None,
            traj_win=empty_window(cfg.trajectory_window, cfg.obs_dim, unknown)
            if has_traj
            else None,
            nu=nu,
            nu_w=nu_w,
            sub_text=sub_text,
            believed=jnp.int32(0),
            switch_count=jnp.int32(0),
        )

    def act(pp: PolicyParams, c: PolicyCarry, view, key):
        del key
        params, kn = pp.model, pp.knobs
        obs = view.obs
        last = view.num_subgoals - 1
        win = append_step(c.action_win, obs, unknown)

        # --- where are we in the plan? ------------------------------------------
        # The planner's completion markers (the paper's LLM markers) always advance
        # the believed subgoal; the subgoal tier adds the learned alignment switch.
        if cc.fixed_subgoal_interval > 0:  # open loop: a new subgoal every N steps
            planner_cur = view.t // cc.fixed_subgoal_interval
        else:
            planner_cur = view.marker_subgoal
        planner_cur = jnp.minimum(planner_cur, last)
        by_planner = planner_cur > c.believed
        believed = jnp.maximum(c.believed, planner_cur).astype(jnp.int32)
        count = c.switch_count
        by_sim = reverted = jnp.bool_(False)
        align_sub = jnp.float32(0.0)
        if has_sub:
            sw = c.subgoal_win if prev_mode else append_step(c.subgoal_win, obs, unknown)
            z_s = rm.subgoal_representation(params, m, sw)
            sims = c.sub_text @ z_s
            sims = jnp.where(sw.valid.any(), sims, 0.0)
            if use_sub:
                b_sw, c_sw, f_sw, r_sw = corr.subgoal_switch(
                    believed,
                    planner_cur,
                    view.num_subgoals,
                    sims,
                    count,
                    kn.switch_threshold,
                    kn.switch_margin,
                    kn.switch_confirm,
                    cc.reversible,
                )
                sub_on = on(kn.use_subgoal_tier, cc.use_subgoal_tier)
                believed = jnp.where(sub_on, b_sw, believed)
                count = jnp.where(sub_on, c_sw, count)
                by_sim, reverted = f_sw & sub_on, r_sw & sub_on
            align_sub = sims[believed]
        switched = (believed != c.believed) | by_planner
        goal_tokens = view.subgoal_tokens[believed]
        logits = rm.action_logits(params, m, win, view.prompt_tokens, goal_tokens)
        top_logits, cands = jax.lax.top_k(logits, k)
        p_top1 = jax.nn.softmax(logits)[cands[0]]

        # --- action tier --------------------------------------------------------
        if can_predict:
            z_hat = rm.predict_subgoal(params, m, win, cands)  # [K, d]
            sim_k = z_hat @ c.sub_text[believed]
        else:
            sim_k = jnp.zeros(k)
        if use_action:
            a_idx, accepted, retries, final_pass = corr.action_tier(
                sim_k,
                kn.action_threshold,
                kn.relax_step,
                cc.retries,
                p_top1,
                kn.action_gate,
                kn.action_margin,
            )
            tier = jnp.where(accepted, corr.TIER_ACTION, corr.TIER_ACTION_FALLBACK)
            act_on = on(kn.use_action_tier, cc.use_action_tier)
            a_idx = jnp.where(act_on, a_idx, 0).astype(jnp.int32)
            retries = jnp.where(act_on, retries, 0)
            final_pass = final_pass & act_on
            tier = jnp.where(act_on, tier, corr.TIER_PLAIN)
        else:
            a_idx, retries = jnp.int32(0), jnp.int32(0)
            final_pass = jnp.zeros(k, bool)
            tier = jnp.int32(corr.TIER_PLAIN)
        action_choice = cands[a_idx]

        # --- trajectory tier ----------------------------------------------------
        scores = jnp.zeros(k)
        if use_traj:
            scores = candidate_trajectory_scores(
                params,
                m,
                append_step(c.traj_win, obs, unknown),
                cands,
                c.nu,
                c.nu_w,
                epsilon=cc.sinkhorn_epsilon,
                num_iters=cc.sinkhorn_iters,
            )
            t_idx, fell_back = corr.trajectory_tier(
                scores,
                final_pass,
                top_logits,
                sim_k,
                kn.trajectory_threshold,
                a_idx,
                p_top1,
                kn.trajectory_gate,
                kn.trajectory_margin,
                cc.trajectory_fallback,
            )
            traj_on = on(kn.use_trajectory_tier, cc.use_trajectory_tier)
            t_tier = jnp.where(fell_back, corr.TIER_TRAJECTORY_FALLBACK, corr.TIER_TRAJECTORY)
            a_idx = jnp.where(traj_on, t_idx, a_idx).astype(jnp.int32)
            tier = jnp.where(traj_on, t_tier, tier)
            scores = jnp.where(traj_on, scores, 0.0)
        action = cands[a_idx]
        align_traj = scores[a_idx] if use_traj else jnp.float32(0.0)
        extras = {
            "tier": jnp.asarray(tier, jnp.int32),
            "rank": a_idx.astype(jnp.int32),
            "retries": jnp.asarray(retries, jnp.int32),
            "switched": switched,
            "switch_by_planner": by_planner,
            "switch_by_similarity": by_sim,
            "switch_reverted": reverted,
            "believed_subgoal": believed,
            "p_top1": p_top1,
            "align_action": sim_k[a_idx],
            "align_subgoal": align_sub,
            "align_trajectory": align_traj,
            "decision_actions": jnp.stack([cands[0], action_choice, action]).astype(jnp.int32),
        }
        return action, c.replace(believed=believed, switch_count=count), extras

    def observe(pp: PolicyParams, c: PolicyCarry, view, executed):
        """Record the executed step (after any injection) in every buffer."""
        del pp
        obs = view.obs
        return c.replace(
            action_win=append_step(c.action_win, obs, executed),
            subgoal_win=append_step(c.subgoal_win, obs, executed) if has_sub else None,
            traj_win=append_step(c.traj_win, obs, executed) if has_traj else None,
        )

    return Policy(init, act, observe)
