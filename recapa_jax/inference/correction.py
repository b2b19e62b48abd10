"""The three-tier inference correction of ReCAPA (paper Section 3.4).

Each tier is a pure function on arrays, tested on constructed inputs;
:func:`recapa_jax.inference.policy.make_policy` composes them for one environment at one
step.

- **Action tier** (:func:`action_tier`): the top-K actions by logit; candidate k is
  accepted if the predicted subgoal representation after appending it is
  similar enough to the current subgoal's text embedding (``sim_k > threshold``).
  If none passes, the threshold is relaxed by ``relax_step`` and retried, up to
  ``retries`` times; after the last retry the highest-logit action is taken.
  The first accepted candidate in logit order wins.
- **Subgoal tier** (:func:`subgoal_switch`): the current subgoal advances when the
  planner's completion criterion says it is done, or when the window's
  alignment with it falls below ``switch_threshold`` while alignment with the
  next one exceeds it by ``switch_margin``.
- **Trajectory tier** (:func:`trajectory_tier`): each candidate (those the action
  tier accepted at its final threshold, all K if none) is appended to the
  trajectory buffer and scored by prompt-trajectory consistency
  ``score = -SinkhornDivergence(mu_traj, nu_prompt)``; the best-scoring
  candidate is chosen (an argmax, not the first above a threshold). If the best
  score is below ``trajectory_threshold``, fall back to the action-level choice
  by combined score ``logit_z + similarity`` (logits standardised over the K).

Decision codes logged per step (``TIER_*``): which rule picked the action.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

TIER_PLAIN, TIER_ACTION, TIER_ACTION_FALLBACK, TIER_TRAJECTORY, TIER_TRAJECTORY_FALLBACK = range(5)
TIER_NAMES = ("plain", "action", "action_fallback", "trajectory", "trajectory_fallback")
TIER_SETTINGS = ("off", "action", "subgoal", "trajectory", "all")


@dataclasses.dataclass(frozen=True)
class CorrectionConfig:
    """Thresholds, K, retries and margins of the correction (static).

    ``use_*`` switch each tier; all off = the plain greedy policy.
    """

    use_action_tier: bool = True
    use_subgoal_tier: bool = True
    use_trajectory_tier: bool = True
    top_k: int = 5
    action_threshold: float = 0.6
    relax_step: float = 0.15
    retries: int = 3
    switch_threshold: float = 0.4
    switch_margin: float = 0.1
    trajectory_threshold: float = -1.5
    sinkhorn_epsilon: float = 0.05
    sinkhorn_iters: int = 30
    # > 0: open-loop subgoal schedule (the HIRO baseline): the believed subgoal
    # advances every ``fixed_subgoal_interval`` steps, ignoring completion markers;
    # -1: the same with the interval derived from the run's demonstrations (the mean
    # expert steps per subgoal), resolved by the pipeline before evaluation
    fixed_subgoal_interval: int = 0

    def __post_init__(self):
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.retries < 0 or self.relax_step < 0:
            raise ValueError(
                f"retries and relax_step must be >= 0, got {self.retries}, {self.relax_step}"
            )
        if self.switch_margin < 0:
            raise ValueError(f"switch_margin must be >= 0, got {self.switch_margin}")
        if self.fixed_subgoal_interval < -1:
            raise ValueError(
                "fixed_subgoal_interval must be >= 0 (steps) or -1 (from the "
                f"demonstrations), got {self.fixed_subgoal_interval}"
            )
        if self.sinkhorn_epsilon <= 0 or self.sinkhorn_iters < 1:
            raise ValueError("sinkhorn_epsilon must be > 0 and sinkhorn_iters >= 1")

    @property
    def any_tier(self) -> bool:
        return self.use_action_tier or self.use_subgoal_tier or self.use_trajectory_tier

    def off(self) -> CorrectionConfig:
        return dataclasses.replace(
            self, use_action_tier=False, use_subgoal_tier=False, use_trajectory_tier=False
        )

    def tiers(self, which: str) -> CorrectionConfig:
        """This config with the tiers named by ``which`` on and the others off: one of
        :data:`TIER_SETTINGS` ("off", "action", "subgoal", "trajectory", "all")."""
        if which not in TIER_SETTINGS:
            raise ValueError(f"unknown tier setting {which!r}; expected one of {TIER_SETTINGS}")
        on = {"action", "subgoal", "trajectory"} if which == "all" else {which}
        return dataclasses.replace(
            self,
            use_action_tier="action" in on,
            use_subgoal_tier="subgoal" in on,
            use_trajectory_tier="trajectory" in on,
        )


def action_tier(logits_k, sim_k, threshold: float, relax_step: float, retries: int):
    """Threshold relaxation over candidates sorted by logit (descending).

    Args:
      logits_k: [K] candidate logits, sorted descending (index 0 = top-1).
      sim_k: [K] similarity of each candidate's predicted subgoal to the current one.
    Returns:
      (index [] int32 into K, accepted [] bool, retries_used [] int32,
       final_pass [K] bool: candidates above the last threshold tried)
    """
    del logits_k
    levels = threshold - relax_step * jnp.arange(retries + 1)  # [R+1]
    passes = sim_k[None, :] > levels[:, None]  # [R+1, K]
    any_pass = passes.any(-1)
    first_level = jnp.argmax(any_pass)  # first retry level with a pass
    accepted = any_pass.any()
    idx = jnp.where(accepted, jnp.argmax(passes[first_level]), 0).astype(jnp.int32)
    retries_used = jnp.where(accepted, first_level, retries).astype(jnp.int32)
    final_pass = jnp.where(accepted, passes[first_level], jnp.zeros_like(sim_k, bool))
    return idx, accepted, retries_used, final_pass


def subgoal_switch(current, num_subgoals, sims, planner_done, threshold: float, margin: float):
    """Advance the current subgoal. sims [S] window-subgoal similarities.

    Returns (new_current [] int32, switched [] bool, by_planner [] bool).
    """
    nxt = jnp.minimum(current + 1, num_subgoals - 1)
    has_next = current + 1 < num_subgoals
    s_cur = sims[current]
    s_next = sims[nxt]
    by_sim = has_next & (s_cur < threshold) & (s_next > s_cur + margin)
    by_planner = has_next & planner_done
    switched = by_sim | by_planner
    return jnp.where(switched, nxt, current).astype(jnp.int32), switched, by_planner & ~by_sim


def trajectory_tier(scores_k, eligible_k, logits_k, sim_k, threshold: float):
    """Argmax of the Sinkhorn consistency score over eligible candidates.

    Args: scores_k, logits_k, sim_k: [K]; eligible_k: [K] bool (all False = all eligible).
    Returns (index [] int32, fell_back [] bool).
    """
    elig = jnp.where(eligible_k.any(), eligible_k, jnp.ones_like(eligible_k))
    masked = jnp.where(elig, scores_k, -jnp.inf)
    best = jnp.argmax(masked).astype(jnp.int32)
    fell_back = masked[best] < threshold
    z = (logits_k - logits_k.mean()) / (logits_k.std() + 1e-6)
    combined = jnp.where(elig, z + sim_k, -jnp.inf)
    fallback = jnp.argmax(combined).astype(jnp.int32)
    return jnp.where(fell_back, fallback, best), fell_back
