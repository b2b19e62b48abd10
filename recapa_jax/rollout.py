"""Vectorised episodes: one jitted ``lax.scan`` over steps of a ``vmap`` over envs.

A *policy* is a pair (or triple) of pure functions::

    init(key, env_state) -> carry                      # per environment
    act(carry, env_state, key) -> (action, carry, extras)
    observe(carry, env_state, executed) -> carry       # optional: sees the executed
                                                       # action (after injection)

``extras`` is a dict of per-step arrays the policy wants logged (the inference
correction logs its decisions there). :func:`run_episodes` runs N environments
for ``num_steps`` steps and returns a :class:`StepLogs` with a leading [N, T].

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

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import skills, taxonomy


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


def oracle_policy(env):
    """The expert as a policy (for demonstrations)."""

    def init(key, state):
        del key, state
        return ()

    def act(carry, state, key):
        del key
        a, _, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
        return a, carry, {}

    return init, act


def random_policy(env):
    """Uniform random actions (for calibration of the task difficulty)."""

    def init(key, state):
        del key, state
        return ()

    def act(carry, state, key):
        del state
        return jax.random.randint(key, (), 0, env.num_actions), carry, {}

    return init, act


def _wrong_action(env, state, key):
    _, acceptable, _ = oracle_lib.oracle(env.layout, state.pipeline_state)
    p = (~acceptable).astype(jnp.float32)
    return jax.random.choice(key, env.num_actions, p=p / p.sum()).astype(jnp.int32)


def make_runner(
    env,
    policy: tuple[Callable, Callable],
    num_steps: int,
    injection: Injection = Injection(),
    mesh: Mesh | None = None,
):
    """A jitted ``run(keys [N, 2]) -> StepLogs`` (leaves [N, ...]) for this env and policy.

    With ``mesh`` (1-D, e.g. the ``data`` mesh of ``make_mesh``) the keys and every leaf
    of the logs are split along N over its devices; N must then be a multiple of the
    device count (``run`` raises ValueError otherwise).
    """
    init, act = policy[0], policy[1]
    observe = policy[2] if len(policy) > 2 else (lambda c, s, a: c)

    def one_episode(key):
        k_reset, k_init, k_steps = jax.random.split(key, 3)
        state = env.reset(k_reset)
        carry = init(k_init, state)

        def body(c, t):
            state, carry = c
            k = jax.random.fold_in(k_steps, t)
            k_act, k_inj, k_wrong = jax.random.split(k, 3)
            action, carry, extras = act(carry, state, k_act)
            action = jnp.asarray(action, jnp.int32)
            inject = jax.random.uniform(k_inj) < injection.prob
            inject = inject | (t == injection.step)
            inject = inject & (state.done < 0.5)
            executed = jnp.where(inject, _wrong_action(env, state, k_wrong), action)
            new_state = env.step(state, executed)
            carry = observe(carry, state, executed)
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

    batched = jax.vmap(one_episode)
    if mesh is None:
        return jax.jit(batched)
    return _sharded(batched, mesh)


def _sharded(batched: Callable, mesh: Mesh) -> Callable:
    """``batched`` jitted with its input and every output leaf split along axis 0."""
    if len(mesh.axis_names) != 1:
        raise ValueError(f"rollout needs a 1-D mesh, got axes {mesh.axis_names}")
    # every StepLogs leaf leads with N (per-step [N, T, ...], per-episode [N, ...]),
    # so one sharding serves as a prefix for the whole pytree
    sharding = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    jitted = jax.jit(batched, in_shardings=sharding, out_shardings=sharding)
    n_dev = mesh.devices.size

    def run(keys):
        n = keys.shape[0]
        if n % n_dev:
            raise ValueError(
                f"{n} environments cannot be split evenly over the {n_dev} devices of the "
                f"'{mesh.axis_names[0]}' mesh axis (N must be a multiple of {n_dev})"
            )
        # committed keys elsewhere (another device, other sharding) are moved, not refused
        return jitted(jax.device_put(keys, sharding))

    run.jitted = jitted  # for .lower(...) / cost analysis
    return run


def run_episodes(
    env,
    policy,
    keys,
    num_steps: int | None = None,
    injection: Injection = Injection(),
    mesh: Mesh | None = None,
):
    """Run ``len(keys)`` episodes (split over ``mesh`` if given). -> StepLogs, [N, T] lead."""
    runner = make_runner(env, policy, num_steps or env.max_steps, injection, mesh)
    return runner(keys)


__all__ = [
    "Injection",
    "StepLogs",
    "make_runner",
    "oracle_policy",
    "random_policy",
    "run_episodes",
    "skills",
]
