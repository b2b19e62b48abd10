"""Executed counterfactuals: what each candidate action leads to (the forward head's data).

Beyond the paper. From a state the policy visited, each of its top-K candidate actions is
executed in a copy of the environment, then the expert acts for ``horizon - 1`` more
steps; the label of (state, candidate) at h = 1..H is whether more subgoals are complete
after h of those steps than at the state (progress: a subgoal done and none undone). The
oracle labels training data only: it never acts at evaluation.

The states are rebuilt by replaying the logged episodes (reset from the episode key as
:func:`recapa_jax.rollout.make_runner` does, then the executed actions), so the rollout
itself needs no change; the branches run as one jitted program over a fixed bucket of
states x K candidates.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs.config import EnvConfig
from recapa_jax.envs.household import HouseholdEnv


def branch_labels(env, state, candidates, horizon: int):
    """One state, K candidates: candidates [K] int32 -> (progress [K, H] bool: more
    subgoals done after h + 1 steps of the branch than at ``state``; acceptable [K] bool:
    the oracle accepts the candidate at ``state``)."""
    base = state.pipeline_state.sg_done.sum()
    _, acceptable, _ = oracle_lib.oracle(env.layout, state.pipeline_state)

    def one(action):
        s = env.step(state, action)

        def expert(s, _):
            a, _, _ = oracle_lib.oracle(env.layout, s.pipeline_state)
            s = env.step(s, a)
            return s, s.pipeline_state.sg_done.sum()

        _, rest = jax.lax.scan(expert, s, None, length=horizon - 1)
        done = jnp.concatenate([s.pipeline_state.sg_done.sum()[None], rest])
        return done > base

    return jax.vmap(one)(candidates), acceptable[candidates]


@functools.lru_cache(maxsize=8)
def _programs(env_config: EnvConfig, horizon: int):
    """(replay(keys [n, 2], actions [n, T]) -> the states before each step [n, T],
    branch(states [n, T], episode [B], step [B], candidates [B, K]) -> the labels of the
    B states picked), jitted once per env and horizon (the pick is inside the program:
    one gather, not one eager op per state leaf)."""
    env = HouseholdEnv(env_config)

    def replay_one(key, actions):
        state = env.reset(jax.random.split(key, 3)[0])  # the runner's reset key

        def step(s, a):
            return env.step(s, a), s

        return jax.lax.scan(step, state, actions)[1]

    def branch(states, ep, t, candidates):
        picked = jax.tree.map(lambda x: x[ep, t], states)
        return jax.vmap(lambda s, c: branch_labels(env, s, c, horizon))(picked, candidates)

    return jax.jit(jax.vmap(replay_one)), jax.jit(branch)


def counterfactual_labels(
    env_config: EnvConfig,
    keys,
    executed,
    valid,
    candidates,
    horizon: int,
    episodes_per_replay: int = 16,
    bucket: int | None = None,
    progress: bool = True,
) -> dict:
    """Every valid step of logged episodes, branched.

    keys [N, 2] (the episodes' task keys), executed [N, T] (the logged actions), valid
    [N, T], candidates [M, K] (the top-K at the M valid steps, in row-major (episode,
    step) order). ``bucket``: states per branch call (default: 64 environments, states x
    K, as the CPU rollouts' chunks: larger vmapped MJX programs have never returned on
    the CPU backend). -> {"progress": [M, K, H] bool, "acceptable": [M, K] bool}.
    """
    replay, branch = _programs(env_config, horizon)
    keys, executed, valid = np.asarray(keys), np.asarray(executed, np.int32), np.asarray(valid)
    candidates = np.asarray(candidates, np.int32)
    bucket = bucket or max(1, 64 // candidates.shape[-1])
    if int(valid.sum()) != len(candidates):
        raise ValueError(f"{len(candidates)} candidate rows for {int(valid.sum())} valid steps")
    out_p, out_a, row = [], [], 0
    bar = tqdm(total=len(candidates), desc="counterfactuals", unit="state", disable=not progress)
    for i in range(0, len(keys), episodes_per_replay):
        sl = slice(i, i + episodes_per_replay)
        n = len(keys[sl])
        pad = episodes_per_replay - n  # one compiled replay shape
        states = replay(
            jnp.asarray(np.pad(keys[sl], ((0, pad), (0, 0)))),
            jnp.asarray(np.pad(executed[sl], ((0, pad), (0, 0)))),
        )
        ep, t = np.nonzero(valid[sl])
        for j in range(0, len(ep), bucket):
            e_b, t_b = ep[j : j + bucket], t[j : j + bucket]
            m = len(e_b)
            e_p, t_p = np.pad(e_b, (0, bucket - m)), np.pad(t_b, (0, bucket - m))
            cand = np.pad(candidates[row : row + m], ((0, bucket - m), (0, 0)))
            prog, acc = branch(states, e_p, t_p, jnp.asarray(cand))
            out_p.append(np.asarray(prog)[:m])
            out_a.append(np.asarray(acc)[:m])
            row += m
            bar.update(m)
    bar.close()
    return {"progress": np.concatenate(out_p), "acceptable": np.concatenate(out_a)}
