"""Shared, compile-once fixtures for the environment tests.

MJX functions take tens of seconds to compile on a small CPU, so the tests share
one environment configuration (``SWEEP``: horizons 1-12, six objects) and a pool
of reset states drawn once; tests pick tasks of the horizon / shape they need from
the pool instead of building new configurations. Everything is seeded: the same
pool, hence the same episodes, on every run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax import envs

POOL_SEED = 2024
POOL_SIZE = 1536  # ~128 tasks per horizon 1..12


@dataclasses.dataclass
class Pool:
    """Reset states of ``SWEEP`` episodes, as NumPy pytrees ([P, ...] leaves).

    ``keys[i]`` is the key ``rollout.make_runner`` takes for episode i: it resets
    with ``split(keys[i], 3)[0]``, which gave ``states`` (tests check that the
    runner's episodes have the expected horizons, so a change there shows).
    """

    env: envs.HouseholdEnv
    keys: np.ndarray  # [P, 2] uint32
    states: object  # brax State with [P, ...] NumPy leaves
    horizon: np.ndarray  # [P]

    def take(self, idx):
        """States of the given episodes, [len(idx), ...] (idx an int: unbatched)."""
        return jax.tree.map(lambda x: x[idx], self.states)

    def where(self, mask, n: int | None = None) -> np.ndarray:
        idx = np.nonzero(mask)[0]
        if n is not None:
            if len(idx) < n:
                raise AssertionError(
                    f"the pool holds {len(idx)} matching tasks, the test needs {n}"
                )
            idx = idx[:n]
        return idx


@pytest.fixture(scope="session")
def sweep_env() -> envs.HouseholdEnv:
    return envs.make("household", min_horizon=1, max_horizon=12, num_objects=6)


@pytest.fixture(scope="session")
def pool(sweep_env) -> Pool:
    env = sweep_env
    keys = jax.random.split(jax.random.PRNGKey(POOL_SEED), POOL_SIZE)

    @jax.jit
    def reset_all(ks):
        return jax.vmap(lambda k: env.reset(jax.random.split(k, 3)[0]))(ks)

    states = jax.tree.map(np.asarray, reset_all(keys))
    return Pool(
        env=env,
        keys=np.asarray(keys),
        states=states,
        horizon=np.asarray(states.pipeline_state.task.num_subgoals),
    )


@pytest.fixture(scope="session")
def step1(sweep_env):
    """``jit(env.step)`` for one environment; call it with int32 action ids."""
    f = jax.jit(sweep_env.step)
    return lambda state, action: f(state, jnp.asarray(action, jnp.int32))
