"""Executed counterfactuals (the forward head's data): a branch is the candidate, then the
expert, against a step-by-step Python rollout; the batched replay and its buckets give
every state's branches in row order."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from recapa_jax.data.counterfactuals import branch_labels, counterfactual_labels
from recapa_jax.envs import oracle as oracle_lib
from recapa_jax.envs import skills
from recapa_jax.envs.config import EnvConfig
from recapa_jax.envs.household import HouseholdEnv

H, T = 3, 8


@pytest.fixture(scope="module")
def env():
    return HouseholdEnv(EnvConfig())


@pytest.fixture(scope="module")
def jitted(env):
    """(step, branch of one state), compiled once for the module."""
    return jax.jit(env.step), jax.jit(lambda s, c: branch_labels(env, s, c, H))


_ORACLE = {}  # id(env) -> the jitted oracle: op by op, it and the reset took minutes here


def _expert(env, state):
    if id(env) not in _ORACLE:
        _ORACLE[id(env)] = jax.jit(lambda ps: oracle_lib.oracle(env.layout, ps)[0])
    return _ORACLE[id(env)](state.pipeline_state)


def _done(state):
    return int(state.pipeline_state.sg_done.sum())


@pytest.fixture(scope="module")
def episodes(env, jitted):
    """Two expert episodes of T steps, stepped one at a time: (keys, executed, valid,
    the states before each step)."""
    step = jitted[0]
    keys = np.asarray(
        jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(5), i))(jnp.arange(2))
    )
    executed, valid, states = np.zeros((2, T), np.int32), np.zeros((2, T), bool), []
    for e, key in enumerate(keys):
        s = jax.jit(env.reset)(jax.random.split(jnp.asarray(key), 3)[0])
        for t in range(T):
            states.append((e, t, s))
            valid[e, t] = float(s.done) < 0.5
            executed[e, t] = int(_expert(env, s))
            s = step(s, executed[e, t])
    return keys, executed, valid, states


def test_a_branch_is_the_candidate_then_the_expert(env, jitted, episodes):
    step, branch = jitted
    valid = episodes[2]
    for e, t, s in episodes[3][:T]:
        if not valid[e, t]:  # an ended episode is frozen: nothing to branch
            continue
        cands = jnp.array([int(_expert(env, s)), skills.DONE], jnp.int32)
        prog, acc = (np.asarray(x) for x in branch(s, cands))
        # the expert's candidate: its own next H steps, stepped one at a time
        ref, b, base = [], s, _done(s)
        for _ in range(H):
            b = step(b, _expert(env, b))
            ref.append(_done(b) > base)
        np.testing.assert_array_equal(prog[0], ref)
        assert acc[0]
        if not acc[1]:  # a premature "done" ends the episode failed
            assert not prog[1].any()


def test_the_batched_replay_gives_each_states_branches_in_row_order(env, jitted, episodes):
    keys, executed, valid, states = episodes
    rows = [(e, t, s) for e, t, s in states if valid[e, t]]
    cands = np.array([[int(_expert(env, s)), (7 * t + e) % skills.NUM_ACTIONS] for e, t, s in rows])
    got = counterfactual_labels(
        env.config, keys, executed, valid, cands, H, episodes_per_replay=1, bucket=3, progress=False
    )
    branch = jitted[1]
    for i, (_, _, s) in enumerate(rows):
        prog, acc = branch(s, jnp.asarray(cands[i], jnp.int32))
        np.testing.assert_array_equal(got["progress"][i], np.asarray(prog))
        np.testing.assert_array_equal(got["acceptable"][i], np.asarray(acc))
    with pytest.raises(ValueError, match="candidate rows"):
        counterfactual_labels(env.config, keys, executed, valid, cands[:-1], H, progress=False)
