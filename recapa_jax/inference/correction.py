"""The three-tier inference correction of ReCAPA (paper Section 3.4), with calibrated,
gated overrides.

Each tier is a pure function on arrays, tested on constructed inputs;
:func:`recapa_jax.inference.policy.make_policy` composes them for one environment at one
step. Every rule keeps the paper's shape; its numbers (:class:`CorrectionKnobs`) are
traced, fitted per run on a calibration split (:mod:`recapa_jax.calibration`), and two
safeguards the paper does not have are part of every rule, off by default (the paper's
rule is ``gate = inf, margin = -inf, confirm = 1``): a tier may replace the policy's
top-1 only when the top-1's probability is below ``gate``, and a candidate must beat the
top-1's own score by ``margin``, not just pass an absolute threshold.

- **Action tier** (:func:`action_tier`): candidate k of the top-K (by logit) is accepted
  if its predicted subgoal representation is similar enough to the current subgoal's
  text (or, with ``action_score="forward"``, its predicted progress is high enough:
  ``sim_k > threshold``; for k > 0 also ``sim_k - sim_0 > margin``, ``p_top1 <
  gate``); the first accepted in logit order wins. If none passes, the threshold is
  relaxed by ``relax_step`` up to ``retries`` times, then the top-1 is taken.
- **Subgoal tier** (:func:`subgoal_switch`): the believed subgoal advances when the
  window's alignment with it is below ``switch_threshold`` and alignment with the next
  exceeds it by ``switch_margin``, for ``switch_confirm`` consecutive steps. The
  planner's completion markers are a floor the belief never goes below; with
  ``reversible`` a belief ahead of the markers (a similarity switch, or a subgoal the
  markers fell back from after it was undone) steps back when the previous subgoal
  aligns better again by the margin (for ``switch_confirm`` steps). The switch check
  turns off the forward switch only (``switch_threshold = -inf``): steps back stay on.
- **Trajectory tier** (:func:`trajectory_tier`): each of the K candidates (all, as in the
  paper) is appended to the trajectory buffer and scored ``-SinkhornDivergence(mu_traj,
  nu_prompt)``; the best (an argmax) is chosen when its score is at least
  ``trajectory_threshold``, beats the action tier's choice by ``trajectory_margin`` and
  ``p_top1 < trajectory_gate``; otherwise the action-level choice: the paper's combined
  ``logit_z + similarity`` (logits standardised over the K), or the action tier's pick
  (``trajectory_fallback="action_tier"``).
- **Cycle tier** (beyond the paper; :func:`cycle_next`, on when ``cycle_period > 0``):
  when the last p observations and executed actions (p <= ``cycle_period``) repeat the p
  before them, a greedy policy in a deterministic environment would repeat them until
  the step limit; the chosen action is then replaced by the best-ranked candidate that
  differs from the one the cycle repeats. It reads only what the agent has seen.

:func:`correct` composes the action and trajectory tiers at one step; the rollout runs it
per environment and the calibration simulates it per step and setting, so the rule that
is fitted is the rule that runs. ``TIER_*``: the decision codes logged per step.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
from flax import struct

TIER_PLAIN, TIER_ACTION, TIER_ACTION_FALLBACK, TIER_TRAJECTORY, TIER_TRAJECTORY_FALLBACK = range(5)
TIER_CYCLE = 5
TIER_NAMES = ("plain", "action", "action_fallback", "trajectory", "trajectory_fallback", "cycle")
TIER_SETTINGS = ("off", "action", "subgoal", "trajectory", "all")
FALLBACKS = ("combined", "action_tier")
# what the action tier scores each candidate by: the paper's similarity of its predicted
# subgoal representation to the current subgoal's text, or (beyond the paper) the forward
# head's predicted progress (ModelConfig.forward_head, fitted on executed counterfactuals)
ACTION_SCORES = ("subgoal", "forward")
# CorrectionConfig.fixed_subgoal_interval's "HIRO's interval, from the run's
# demonstrations" (the mean expert steps per subgoal), resolved by the pipeline
HIRO_FROM_DATA = -1


@struct.dataclass
class CorrectionKnobs:
    """The correction's numbers as traced scalars (one compiled rollout serves every
    calibrated value; with ``traced_tiers`` also which tiers run). Field meanings:
    :class:`CorrectionConfig`."""

    use_action_tier: bool
    use_subgoal_tier: bool
    use_trajectory_tier: bool
    use_cycle_tier: bool
    action_threshold: float
    relax_step: float
    action_gate: float
    action_margin: float
    switch_threshold: float
    switch_margin: float
    switch_confirm: int
    trajectory_threshold: float
    trajectory_gate: float
    trajectory_margin: float


# the numeric fields that are traced (CorrectionKnobs); the rest shape the program
KNOB_FIELDS = tuple(f.name for f in dataclasses.fields(CorrectionKnobs))


@dataclasses.dataclass(frozen=True)
class CorrectionConfig:
    """Which tiers run, their static sizes, and their numbers (see the module docstring).

    ``use_*`` switch each tier; all off = the plain greedy policy. The defaults of the
    numbers are the paper's hand-set values with the gates and margins off; the main job
    replaces them by calibrated ones (``calibrate``, see
    :func:`recapa_jax.calibration.calibrate`) and records the fitted values in
    the run's config.
    """

    use_action_tier: bool = True
    use_subgoal_tier: bool = True
    use_trajectory_tier: bool = True
    # the cycle tier (beyond the paper) runs when cycle_period > 0 (the longest period it
    # watches for; its buffers hold 2 x cycle_period steps) and use_cycle_tier
    use_cycle_tier: bool = True
    cycle_period: int = 0
    # the tier switches are traced too: one compiled rollout serves the plain policy,
    # each tier alone and all tiers (every tier is computed, its result selected); False
    # compiles only the tiers that are on (what the throughput benchmarks time)
    traced_tiers: bool = True
    top_k: int = 5
    retries: int = 3
    # action tier (ACTION_SCORES)
    action_score: str = "subgoal"
    action_threshold: float = 0.6
    relax_step: float = 0.15
    action_gate: float = math.inf
    action_margin: float = -math.inf
    # subgoal tier
    switch_threshold: float = 0.4
    switch_margin: float = 0.1
    switch_confirm: int = 1
    reversible: bool = True
    # trajectory tier
    trajectory_threshold: float = -1.5
    trajectory_gate: float = math.inf
    trajectory_margin: float = -math.inf
    trajectory_fallback: str = "combined"
    sinkhorn_epsilon: float = 0.05
    sinkhorn_iters: int = 30
    # fit the numbers on the calibration split before evaluation (the main job)
    calibrate: bool = True
    calibration_target: float = 0.01
    # then keep a fitted similarity switch only if it helps on the policy's own rollouts
    # of the calibration tasks under each regime's markers (see
    # :func:`recapa_jax.calibration.fit_switch_on_rollouts`)
    switch_rollout_check: bool = True
    # and keep the fitted override tiers only if their overrides fix significantly more
    # than they break on those rollouts, within the budget (else their gates go to 0;
    # :func:`recapa_jax.calibration.fit_overrides_on_rollouts`)
    override_rollout_check: bool = True
    # beyond the paper: before that check, refit the action tier's numbers per regime on
    # the plain policy's own rollouts of the calibration tasks, judged by the oracle
    # (:func:`recapa_jax.calibration.fit_action_on_rollouts`) instead of expert steps
    action_fit_on_rollouts: bool = False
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
        if self.cycle_period < 0 or (self.cycle_period and self.top_k < 2):
            raise ValueError(
                f"cycle_period must be >= 0 and, when > 0, top_k >= 2 (an alternative to "
                f"take), got {self.cycle_period}, top_k={self.top_k}"
            )
        if self.switch_margin < 0:
            raise ValueError(f"switch_margin must be >= 0, got {self.switch_margin}")
        if self.switch_confirm < 1:
            raise ValueError(f"switch_confirm must be >= 1, got {self.switch_confirm}")
        if self.action_gate < 0 or self.trajectory_gate < 0:
            raise ValueError(
                f"action_gate and trajectory_gate must be >= 0 (inf = no gate, 0 = the tier "
                f"never overrides), got {self.action_gate}, {self.trajectory_gate}"
            )
        if self.action_score not in ACTION_SCORES:
            raise ValueError(
                f"action_score must be one of {ACTION_SCORES}, got {self.action_score!r}"
            )
        if self.trajectory_fallback not in FALLBACKS:
            raise ValueError(
                f"trajectory_fallback must be one of {FALLBACKS}, got {self.trajectory_fallback!r}"
            )
        if not 0 < self.calibration_target < 1:
            raise ValueError(f"calibration_target must be in (0, 1), got {self.calibration_target}")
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
        return self.tiers("off")

    def tiers(self, which: str) -> CorrectionConfig:
        """This config with the tiers named by ``which`` on and the others off: one of
        :data:`TIER_SETTINGS` ("off", "action", "subgoal", "trajectory", "all")."""
        if which not in TIER_SETTINGS:
            raise ValueError(f"unknown tier setting {which!r}; expected one of {TIER_SETTINGS}")
        tiers = ("action", "subgoal", "trajectory", "cycle")
        on = tiers if which == "all" else (which,)
        return dataclasses.replace(self, **{f"use_{t}_tier": t in on for t in tiers})

    def knobs(self) -> CorrectionKnobs:
        """The numbers (and tier switches) as traced scalars."""

        def arr(f, v):
            if f.startswith("use_"):
                return jnp.asarray(v, bool)
            return jnp.asarray(v, jnp.int32 if f == "switch_confirm" else jnp.float32)

        return CorrectionKnobs(**{f: arr(f, getattr(self, f)) for f in KNOB_FIELDS})

    def structure(self) -> CorrectionConfig:
        """This config with every traced value at its default (tier switches on when they
        are traced): equal for configs that compile to the same program (the rollout
        cache key)."""
        base = CorrectionConfig()
        fields = [f for f in KNOB_FIELDS if self.traced_tiers or not f.startswith("use_")]
        return dataclasses.replace(self, **{f: getattr(base, f) for f in fields})


def action_tier(
    sim_k, threshold, relax_step, retries: int, p_top1=0.0, gate=jnp.inf, margin=-jnp.inf
):
    """Threshold relaxation over candidates sorted by logit (descending).

    Args:
      sim_k: [K] similarity of each candidate's predicted subgoal to the current one
        (index 0 = the policy's top-1).
      threshold, relax_step: the first level and its decrement per retry ([] each).
      retries: static number of relaxations.
      p_top1, gate, margin: candidates k > 0 also need ``p_top1 < gate`` and
        ``sim_k - sim_0 > margin`` (the paper's rule: gate inf, margin -inf).
    Returns:
      (index [] int32 into K, accepted [] bool, retries_used [] int32)
    """
    k = sim_k.shape[0]
    levels = threshold - relax_step * jnp.arange(retries + 1)  # [R+1]
    may_override = (p_top1 < gate) & (sim_k - sim_k[0] > margin)
    allowed = jnp.where(jnp.arange(k) == 0, True, may_override)  # [K]
    passes = (sim_k[None, :] > levels[:, None]) & allowed[None, :]  # [R+1, K]
    any_pass = passes.any(-1)
    first_level = jnp.argmax(any_pass)  # first retry level with a pass
    accepted = any_pass.any()
    idx = jnp.where(accepted, jnp.argmax(passes[first_level]), 0).astype(jnp.int32)
    retries_used = jnp.where(accepted, first_level, retries).astype(jnp.int32)
    return idx, accepted, retries_used


def subgoal_switch(
    current,
    floor,
    num_subgoals,
    sims,
    count,
    threshold,
    margin,
    confirm=1,
    reversible: bool = False,
):
    """One step of the believed subgoal.

    Args:
      current: [] int32 believed subgoal before this step.
      floor: [] int32 the planner's markers (the first subgoal not reported complete,
        capped at the last): the belief never goes below it.
      num_subgoals: [] int32; sims: [S] window-subgoal similarities.
      count: [] int32 consecutive steps the pending switch condition held (signed:
        > 0 forward, < 0 backward).
      threshold, margin, confirm: the switch rule (see the module docstring).
      reversible: static; allow undoing a similarity switch that ran ahead of the floor.
    Returns:
      (new current [] int32, new count [] int32, by_similarity [] bool: a forward
       switch by similarity this step, reverted [] bool: a backward switch this step)
    """
    last = num_subgoals - 1
    cur = jnp.maximum(current, floor)
    nxt = jnp.minimum(cur + 1, last)
    prv = jnp.maximum(cur - 1, 0)
    fwd = (cur < last) & (sims[cur] < threshold) & (sims[nxt] > sims[cur] + margin)
    back = jnp.bool_(False)
    if reversible:
        back = (cur > floor) & (sims[prv] > sims[cur] + margin)
    count = jnp.where(fwd, jnp.maximum(count, 0) + 1, jnp.where(back, jnp.minimum(count, 0) - 1, 0))
    go_fwd = fwd & (count >= confirm)
    go_back = back & (-count >= confirm)
    new = jnp.where(go_fwd, nxt, jnp.where(go_back, prv, cur))
    count = jnp.where(go_fwd | go_back, 0, count)
    return new.astype(jnp.int32), count.astype(jnp.int32), go_fwd, go_back


def trajectory_tier(
    scores_k,
    logits_k,
    sim_k,
    threshold,
    ref=0,
    p_top1=0.0,
    gate=jnp.inf,
    margin=-jnp.inf,
    fallback: str = "combined",
):
    """Argmax of the Sinkhorn consistency score over the K candidates.

    Args: scores_k, logits_k, sim_k: [K]; threshold: the paper's absolute fallback
      threshold; ref: [] int32 the action tier's choice; p_top1, gate, margin: the
      override also needs ``p_top1 < gate`` and ``score_best - score_ref > margin``;
      fallback (static): "combined" (the paper's logit_z + similarity argmax) or
      "action_tier" (``ref``).
    Returns (index [] int32, fell_back [] bool).
    """
    best = jnp.argmax(scores_k).astype(jnp.int32)
    take = (scores_k[best] >= threshold) & (p_top1 < gate)
    take = take & (scores_k[best] - scores_k[ref] > margin)
    if fallback == "combined":
        z = (logits_k - logits_k.mean()) / (logits_k.std() + 1e-6)
        other = jnp.argmax(z + sim_k).astype(jnp.int32)
    else:
        other = jnp.asarray(ref, jnp.int32)
    return jnp.where(take, best, other), ~take


def correct(sim_k, scores_k, logits_k, p_top1, kn: CorrectionKnobs, cc, act_on, traj_on):
    """The action tier, then the trajectory tier against its choice, at one step.

    Args: sim_k, scores_k, logits_k: [K] the candidates' scores (:func:`action_tier`,
      :func:`trajectory_tier`); p_top1: []; kn: the numbers; cc: the static part (a
      :class:`CorrectionConfig`: ``retries``, ``trajectory_fallback``); act_on, traj_on:
      [] bool, the tier switches (a tier switched off passes its input's choice on).
    Returns (index [] int32: the choice, ref [] int32: the action tier's choice, tier []
      int32: the decision code, retries [] int32).
    """
    thr, gate, margin = kn.action_threshold, kn.action_gate, kn.action_margin
    a_idx, accepted, retries = action_tier(
        sim_k, thr, kn.relax_step, cc.retries, p_top1, gate, margin
    )
    ref = jnp.where(act_on, a_idx, 0).astype(jnp.int32)
    tier = jnp.where(act_on, jnp.where(accepted, TIER_ACTION, TIER_ACTION_FALLBACK), TIER_PLAIN)
    thr, gate, margin = kn.trajectory_threshold, kn.trajectory_gate, kn.trajectory_margin
    t_idx, fell_back = trajectory_tier(
        scores_k, logits_k, sim_k, thr, ref, p_top1, gate, margin, cc.trajectory_fallback
    )
    t_tier = jnp.where(fell_back, TIER_TRAJECTORY_FALLBACK, TIER_TRAJECTORY)
    index = jnp.where(traj_on, t_idx, ref).astype(jnp.int32)
    tier = jnp.where(traj_on, t_tier, tier).astype(jnp.int32)
    return index, ref, tier, jnp.where(act_on, retries, 0).astype(jnp.int32)


def cycle_next(obs_hash, actions, seen, longest: int):
    """The action an exact cycle of the agent's own steps repeats next, or -1.

    obs_hash [2P] by age (0 = this step's observation), actions [2P] by age (0 = the
    action executed at the previous step), seen [] the steps seen (this one included),
    longest = P. A cycle of period p <= P: the last p observations and actions equal the
    p before them (2p + 1 steps seen). -> the action taken p steps ago for the smallest
    such p (the one the cycle takes now), or -1."""
    age = jnp.arange(longest)[None, :]
    p = jnp.arange(1, longest + 1)[:, None]
    same = (obs_hash[age] == obs_hash[age + p]) & (actions[age] == actions[age + p])
    cycle = (same | (age >= p)).all(1) & (seen >= 2 * p[:, 0] + 1)  # [P]
    return jnp.where(cycle.any(), actions[jnp.argmax(cycle)], -1)
