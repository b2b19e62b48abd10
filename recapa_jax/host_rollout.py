"""Rollouts of environments that step on the host (worker processes), policy in JAX.

An environment outside JAX (BabyAI's minigrid in worker processes) cannot be scanned like
the MJX runner (:func:`recapa_jax.rollout.make_runner`): here the same
:class:`~recapa_jax.rollout.Policy` runs as one jitted ``vmap`` per step, alternating in a
Python loop with the host vector environment until every episode is done::

    runner = make_host_runner(make_venv, policy, max_steps)
    logs = runner(tasks, params, perturbation)      # StepLogs, NumPy leaves [N, T]

``make_venv(tasks, perturbation) -> venv`` (e.g. :class:`recapa_jax.envs.babyai.BabyAIVecEnv`,
which handles the degraded markers) has ``reset() -> view``, ``step(actions [N]) -> (view,
info)`` and ``close()``. The NumPy fields read:

- ``view``: ``obs [N, O]``, ``t [N]``, ``prompt_tokens [N, Lp]``, ``subgoal_tokens
  [N, S, Ls]``, ``num_subgoals [N]``, ``planner_subgoal [N]`` (the markers' subgoal, the
  agent's ``marker_subgoal``), ``true_subgoal [N]``, ``done [N]``, ``success [N]``,
  ``acceptable [N, A]`` (actions the oracle accepts), ``family [N, S]``, ``subgoal_done
  [N, S]``, ``flags [N, 5]``, ``failure_tag [N]`` (the last four final once ``done``),
  optionally ``template [N, S]``;
- ``info`` (labels of the executed action, [N]): ``valid``, ``error_action``,
  ``error_subgoal``, ``action_ok``, ``oracle_action``.

Per step and episode, as in the MJX runner: ``act`` with key ``split(fold_in(k_steps, t),
3)[0]``, error injection (a uniform draw among the actions the oracle does not accept,
never when every action is acceptable), ``observe`` of the executed action, and
``extras["decision_ok"]`` for a policy that logs ``decision_actions``. Episode keys are
``fold_in(key, task)`` for integer tasks (``fold_in(key, i)`` otherwise), so an episode's
draws do not depend on the other tasks. A privileged policy sees the view's numeric fields
(:data:`PRIVILEGED_FIELDS`) instead of the :class:`~recapa_jax.rollout.AgentView`.

:func:`compile_policy` jits ``init`` and the step once per policy structure (parameters
and perturbation are arguments); pass its :class:`HostPolicy` to share it between runners."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from recapa_jax.rollout import (
    AgentView,
    Perturbation,
    Policy,
    StepLogs,
    as_policy,
    forced_slip,
    label_decisions,
    uniform_among,
)
from recapa_jax.tracing import count_traces

# view fields a privileged policy gets (numeric, fixed shapes)
PRIVILEGED_FIELDS = tuple(
    "obs t prompt_tokens subgoal_tokens num_subgoals planner_subgoal true_subgoal "
    "done success oracle_action acceptable family".split()
)
_AGENT_INTS = ("t", "prompt_tokens", "subgoal_tokens", "num_subgoals")


def agent_view(view: dict) -> AgentView:
    """A host view (dict of [N, ...] arrays) -> the batched :class:`AgentView`."""
    ints = {k: jnp.asarray(view[k], jnp.int32) for k in _AGENT_INTS}
    marker = jnp.asarray(view["planner_subgoal"], jnp.int32)
    return AgentView(obs=jnp.asarray(view["obs"], jnp.float32), marker_subgoal=marker, **ints)


def privileged_view(view: dict) -> dict:
    """A host view -> the dict of [N, ...] arrays a privileged policy sees."""
    arrays = {k: np.asarray(view[k]) for k in PRIVILEGED_FIELDS if k in view}
    return {
        k: jnp.asarray(v.astype(np.int32) if v.dtype == np.int64 else v) for k, v in arrays.items()
    }


@dataclass(frozen=True)
class HostPolicy:
    """A policy's jitted batched functions (see :func:`compile_policy`).

    - ``init(params, keys [N, 2], view) -> carry`` (leading [N]);
    - ``step(params, perturbation, carry, view, acceptable [N, A], state_changing [N, A],
      slipped [N], done [N], keys [N, 2], t []) -> (action [N], executed [N], injected
      [N], slip [N], carry, extras)`` (the slip regime's candidates are the
      state-changing actions that are not acceptable; ``slipped``: the episode has).
    """

    policy: Policy
    init: Callable
    step: Callable
    trace_count: Callable[[], int]


def compile_policy(policy, max_traces: int = 1) -> HostPolicy:
    """Jit a :class:`~recapa_jax.rollout.Policy` for :func:`make_host_runner`: the
    vmapped ``init`` and step, each traced at most ``max_traces`` times (a
    :class:`~recapa_jax.tracing.RetraceError` beyond)."""
    if isinstance(policy, HostPolicy):
        return policy
    pol = as_policy(policy)

    def init_one(params, key, view):
        return pol.init(params, jax.random.split(key)[0], view)

    def step_one(params, pert, carry, view, acceptable, changing, slipped, done, key, t):
        k = jax.random.fold_in(jax.random.split(key)[1], t)
        k_act, k_inj, k_wrong = jax.random.split(k, 3)
        action, carry, extras = pol.act(params, carry, view, k_act)
        action = jnp.asarray(action, jnp.int32)
        can = (~acceptable).any() & acceptable.any()
        inject = (jax.random.uniform(k_inj) < pert.inject_prob) | (t == pert.inject_step)
        inject = inject & can & ~done
        executed = jnp.where(inject, uniform_among(~acceptable, k_wrong), action)
        slip, slip_action = forced_slip(pert, key, k, t, slipped, ~done, changing & ~acceptable)
        executed = jnp.where(slip, slip_action, executed)
        carry = pol.observe(params, carry, view, executed) if pol.observe else carry
        extras = label_decisions(extras, acceptable)
        return action, executed, inject | slip, slip, carry, extras

    init_b = count_traces(jax.vmap(init_one, in_axes=(None, 0, 0)), max_traces, "host rollout init")
    step_axes = (None, None, 0, 0, 0, 0, 0, 0, 0, None)
    step_b = count_traces(jax.vmap(step_one, in_axes=step_axes), max_traces, "host rollout step")
    return HostPolicy(
        pol,
        init=jax.jit(init_b),
        step=jax.jit(step_b),
        trace_count=lambda: max(init_b.trace_count(), step_b.trace_count()),
    )


def episode_keys(key, tasks) -> jax.Array:
    """[N, 2] episode keys: ``fold_in(key, task)`` for integer tasks [N] (taken mod
    2^32), else ``fold_in(key, i)``."""
    tasks = np.asarray(tasks)
    if tasks.ndim == 1 and np.issubdtype(tasks.dtype, np.integer):
        data = (tasks.astype(np.int64) % (1 << 32)).astype(np.uint32)
    else:
        data = np.arange(tasks.shape[0], dtype=np.uint32)
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.asarray(data))


def make_host_runner(
    make_venv: Callable,
    policy,
    max_steps: int,
    *,
    perturbation: Perturbation = Perturbation(),
    key=None,
    progress: bool = False,
    desc: str = "rollout",
    max_traces: int = 1,
) -> Callable:
    """``run(tasks [N], params=None, perturbation=None, key=None) -> StepLogs`` (NumPy,
    per step [N, T] with T the steps run, per episode [N] from the final view).

    ``policy``: a :class:`~recapa_jax.rollout.Policy` or a :class:`HostPolicy` (to share
    its compilation); ``perturbation`` and ``key`` (default ``PRNGKey(0)``) are ``run``'s
    defaults. ``run.trace_count()``: the most traces of either jitted function;
    ``run.last_timing``: the last run's seconds in the policy (jitted step and transfers),
    in the environment and in all (worker start included), and its steps.
    """
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    hp = compile_policy(policy, max_traces)
    see = privileged_view if hp.policy.privileged else agent_view
    default_pert = perturbation.validate()
    default_key = jax.random.PRNGKey(0) if key is None else key

    def run(tasks, params=None, perturbation=None, key=None):
        pert = default_pert if perturbation is None else perturbation.validate()
        keys = episode_keys(default_key if key is None else key, tasks)
        start = time.perf_counter()
        with (
            make_venv(tasks, pert) as venv,
            tqdm(total=int(max_steps), desc=desc, unit="step", disable=not progress) as bar,
        ):
            steps, view, timing = _steps(venv, hp, see, params, pert, keys, max_steps, bar)
        timing["total_s"] = time.perf_counter() - start
        run.last_timing = {**timing, "steps": len(steps)}
        return _assemble(steps, view, int(keys.shape[0]))

    run.trace_count = hp.trace_count
    run.last_timing = None
    return run


def _steps(venv, hp: HostPolicy, see, params, pert, keys, max_steps: int, bar):
    """Step ``venv`` with the policy until every episode is done or ``max_steps``.
    -> ([per-step log dicts], the final view, policy / environment seconds)."""
    view = venv.reset()
    n = int(np.asarray(view["obs"]).shape[0])
    if keys.shape[0] != n:
        raise ValueError(f"{keys.shape[0]} tasks but the environment has {n} episodes")
    pert_arrays = pert.as_arrays()
    carry = hp.init(params, keys, see(view))
    steps, timing = [], {"policy_s": 0.0, "env_s": 0.0, "total_s": 0.0}
    slipped = np.zeros(n, bool)
    for t in range(int(max_steps)):
        done = np.asarray(view["done"], bool)
        if done.all():
            break
        t0 = time.perf_counter()
        acceptable = jnp.asarray(view["acceptable"], bool)
        # an environment without state-changing actions to force has no slip regime
        changing = jnp.asarray(view.get("state_changing", np.zeros(acceptable.shape, bool)), bool)
        args = (acceptable, changing, jnp.asarray(slipped), jnp.asarray(done), keys, jnp.int32(t))
        *out, carry, extras = hp.step(params, pert_arrays, carry, see(view), *args)
        action, executed, injected, slip, extras = jax.device_get((*out, extras))
        slipped |= np.asarray(slip, bool)
        t1 = time.perf_counter()
        new_view, info = venv.step(np.asarray(executed, np.int32))
        timing["policy_s"] += t1 - t0
        timing["env_s"] += time.perf_counter() - t1
        steps.append(_step_log(view, info, action, executed, injected, extras))
        view = new_view
        bar.update(1)
        bar.set_postfix(running=int((~np.asarray(view["done"], bool)).sum()))
    return steps, view, timing


def _step_log(view, info, action, executed, injected, extras) -> dict:
    """One step's log ([N] NumPy): the view before the step, its choice and labels."""
    valid = np.asarray(info["valid"], bool)
    return dict(
        obs=np.asarray(view["obs"], np.float32),
        action=np.asarray(action, np.int32),
        executed=np.asarray(executed, np.int32),
        injected=np.asarray(injected, bool) & valid,
        valid=valid,
        error_action=np.asarray(info["error_action"], bool) & valid,
        error_subgoal=np.asarray(info["error_subgoal"], bool) & valid,
        action_ok=np.asarray(info["action_ok"], bool) & valid,
        oracle_action=np.asarray(info["oracle_action"], np.int32),
        subgoal=np.asarray(view["true_subgoal"], np.int32),
        marker_subgoal=np.asarray(view["planner_subgoal"], np.int32),
        extras=extras,
    )


def _assemble(steps: list[dict], final: dict, n: int) -> StepLogs:
    if not steps:
        raise ValueError("no step ran: every episode was done at reset")
    per_step = jax.tree.map(lambda *xs: np.stack(xs, axis=1), *steps)
    s = np.asarray(final["subgoal_tokens"]).shape[1]
    template = final.get("template")
    ints = ("num_subgoals", "failure_tag", "prompt_tokens", "subgoal_tokens", "family")
    return StepLogs(
        **per_step,
        **{k: np.asarray(final[k], np.int32) for k in ints},
        **{k: np.asarray(final[k], bool) for k in ("success", "flags", "subgoal_done")},
        length=np.asarray(final["t"], np.int32),
        template=np.zeros((n, s), np.int32) if template is None else np.asarray(template),
    )
