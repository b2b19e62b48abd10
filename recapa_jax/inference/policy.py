"""ReCAPA as a rollout policy, with the three-tier correction inside.

``make_policy(params, model, correction, env)`` returns ``(init, act, observe)``
for :func:`recapa_jax.rollout.make_runner`. Per environment the carry holds the
action-, subgoal- and trajectory-level buffers (right-aligned windows of past
state-action steps), the precomputed prompt tokens (nu) and subgoal text
embeddings, and the subgoal the agent believes it is on.

Logged per step (``extras``): ``tier`` (decision code, see correction.TIER_*),
``rank`` (logit rank of the executed candidate), ``retries``, ``switched``,
``switch_by_planner``, ``believed_subgoal``, and the three alignment scores:
``align_action`` (similarity of the chosen candidate's predicted subgoal to the
believed subgoal), ``align_subgoal`` (window-subgoal similarity) and
``align_trajectory`` (Sinkhorn consistency score of the chosen candidate).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from recapa_jax.data.windows import Window, append_step, empty_window
from recapa_jax.envs import progress
from recapa_jax.inference import correction as corr
from recapa_jax.losses.sinkhorn import sinkhorn_divergence
from recapa_jax.models import recapa as rm  # noqa: I001  (before data.windows: import cycle)


@struct.dataclass
class PolicyCarry:
    action_win: Window
    subgoal_win: Window | None
    traj_win: Window | None
    nu: jax.Array  # [Lp, d] prompt token embeddings
    nu_w: jax.Array  # [Lp]
    prompt: jax.Array  # [Lp] prompt token ids
    sub_tokens: jax.Array  # [S, Ls] subgoal token ids
    sub_text: jax.Array  # [S, d]
    num_subgoals: jax.Array
    believed: jax.Array  # [] int32


def make_policy(params, model, cc: corr.CorrectionConfig):
    """-> (init, act, observe) closures over ``params`` (see module docstring)."""
    m = rm.as_model(model)
    cfg = m.config
    has_sub = "subgoal" in cfg.hpcc_levels
    has_traj = "trajectory" in cfg.hpcc_levels
    can_predict = ("action", "subgoal") in cfg.prediction_pairs
    use_action = cc.use_action_tier and can_predict
    use_sub = cc.use_subgoal_tier and has_sub
    use_traj = cc.use_trajectory_tier and has_traj
    unknown = cfg.unknown_action
    k = min(cc.top_k, cfg.num_actions)

    def init(key, state):
        del key
        ws = state.pipeline_state
        task = ws.task
        nu, nu_w = rm.prompt_tokens(params, m, task.prompt_tokens)
        sub_text = rm.subgoal_text_embeddings(params, m, task.subgoal_tokens)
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
            prompt=task.prompt_tokens,
            sub_tokens=task.subgoal_tokens,
            sub_text=sub_text,
            num_subgoals=task.num_subgoals,
            believed=jnp.int32(0),
        )

    def act(c: PolicyCarry, state, key):
        del key
        obs = state.obs
        win = append_step(c.action_win, obs, unknown)

        # --- where are we in the plan? ------------------------------------------
        # The planner's completion markers (the paper's LLM markers) always advance
        # the believed subgoal; the subgoal tier adds the learned alignment switch.
        ws = state.pipeline_state
        if cc.fixed_subgoal_interval > 0:  # open loop: a new subgoal every N steps
            planner_cur = jnp.minimum(ws.t // cc.fixed_subgoal_interval, c.num_subgoals - 1)
        else:
            planner_cur = progress.current_subgoal(ws.task, ws.sg_done)
        planner_cur = jnp.minimum(planner_cur, c.num_subgoals - 1)
        by_planner = planner_cur > c.believed
        believed = jnp.maximum(c.believed, planner_cur).astype(jnp.int32)
        switched = by_planner
        align_sub = jnp.float32(0.0)
        if has_sub:
            z_s = rm.subgoal_representation(params, m, c.subgoal_win)
            sims = c.sub_text @ z_s
            sims = jnp.where(c.subgoal_win.valid.any(), sims, 0.0)
            if use_sub:
                believed, by_sim, _ = corr.subgoal_switch(
                    believed,
                    c.num_subgoals,
                    sims,
                    jnp.bool_(False),
                    cc.switch_threshold,
                    cc.switch_margin,
                )
                switched = switched | by_sim
            align_sub = sims[believed]
        logits = rm.action_logits(params, m, win, c.prompt, c.sub_tokens[believed])
        top_logits, cands = jax.lax.top_k(logits, k)

        # --- action tier --------------------------------------------------------
        if can_predict:
            z_hat = rm.predict_subgoal(params, m, win, cands)  # [K, d]
            sim_k = z_hat @ c.sub_text[believed]
        else:
            sim_k = jnp.zeros(k)
        if use_action:
            a_idx, accepted, retries, final_pass = corr.action_tier(
                top_logits, sim_k, cc.action_threshold, cc.relax_step, cc.retries
            )
            tier = jnp.where(accepted, corr.TIER_ACTION, corr.TIER_ACTION_FALLBACK)
        else:
            a_idx, retries = jnp.int32(0), jnp.int32(0)
            final_pass = jnp.zeros(k, bool)
            tier = jnp.int32(corr.TIER_PLAIN)

        # --- trajectory tier ----------------------------------------------------
        scores = jnp.zeros(k)
        if has_traj:

            def score(a):
                tw = append_step(c.traj_win, obs, a)
                mu, mu_w = rm.trajectory_tokens(params, m, tw)
                return -sinkhorn_divergence(
                    mu, c.nu, mu_w, c.nu_w, epsilon=cc.sinkhorn_epsilon, num_iters=cc.sinkhorn_iters
                )

            if use_traj:
                scores = jax.vmap(score)(cands)
                t_idx, fell_back = corr.trajectory_tier(
                    scores, final_pass, top_logits, sim_k, cc.trajectory_threshold
                )
                a_idx = t_idx
                tier = jnp.where(fell_back, corr.TIER_TRAJECTORY_FALLBACK, corr.TIER_TRAJECTORY)
        action = cands[a_idx]
        align_traj = scores[a_idx] if use_traj else jnp.float32(0.0)
        extras = {
            "tier": jnp.asarray(tier, jnp.int32),
            "rank": a_idx.astype(jnp.int32),
            "retries": jnp.asarray(retries, jnp.int32),
            "switched": switched,
            "switch_by_planner": by_planner,
            "believed_subgoal": believed,
            "align_action": sim_k[a_idx],
            "align_subgoal": align_sub,
            "align_trajectory": align_traj,
        }
        return action, c.replace(believed=believed), extras

    def observe(c: PolicyCarry, state, executed):
        """Record the executed step (after any injection) in every buffer."""
        obs = state.obs
        return c.replace(
            action_win=append_step(c.action_win, obs, executed),
            subgoal_win=append_step(c.subgoal_win, obs, executed) if has_sub else None,
            traj_win=append_step(c.traj_win, obs, executed) if has_traj else None,
        )

    return init, act, observe
