"""Vectorised episodes: one jitted ``lax.scan`` over steps of a ``vmap`` over envs.

A :class:`Policy` is a triple of pure functions of the policy's parameters::

    init(params, key, view) -> carry                        # per environment
    act(params, carry, view, key) -> (action, carry, extras)
    observe(params, carry, view, executed) -> carry         # optional: sees the executed
                                                            # action (after injection)

``view`` is the step's :class:`AgentView` (what an agent may see, never the simulator
state); a privileged policy (the oracle, a scripted test policy) sets ``privileged=True``
and gets the environment state; a plain ``(init(key, state), act(carry, state, key)[,
observe])`` tuple is such a policy without parameters. ``extras``: per-step arrays the
policy wants logged (the correction's decisions).

The parameters and the :class:`Perturbation` are arguments of the compiled runner
(:func:`make_runner`), so one compilation serves every checkpoint, seed, variant and
regime of one model shape. Per-step keys are ``fold_in(key, t)``: the same seeds and
policy give the same logs.

With a 1-D device ``mesh`` the env axis N of the keys and of every log leaf is split over
its devices and the parameters replicated. Episodes are independent (no collective), so
each device's block is bitwise the one-device runner's for those keys; against one unsplit
batch a few floats may differ by an ulp (XLA's CPU code depends on the batch size)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import progress, taxonomy
from recapa_jax.tracing import count_traces


@struct.dataclass
class AgentView:
    """What an agent sees at one step (unbatched shapes; a leading [N] under vmap).

    - ``obs``            [O] float32  the observation before the step's action
    - ``t``              []  int32    step index in the episode
    - ``prompt_tokens``  [Lp] int32   the task prompt (0 = pad)
    - ``subgoal_tokens`` [S, Ls] int32  the planner's subgoal texts
    - ``num_subgoals``   []  int32
    - ``marker_subgoal`` []  int32    the planner's current subgoal by its completion
      markers (the first subgoal not reported complete; ``num_subgoals`` when all are)
    """

    obs: jax.Array
    t: jax.Array
    prompt_tokens: jax.Array
    subgoal_tokens: jax.Array
    num_subgoals: jax.Array
    marker_subgoal: jax.Array


def household_view(state, reported=None) -> AgentView:
    """The :class:`AgentView` of a household-suite state; ``reported`` [S] are the
    completion markers shown (default: exact, the state's true completions)."""
    ws = state.pipeline_state
    task = ws.task
    markers = ws.sg_done if reported is None else reported
    return AgentView(
        obs=state.obs,
        t=jnp.asarray(ws.t, jnp.int32),
        prompt_tokens=task.prompt_tokens,
        subgoal_tokens=task.subgoal_tokens,
        num_subgoals=jnp.asarray(task.num_subgoals, jnp.int32),
        marker_subgoal=progress.current_subgoal(task, markers),
    )


class Policy(NamedTuple):
    """A rollout policy (see the module docstring)."""

    init: Callable
    act: Callable
    observe: Callable | None = None
    privileged: bool = False


def as_policy(policy) -> Policy:
    """A :class:`Policy`, or a plain ``(init, act[, observe])`` tuple of functions of the
    environment state without parameters, as a :class:`Policy`."""
    if isinstance(policy, Policy):
        return policy
    init, act = policy[0], policy[1]
    observe = policy[2] if len(policy) > 2 else None
    return Policy(
        init=lambda params, key, state: init(key, state),
        act=lambda params, carry, state, key: act(carry, state, key),
        observe=None if observe is None else (lambda p, c, s, a: observe(c, s, a)),
        privileged=True,
    )


@struct.dataclass
class StepLogs:
    """Per-step and per-episode logs. Shapes: N envs, T steps, O obs, S subgoals.

    Per step [N, T]: ``obs`` [N, T, O] (before the action), ``action`` (the policy's
    choice), ``executed`` (after injection), ``injected``, ``valid`` (the step
    happened: the episode had not ended), ``error_action``, ``error_subgoal``,
    ``action_ok``, ``oracle_action``, ``subgoal`` (the true current subgoal),
    ``marker_subgoal`` (the subgoal the planner's markers showed the agent), ``extras``
    (dict of [N, T, ...]).
    Per episode [N]: ``success``, ``length``, ``num_subgoals``, ``failure_tag``,
    ``flags`` [N, 5], ``prompt_tokens`` [N, Lp], ``subgoal_tokens`` [N, S, Ls],
    ``family`` [N, S], ``subgoal_done`` [N, S], ``template`` [N, S].
    """

    obs: jax.Array
    action: jax.Array
    executed: jax.Array
    injected: jax.Array
    valid: jax.Array
    error_action: jax.Array
    error_subgoal: jax.Array
    action_ok: jax.Array
    oracle_action: jax.Array
    subgoal: jax.Array
    marker_subgoal: jax.Array
    extras: dict
    success: jax.Array
    length: jax.Array
    num_subgoals: jax.Array
    failure_tag: jax.Array
    flags: jax.Array
    prompt_tokens: jax.Array
    subgoal_tokens: jax.Array
    family: jax.Array
    subgoal_done: jax.Array
    template: jax.Array


@struct.dataclass
class Perturbation:
    """How an evaluation is perturbed: traced numbers, so one compiled runner serves
    every regime (clean, error injection, degraded completion markers).

    - ``inject_prob``: per-step probability of replacing the executed action by a
      uniformly drawn action the oracle does not accept there (marked ``injected``);
      ``inject_step`` >= 0 forces one such error at that step (-1 = never).
    - ``marker_drop``, ``marker_delay``: each time a subgoal completes, the planner's
      completion marker (what the agent sees as ``AgentView.marker_subgoal``) is, with
      these probabilities, never reported or reported ``marker_delay_steps`` steps late;
      otherwise at once. (The paper's premise: an imperfect LLM planner.) A subgoal that
      is undone clears its marker.
    - ``slip_window`` >= 1: exactly one *slip* per episode, a wrong action that changes
      the world (a state-changing action the oracle does not accept: the household env's
      ``state_changing_actions``, BabyAI's ``state_changing`` view field), forced at a
      step drawn uniformly from 1..``slip_window``, or at the first later step where such
      an action exists (marked ``injected``; 0 = never). The draw is the episode's own:
      every arm of a comparison slips at the same step of the same task.
    """

    inject_prob: float = 0.0
    inject_step: int = -1
    marker_drop: float = 0.0
    marker_delay: float = 0.0
    marker_delay_steps: int = 0
    slip_window: int = 0

    def validate(self) -> Perturbation:
        """Raise ValueError on a value out of range (host-side, concrete values)."""
        p = {k: float(getattr(self, k)) for k in ("inject_prob", "marker_drop", "marker_delay")}
        for k, v in p.items():
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{k} must be in [0, 1], got {v}")
        if p["marker_drop"] + p["marker_delay"] > 1.0:
            raise ValueError("marker_drop + marker_delay must be <= 1")
        if int(self.inject_step) < -1 or int(self.marker_delay_steps) < 0:
            raise ValueError("inject_step must be >= -1 and marker_delay_steps >= 0")
        if int(self.slip_window) < 0:
            raise ValueError(f"slip_window must be >= 0 (0 = no slip), got {self.slip_window}")
        return self

    def as_arrays(self) -> Perturbation:
        return Perturbation(
            inject_prob=jnp.float32(self.inject_prob),
            inject_step=jnp.int32(self.inject_step),
            marker_drop=jnp.float32(self.marker_drop),
            marker_delay=jnp.float32(self.marker_delay),
            marker_delay_steps=jnp.int32(self.marker_delay_steps),
            slip_window=jnp.int32(self.slip_window),
        )


# a stream of its own: the slip's draws leave every other draw of the episode as it was
_SLIP_STREAM = 0x511


def forced_slip(pert: Perturbation, episode_key, step_key, t, slipped, running, candidates):
    """The episode's one slip (:class:`Perturbation`, ``slip_window``) at step ``t``.

    ``candidates`` [A] bool are the wrong, state-changing actions of this state;
    ``slipped`` whether the episode has slipped already. -> (slip [] bool, action []
    int32: a uniform draw among the candidates, from ``step_key``). The slip is due from
    a step drawn from ``episode_key`` alone (uniform in 1..slip_window), so it is the
    same for every policy rolled out on the task."""
    window = jnp.maximum(pert.slip_window, 1)
    due = jax.random.randint(jax.random.fold_in(episode_key, _SLIP_STREAM), (), 1, window + 1)
    slip = (pert.slip_window > 0) & (t >= due) & ~slipped & running & candidates.any()
    return slip, uniform_among(candidates, jax.random.fold_in(step_key, _SLIP_STREAM))


def uniform_among(mask, key):
    """A uniform draw [] int32 among the True entries of ``mask`` [A] (any when none is)."""
    p = jnp.where(mask.any(), mask.astype(jnp.float32), 1.0)
    return jax.random.choice(key, mask.shape[-1], p=p / p.sum()).astype(jnp.int32)


_NO_REPORT, _DROPPED = -1, -2


def update_markers(reported, due, done, t, key, pert: Perturbation):
    """The planner's completion markers after step t.

    reported [S] bool (markers shown so far), due [S] int32 (step a delayed marker lands;
    -1 none pending, -2 dropped), done [S] bool (true completions after the step).
    Returns (reported, due).
    """
    fresh = done & ~reported & (due == _NO_REPORT)
    u = jax.random.uniform(key, done.shape)
    drop = fresh & (u < pert.marker_drop)
    delay = fresh & ~drop & (u < pert.marker_drop + pert.marker_delay)
    now = fresh & ~drop & ~delay
    due = jnp.where(drop, _DROPPED, jnp.where(delay, t + 1 + pert.marker_delay_steps, due))
    landed = (due >= 0) & (due <= t + 1)
    reported = (reported | now | landed) & done
    due = jnp.where(~done, _NO_REPORT, jnp.where(landed, _NO_REPORT, due))
    return reported, due.astype(jnp.int32)


def oracle_policy(env) -> Policy:
    """The expert as a (privileged) policy, for demonstrations."""

    def act(params, carry, state, key):
        del params, key
        a, _, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
        return a, carry, {}

    return Policy(lambda params, key, state: (), act, privileged=True)


def random_policy(env) -> Policy:
    """Uniform random actions (for calibration of the task difficulty)."""

    def act(params, carry, view, key):
        del params, view
        return jax.random.randint(key, (), 0, env.num_actions), carry, {}

    return Policy(lambda params, key, view: (), act)


def label_decisions(extras, acceptable):
    """A policy's ``extras`` with the oracle's verdict (``acceptable`` [A]) on its logged
    ``decision_actions`` and ``candidates``: ``decision_ok``, ``candidates_ok``."""
    if isinstance(extras, dict) and "decision_actions" in extras:
        extras = {**extras, "decision_ok": acceptable[extras["decision_actions"]]}
        if "candidates" in extras:
            extras["candidates_ok"] = acceptable[extras["candidates"]]
    return extras


def _step(env, pol: Policy, view_fn, params, pert, key, k_steps, c, t):
    """One step of :func:`_episode_fn`'s scan (``c``: state, carry, markers shown, their
    due steps, slipped) -> (c, the step's log)."""
    state, carry, reported, due, slipped = c
    k = jax.random.fold_in(k_steps, t)
    k_act, k_inj, k_wrong = jax.random.split(k, 3)
    agent = view_fn(state, reported)
    view = state if pol.privileged else agent
    _, acceptable, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
    action, carry, extras = pol.act(params, carry, view, k_act)
    action = jnp.asarray(action, jnp.int32)
    valid = state.done < 0.5  # the step happens: the episode has not ended
    inject = (jax.random.uniform(k_inj) < pert.inject_prob) | (t == pert.inject_step)
    inject = inject & valid
    executed = jnp.where(inject, uniform_among(~acceptable, k_wrong), action)
    # (the candidates cost a plan per action: computed only in a slip regime)
    candidates = jax.lax.cond(
        pert.slip_window > 0,
        lambda: env.state_changing_actions(state) & ~acceptable,
        lambda: jnp.zeros_like(acceptable),
    )
    slip, slip_action = forced_slip(pert, key, k, t, slipped, valid, candidates)
    executed = jnp.where(slip, slip_action, executed)
    new_state = env.step(state, executed)
    carry = pol.observe(params, carry, view, executed) if pol.observe else carry
    completed = new_state.pipeline_state.sg_done
    reported, due = update_markers(reported, due, completed, t, jax.random.fold_in(k, 7), pert)
    info = new_state.info
    log = dict(
        obs=state.obs,
        action=action,
        executed=executed,
        injected=inject | slip,
        valid=valid,
        **{f: info[f] & valid for f in ("error_action", "error_subgoal", "action_ok")},
        oracle_action=info["oracle_action"],
        subgoal=info["subgoal"],
        marker_subgoal=agent.marker_subgoal,
        extras=label_decisions(extras, acceptable),
    )
    return (new_state, carry, reported, due, slipped | slip), log


def _episode_fn(env, pol: Policy, num_steps: int, view_fn: Callable[..., AgentView]):
    """``one_episode(params, perturbation, key) -> StepLogs`` (unbatched) of
    :func:`make_runner`."""

    def one_episode(params, pert, key):
        k_reset, k_init, k_steps = jax.random.split(key, 3)
        state = env.reset(k_reset)
        reported = state.pipeline_state.sg_done
        due = jnp.full(reported.shape, _NO_REPORT, jnp.int32)
        carry = pol.init(params, k_init, state if pol.privileged else view_fn(state, reported))
        init = (state, carry, reported, due, jnp.bool_(False))
        body = partial(_step, env, pol, view_fn, params, pert, key, k_steps)
        (final, *_), logs = jax.lax.scan(body, init, jnp.arange(num_steps))
        ws = final.pipeline_state
        task = ws.task
        return StepLogs(
            **logs,
            success=ws.success,
            length=ws.t,
            num_subgoals=task.num_subgoals,
            failure_tag=taxonomy.primary_tag(ws.success, ws.flags, ws.flag_step),
            flags=ws.flags,
            prompt_tokens=task.prompt_tokens,
            subgoal_tokens=task.subgoal_tokens,
            family=task.family,
            subgoal_done=ws.sg_done,
            template=task.template,
        )

    return one_episode


def make_runner(
    env,
    policy,
    num_steps: int,
    perturbation: Perturbation = Perturbation(),
    mesh: Mesh | None = None,
    view_fn: Callable[..., AgentView] = household_view,
    max_traces: int = 1,
):
    """A jitted ``run(keys [N, 2], params=None, perturbation=None) -> StepLogs``.

    ``perturbation`` here is ``run``'s default; more than ``max_traces`` traces raise
    :class:`~recapa_jax.tracing.RetraceError` (``run.trace_count()``). ``view_fn(state,
    reported)`` builds the :class:`AgentView`. A policy whose ``extras`` hold
    ``decision_actions`` [P] gets ``extras["decision_ok"]`` [P] (the oracle accepts each:
    the override ledger). With ``mesh``, N must be a multiple of its device count.
    """
    pol = as_policy(policy)
    default_pert = perturbation.validate().as_arrays()
    one_episode = _episode_fn(env, pol, num_steps, view_fn)
    batched = count_traces(jax.vmap(one_episode, in_axes=(None, None, 0)), max_traces, "rollout")
    jitted = jax.jit(batched) if mesh is None else _sharded(batched, mesh)

    def run(keys, params=None, perturbation=None):
        pert = default_pert if perturbation is None else perturbation.validate().as_arrays()
        return jitted(params, pert, keys)

    run.trace_count = batched.trace_count
    return run


def _sharded(batched: Callable, mesh: Mesh) -> Callable:
    """``batched(params, perturbation, keys)`` jitted with the keys and every output leaf
    split along axis 0 and the parameters and perturbation replicated."""
    if len(mesh.axis_names) != 1:
        raise ValueError(f"rollout needs a 1-D mesh, got axes {mesh.axis_names}")
    # every StepLogs leaf leads with N (per-step [N, T, ...], per-episode [N, ...]),
    # so one sharding serves as a prefix for the whole pytree
    sharding = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    replicated = NamedSharding(mesh, PartitionSpec())
    jitted = jax.jit(
        batched, in_shardings=(replicated, replicated, sharding), out_shardings=sharding
    )
    n_dev = mesh.devices.size

    def run(params, pert, keys):
        n = keys.shape[0]
        if n % n_dev:
            raise ValueError(
                f"{n} environments cannot be split evenly over the {n_dev} devices of the "
                f"'{mesh.axis_names[0]}' mesh axis (N must be a multiple of {n_dev})"
            )
        # committed arrays elsewhere (another device, other sharding) are moved, not refused
        params, pert = jax.device_put((params, pert), replicated)
        return jitted(params, pert, jax.device_put(keys, sharding))

    return run
