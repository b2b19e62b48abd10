"""Vectorised episodes: one jitted ``lax.scan`` over steps of a ``vmap`` over envs.

A :class:`Policy` is a triple of pure functions of the policy's parameters::

    init(params, key, view) -> carry                        # per environment
    act(params, carry, view, key) -> (action, carry, extras)
    observe(params, carry, view, executed) -> carry         # optional: sees the executed
                                                            # action (after injection)

where ``view`` is the :class:`AgentView` of the step: what an agent may see (the
observation, the step index, the task's prompt and subgoal texts, and the planner's
completion markers), never the simulator state. A privileged policy (the oracle, a
scripted test policy) sets ``privileged=True`` and gets the environment state instead;
a plain ``(init(key, state), act(carry, state, key)[, observe])`` tuple is such a
policy without parameters.

The parameters are an *argument* of the compiled runner (:func:`make_runner` returns
``run(keys, params)``), so one compilation serves every checkpoint, seed and variant
of one model shape. ``extras`` is a dict of per-step arrays the policy wants logged
(the inference correction logs its decisions there). :func:`run_episodes` runs N
environments for ``num_steps`` steps and returns a :class:`StepLogs` with a leading
[N, T].

Controlled error injection (for studying recovery): with probability
``inject_prob`` per step, and/or at step ``inject_step``, the executed action is
replaced by a uniformly drawn action the oracle does *not* accept there, and the
step is marked ``injected``. Per-step keys come from ``fold_in(key, t)``, so the
same seeds and the same policy give the same logs.

Data parallelism: with a 1-D device ``mesh`` (``recapa_jax.train.sharding.make_mesh``),
:func:`make_runner` splits the env axis N of the keys and of every log leaf over the
mesh's devices; whatever the policy closes over (its parameters) is replicated. Episodes
are independent, so no collective runs: each device's block of logs is bitwise what the
one-device runner gives for that block of keys. Against one unsplit batch, discrete logs
are equal and a few floats may differ by an ulp (XLA's CPU code depends on the batch size).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import progress, skills, taxonomy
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


def household_view(state) -> AgentView:
    """The :class:`AgentView` of a household-suite state (exact completion markers)."""
    ws = state.pipeline_state
    task = ws.task
    return AgentView(
        obs=state.obs,
        t=jnp.asarray(ws.t, jnp.int32),
        prompt_tokens=task.prompt_tokens,
        subgoal_tokens=task.subgoal_tokens,
        num_subgoals=jnp.asarray(task.num_subgoals, jnp.int32),
        marker_subgoal=progress.current_subgoal(task, ws.sg_done),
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
    ``action_ok``, ``oracle_action``, ``subgoal``, ``extras`` (dict of [N, T, ...]).
    Per episode [N]: ``success``, ``length``, ``num_subgoals``, ``failure_tag``,
    ``flags`` [N, 4], ``prompt_tokens`` [N, Lp], ``subgoal_tokens`` [N, S, Ls],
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


@dataclasses.dataclass(frozen=True)
class Injection:
    """Error injection settings (static). prob in [0, 1]; step -1 = never."""

    prob: float = 0.0
    step: int = -1

    def __post_init__(self):
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"injection prob must be in [0, 1], got {self.prob}")


def oracle_policy(env) -> Policy:
    """The expert as a (privileged) policy, for demonstrations."""

    def init(params, key, state):
        del params, key, state
        return ()

    def act(params, carry, state, key):
        del params, key
        a, _, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
        return a, carry, {}

    return Policy(init, act, privileged=True)


def random_policy(env) -> Policy:
    """Uniform random actions (for calibration of the task difficulty)."""

    def init(params, key, view):
        del params, key, view
        return ()

    def act(params, carry, view, key):
        del params, view
        return jax.random.randint(key, (), 0, env.num_actions), carry, {}

    return Policy(init, act)


def _wrong_action(env, state, key):
    _, acceptable, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
    p = (~acceptable).astype(jnp.float32)
    return jax.random.choice(key, env.num_actions, p=p / p.sum()).astype(jnp.int32)


def make_runner(
    env,
    policy,
    num_steps: int,
    injection: Injection = Injection(),
    mesh: Mesh | None = None,
    view_fn: Callable[[Any], AgentView] = household_view,
    max_traces: int = 1,
):
    """A jitted ``run(keys [N, 2], params=None) -> StepLogs`` (leaves [N, ...]).

    ``params`` is an argument of the compiled program (any pytree of the same shapes:
    checkpoints, seeds and variants of one model shape share one compilation); a runner
    traced more than ``max_traces`` times raises :class:`~recapa_jax.tracing.RetraceError`
    and ``run.trace_count()`` reports the count. ``view_fn`` builds the policy's
    :class:`AgentView` from the environment state. With ``mesh`` (1-D, e.g. the ``data``
    mesh of ``make_mesh``) the keys and every leaf of the logs are split along N over its
    devices and the parameters are replicated; N must then be a multiple of the device
    count (``run`` raises ValueError otherwise).
    """
    pol = as_policy(policy)
    observe = pol.observe or (lambda p, c, v, a: c)
    see = (lambda s: s) if pol.privileged else view_fn

    def one_episode(params, key):
        k_reset, k_init, k_steps = jax.random.split(key, 3)
        state = env.reset(k_reset)
        carry = pol.init(params, k_init, see(state))

        def body(c, t):
            state, carry = c
            k = jax.random.fold_in(k_steps, t)
            k_act, k_inj, k_wrong = jax.random.split(k, 3)
            view = see(state)
            action, carry, extras = pol.act(params, carry, view, k_act)
            action = jnp.asarray(action, jnp.int32)
            inject = jax.random.uniform(k_inj) < injection.prob
            inject = inject | (t == injection.step)
            inject = inject & (state.done < 0.5)
            executed = jnp.where(inject, _wrong_action(env, state, k_wrong), action)
            new_state = env.step(state, executed)
            carry = observe(params, carry, view, executed)
            valid = state.done < 0.5
            info = new_state.info
            log = dict(
                obs=state.obs,
                action=action,
                executed=executed,
                injected=inject,
                valid=valid,
                error_action=info["error_action"] & valid,
                error_subgoal=info["error_subgoal"] & valid,
                action_ok=info["action_ok"] & valid,
                oracle_action=info["oracle_action"],
                subgoal=info["subgoal"],
                extras=extras,
            )
            return (new_state, carry), log

        (final, _), logs = jax.lax.scan(body, (state, carry), jnp.arange(num_steps))
        ws = final.pipeline_state
        task = ws.task
        episode = dict(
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
        return StepLogs(**logs, **episode)

    batched = count_traces(jax.vmap(one_episode, in_axes=(None, 0)), max_traces, "rollout")
    if mesh is None:
        jitted = jax.jit(batched)

        def run(keys, params=None):
            return jitted(params, keys)

        run.jitted = jitted
    else:
        run = _sharded(batched, mesh)
    run.trace_count = batched.trace_count
    return run


def _sharded(batched: Callable, mesh: Mesh) -> Callable:
    """``batched(params, keys)`` jitted with the keys and every output leaf split along
    axis 0 and the parameters replicated."""
    if len(mesh.axis_names) != 1:
        raise ValueError(f"rollout needs a 1-D mesh, got axes {mesh.axis_names}")
    # every StepLogs leaf leads with N (per-step [N, T, ...], per-episode [N, ...]),
    # so one sharding serves as a prefix for the whole pytree
    sharding = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    replicated = NamedSharding(mesh, PartitionSpec())
    jitted = jax.jit(batched, in_shardings=(replicated, sharding), out_shardings=sharding)
    n_dev = mesh.devices.size

    def run(keys, params=None):
        n = keys.shape[0]
        if n % n_dev:
            raise ValueError(
                f"{n} environments cannot be split evenly over the {n_dev} devices of the "
                f"'{mesh.axis_names[0]}' mesh axis (N must be a multiple of {n_dev})"
            )
        # committed arrays elsewhere (another device, other sharding) are moved, not refused
        params = jax.device_put(params, replicated)
        return jitted(params, jax.device_put(keys, sharding))

    run.jitted = jitted  # for .lower(...) / cost analysis
    return run


def run_episodes(
    env,
    policy,
    keys,
    params=None,
    num_steps: int | None = None,
    injection: Injection = Injection(),
    mesh: Mesh | None = None,
):
    """Run ``len(keys)`` episodes (split over ``mesh`` if given). -> StepLogs, [N, T] lead."""
    runner = make_runner(env, policy, num_steps or env.max_steps, injection, mesh)
    return runner(keys, params)


__all__ = [
    "AgentView",
    "Injection",
    "Policy",
    "as_policy",
    "household_view",
    "StepLogs",
    "make_runner",
    "oracle_policy",
    "random_policy",
    "run_episodes",
    "skills",
]
